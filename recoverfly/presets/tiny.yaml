# Tests and CI: every command in well under a minute on 2 cores.
base: default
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
  far_stop: end         # the paper's episode rules (default's published ones)
  away_rule: paper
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
  rollout: episodes    # whole episodes per epoch: 8 steps per slot would finish few of them
  rollout_batch: 32
  global_batch: 16     # the old semantics (lr_schedule_unit: epoch below)
  micro_batch: 16
  update_epochs: 1
  num_envs: 4
  # default's published settings (the old semantics), kept here while default moves to the
  # settings chosen on val: this preset's results do not change with default's
  lr_schedule_unit: epoch
  reference_pass: micro_batch
  pipeline_stages: 1
  policy_lr: 2.0e-3
  warmup_steps: 2
  critic_warmup_epochs: 0
replay:
  seed_episodes: 4
  scope: pool
curriculum:
  quota: 2
  rare_threshold: 2
