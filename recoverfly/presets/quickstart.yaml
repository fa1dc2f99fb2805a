# The README's first command: the whole method at a small scale in a few minutes on 2 cores
# (short routes in a small city, a few hundred behaviour-cloning demonstrations, two short RL
# stages, one evaluation seed). A demonstration that the pipeline learns, not a benchmark.
base: tiny
data:
  scale: 0.02              # 158 training episodes; test splits 28 / 19 / 12
  city_size_m: 300.0
  route_max_m: 150.0
  easy_threshold_m: 90.0   # easy <= 90 m, hard up to 150 m
eval:
  seeds: [1]
  num_envs: 8
  max_episodes: 24
  save_trajectories: true  # the report's qualitative trajectories
policy:
  backbone: {hidden_size: 64, num_layers: 2, num_heads: 2, intermediate_size: 128}
  vision: {channels: 16, tokens_per_view: 4}
  lora: {r: 8, alpha: 16}
  value_hidden: 32
bc:
  epochs: 6
  batch_size: 32
  max_episodes: null
  augment: true
ppo:
  rollout_epochs: 3
  rollout: episodes
  global_batch: 96
  minibatch: 32
  update_epochs: 2
  num_envs: 8
  policy_lr: 2.0e-3
  value_lr: 1.0e-3
  warmup_steps: 1
replay:
  seed_episodes: 8
