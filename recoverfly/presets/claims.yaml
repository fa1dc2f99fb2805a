# `default` with what deciding the paper's claims needs (issue 13): 3 training seeds per RL
# variant and test splits at 20% of the paper's (284 / 192 / 126 episodes, the paper's easy
# shares); the training split has default's counts and per-episode seeds, so it is default's,
# and the initial policy and RL stages are default's too (their hashes leave the test sizes out).
# Not yet run: the published results are `default`'s (README, "Measured results").
base: default
run:
  train_seeds: [0, 1, 2]
data:
  test_seen: 2840            # x data.scale 0.1 = 284 episodes per evaluation seed
  test_unseen_map: 1920      # 192
  test_unseen_object: 1260   # 126
eval:
  # One evaluation seed: a seed only jitters the start by 0.5 m, so its episodes are nearly
  # copies of the same task (the intervals resample tasks, a task's seeds together); four times
  # the tasks buy what three seeds cannot, and one seed keeps evaluation at 1.3x default's.
  seeds: [1]
