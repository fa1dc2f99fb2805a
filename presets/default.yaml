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
  rollout_epochs: 12
  global_batch: 256
  minibatch: 32
  update_epochs: 4
  num_envs: 16
  policy_lr: 3.0e-4
  value_lr: 1.0e-3
  warmup_steps: 2
replay:
  seed_episodes: 48
curriculum:
  quota: 5
  rare_threshold: 5
