# Issue #12: the PPO passes per rollout epoch of `default`, checked again on `val` now that the
# adapter sits on the last decoder layer (val_lora_layers). 4 passes (`default`) against 2: a
# `default` update of 640 transitions takes 0.57x the time with 2 (1.57 against 0.90 s, a
# timing script; docs/PERFORMANCE.md, "The passes checked again"). val_select compared 4 with
# RLinf's 1 (4 won by +8.75 pp SR); 2 lies between. Stage 1 only, three training seeds.
# The rule, written down before the run: 2 passes for `default` if their val SR is at least 4
# passes' and their NE is not resolved worse. Result: 32.78 against 37.50, so `default` keeps 4
# (README, "RL post-training"; report in docs/results/val_passes/).
# Run with the evaluation on val and TravelUAV's episode rules:
#   recoverfly study --study val_passes -c default --train-seeds 0,1,2 --seeds 1,42,12345 \
#     --set eval.split=val
study: val_passes
kind: sweep
set:
  curriculum.stage2: null  # stage 1 only
variants:
  - {name: passes4, label: "4 passes per rollout epoch", set: {ppo.update_epochs: 4}}
  - {name: passes2, label: "2 passes per rollout epoch", set: {ppo.update_epochs: 2}}
