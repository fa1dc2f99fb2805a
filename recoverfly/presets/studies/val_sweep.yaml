# Issue #17: the RL settings of `default` chosen again on `val`, with the new semantics (RLinf's
# batch sizes, scene-conditioned replay, the reference once per rollout epoch). One factor at a
# time around a centre: policy lr 5e-4 / 1e-3 / 2e-3, global batch (transitions per optimizer
# step) 32 / 128 / 320, rollout size 640 / 1280 transitions (40 / 80 steps per env slot,
# `rollout: steps`, RLinf's unit and the code default: an epoch holds exactly that many, so the
# LR schedule spans the stage; with whole episodes an epoch holds about twice `rollout_batch`
# and the cosine reached its floor halfway, measured on a first try). Each setting trains
# stage 1 (the full method's empirical stage: replay, KL) from default's initial policy, once;
# the chosen setting then serves both stages. Run with the evaluation on val and TravelUAV's
# episode rules:
#   recoverfly study --study val_sweep -c default --train-seeds 0 --seeds 1,42,12345 \
#     --set eval.split=val --set eval.far_stop=continue --set eval.away_rule=traveluav
study: val_sweep
kind: sweep
set:                       # what every setting shares: the new semantics (the code defaults)
  ppo.lr_schedule_unit: optimizer_step
  ppo.reference_pass: rollout
  ppo.micro_batch: 32      # memory only: the result does not depend on it
  ppo.warmup_steps: 10     # the paper's 10 warm-up steps, counted in optimizer steps as RLinf does
  replay.scope: scene
  ppo.policy_lr: 1.0e-3
  ppo.global_batch: 128
  ppo.rollout: steps
  ppo.rollout_batch: 640
  curriculum.stage2: null  # stage 1 only
variants:
  - {name: centre, label: "lr 1e-3, batch 128, rollout 640", set: {}}
  - {name: lr5e-4, label: "lr 5e-4, batch 128, rollout 640", set: {ppo.policy_lr: 5.0e-4}}
  - {name: lr2e-3, label: "lr 2e-3, batch 128, rollout 640", set: {ppo.policy_lr: 2.0e-3}}
  - {name: gb32, label: "lr 1e-3, batch 32, rollout 640", set: {ppo.global_batch: 32}}
  - {name: gb320, label: "lr 1e-3, batch 320, rollout 640", set: {ppo.global_batch: 320}}
  - {name: rb1280, label: "lr 1e-3, batch 128, rollout 1280", set: {ppo.rollout_batch: 1280}}
  # Reference, not a candidate: the published settings in the old semantics (an optimizer step
  # per 32 transitions, the LR schedule per epoch, replay from the whole pool, whole episodes).
  - {name: published, label: "published (old semantics: lr 2e-3, step per 32, schedule per epoch)",
     set: {ppo.policy_lr: 2.0e-3, ppo.global_batch: 32, ppo.rollout: episodes, ppo.rollout_batch: 128,
           ppo.lr_schedule_unit: epoch, ppo.warmup_steps: 2, ppo.reference_pass: micro_batch,
           replay.scope: pool}}
