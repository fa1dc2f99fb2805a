# CPU laptop preset: the whole study pipeline in about 1 to 2 hours on 2 cores.
sim:
  image_size: 64
data:
  scale: 0.05
  test_seen: 1418
  test_unseen_map: 958
  test_unseen_object: 629
eval:
  seeds: [1, 42, 12345]
  num_envs: 16
bc:
  epochs: 8
  augment: true        # corrective states (the TravelUAV-DA analogue): +14 pp seen SR in our runs
ppo:
  # The paper's budget: fresh tasks capped at 25% of the training set over both stages (~30%
  # with replays); it ends each stage after about 4 epochs, before rollout_epochs.
  fresh_fraction: 0.25
  rollout_epochs: 8
  global_batch: 128    # 16 envs play >= 16 complete episodes per epoch: ~600 transitions
  minibatch: 32
  update_epochs: 4
  num_envs: 16
  policy_lr: 2.0e-3    # chosen among 3e-4 / 1e-3 / 2e-3 (see README): smaller moves too little in 8 updates
  value_lr: 1.0e-3
  warmup_steps: 2
replay:
  seed_episodes: 48
curriculum:
  quota: 5
  rare_threshold: 5
