# Issue #17, round 2 of choosing `default`'s RL settings on `val` (round 1: val_sweep.yaml, where
# global batch 32 had the best point estimate and no setting was resolved from the initial
# policy). Around that leader, with two training seeds: the PPO passes per rollout epoch (4, as
# round 1, or RLinf's 1: a quarter of the update's work), a one-epoch critic warm-up (the
# critic explained at most 0.27 of the returns in round 1), token-level PPO alone (the paper's
# ID 1), and the full method over both stages. Run with the evaluation on val and TravelUAV's
# episode rules:
#   recoverfly study --study val_select -c default --train-seeds 0,1 --seeds 1,42,12345 \
#     --set eval.split=val
study: val_select
kind: sweep
set:                       # the new semantics, as val_sweep's, at its leading global batch
  ppo.lr_schedule_unit: optimizer_step
  ppo.reference_pass: rollout
  ppo.micro_batch: 32
  ppo.warmup_steps: 10
  replay.scope: scene
  ppo.policy_lr: 1.0e-3
  ppo.global_batch: 32
  ppo.rollout: steps
  ppo.rollout_batch: 640
  curriculum.stage2: null  # stage 1 only, but for `full`
variants:
  - {name: passes4, label: "batch 32, 4 passes (round 1's leader)", set: {}}
  - {name: passes1, label: "batch 32, 1 pass (RLinf)", set: {ppo.update_epochs: 1}}
  - {name: passes1_gb128, label: "batch 128, 1 pass", set: {ppo.update_epochs: 1, ppo.global_batch: 128}}
  - {name: warmup, label: "batch 32, 4 passes, critic warm-up 1 epoch", set: {ppo.critic_warmup_epochs: 1}}
  - {name: id1, label: "ID 1: token-level PPO alone (no replay, no KL)",
     set: {replay.enabled: false, kl.enabled: false}}
  - {name: full, label: "RecoverFly, both stages", set: {curriculum.stage2: quota}}
