# The README's first command: a small-scale run of the whole method in minutes on 2 cores.
base: default
sim:
  image_size: 16
data:
  test_seen: 600
  test_unseen_map: 200
  test_unseen_object: 200
eval:
  seeds: [1]
  num_envs: 16
bc:
  epochs: 8
  max_episodes: 300
ppo:
  rollout_epochs: 2
  num_envs: 8
replay:
  seed_episodes: 8
run:
  num_workers: 2
