# Issue #12: where `default`'s RL adapter goes, chosen on `val`. LoRA on both decoder layers
# (`default` before) against LoRA on the last one only (`policy.lora.layers: 1`, `default` now,
# chosen by this study): the layer below is
# then frozen, so a PPO update computes it once per rollout epoch (`ppo.prefix_cache`) and each
# of its 4 passes runs the last layer alone. Stage 1 only, as val_select; three training seeds.
# Run with the evaluation on val and TravelUAV's episode rules:
#   recoverfly study --study val_lora_layers -c default --train-seeds 0,1,2 --seeds 1,42,12345 \
#     --set eval.split=val
study: val_lora_layers
kind: sweep
set:
  curriculum.stage2: null  # stage 1 only
variants:
  - {name: both_layers, label: "LoRA on both decoder layers", set: {policy.lora.layers: null}}
  - {name: last_layer, label: "LoRA on the last decoder layer", set: {policy.lora.layers: 1}}
