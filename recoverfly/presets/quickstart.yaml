# The README's first command: the whole method (dataset, behaviour cloning, RL stages 1 and 2,
# evaluation, report) as a small-scale run of a few minutes on 2 cores, whose initial and final
# policies succeed clearly more often than random on test-seen (`.ci/quickstart_check` checks
# it). Not the paper's scale, nor `default`'s: for those, run `default` or `paper`.
base: earlier_semantics  # default's settings before the val selection
sim:
  image_size: 32       # rendering is most of the time: 32 px costs a third of 64 px per step
events:
  max_steps: 100       # the routes below take the expert at most ~45 steps
data:
  # default's training split (791 episodes, the long tail); test splits of 100 / 20 / 20 episodes
  # (test-seen carries the check: 100 tasks narrow its intervals)
  test_seen: 1000
  test_unseen_map: 200
  test_unseen_object: 200
  # Shorter routes than the paper's (40-200 m, easy <= 120 m; the paper: easy <= 250 m) in
  # 400 m cities: half the steps per episode, so twice the demonstrations per minute.
  city_size_m: 400.0
  route_max_m: 200.0
  easy_threshold_m: 120.0
eval:
  seeds: [1]           # one evaluation seed (a seed only jitters the start)
policy:
  backbone: {hidden_size: 64, intermediate_size: 128}  # half default's width: half the BC step
bc:
  epochs: 8
  max_episodes: 400    # ~11k demonstration states (with default's recovery augmentation); 250 gave
                       # an init of 11.7-18.3% SR on test-seen depending on the machine, too close to random
ppo:
  rollout_epochs: 2    # per stage: real PPO updates, few of them
  num_envs: 8
replay:
  seed_episodes: 8
run:
  train_seeds: null    # one training seed (run.seed)
  num_workers: 2       # env workers: on 2 cores the renders of two envs run side by side
  threads: 1           # with the two workers, more learner threads oversubscribe 2 cores (measured:
                       # 2 threads on the shared machine took 5x the CPU time of BC at 1 thread)
