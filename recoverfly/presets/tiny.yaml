# Tests and CI: every command in well under a minute on 2 cores.
base: earlier_semantics  # default's settings before the val selection
run:
  train_seeds: null     # one training seed (run.seed)
sim:
  image_size: 64
data:
  scale: 0.01
  test_seen: 1418          # the paper's test counts (default halves them)
  test_unseen_map: 958
  test_unseen_object: 629
  city_size_m: 400.0
  route_max_m: 300.0
eval:
  seeds: [1]
  num_envs: 4
  max_episodes: 4
policy:
  backbone: {hidden_size: 32, num_layers: 1, num_heads: 2, intermediate_size: 64}
  vision: {channels: 8, tokens_per_view: 2}
  lora: {r: 4, alpha: 8}
  value_hidden: 16
bc:
  epochs: 1
  batch_size: 16
  max_episodes: 8
ppo:
  rollout_epochs: 2
  rollout_batch: 32
  global_batch: 16     # an optimizer step per 16 transitions, the schedule per epoch (the base's)
  micro_batch: 16
  update_epochs: 1
  num_envs: 4
replay:
  seed_episodes: 4
curriculum:
  quota: 2
  rare_threshold: 2
