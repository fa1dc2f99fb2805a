# CPU laptop preset: the whole study pipeline in a few hours on 2 cores. RL settings chosen on
# `val` (issue 17: `recoverfly study --study val_sweep` and `val_select`; the test splits were
# not used); evaluation as TravelUAV's closed-loop code plays it (the code default).
sim:
  image_size: 64
data:
  # 10% of the paper's training split (791 episodes; behaviour cloning is data-bound: 5% gave
  # 19% Seen SR, 10% gives ~40%), 20% of its test splits (284 / 192 / 126 episodes, the paper's
  # easy shares): enough tasks to see a 5 pp difference (issue 13)
  scale: 0.1
  test_seen: 2840
  test_unseen_map: 1920
  test_unseen_object: 1260
run:
  train_seeds: [0, 1, 2]  # every RL variant trained once per seed from the one initial policy
eval:
  # One evaluation seed: a seed only jitters the start by 0.5 m, so its episodes are nearly
  # copies of the same task (the intervals resample tasks); four times the tasks buy what three
  # seeds cannot.
  seeds: [1]
  # 32 slots: twice the slots share each policy call's fixed cost (evaluate on seen with 2
  # workers: 221-224 env steps/s, 178-192 with 16; issue 12). With env workers, two stages on
  # shared workers: every worker has a step queued while the policy (one thread) acts for the
  # other stage (236 against 210-215 env steps/s in lockstep on one thread); in-process this is the lockstep.
  # Each episode's result is the same either way.
  num_envs: 32
  pipeline_stages: 2
  pipeline_workers: shared
policy:
  # The last decoder layer at the rows the policy reads only, on a Llama decoder (the built-in
  # one; every row on others; issue 12): a PPO update does 38% fewer FLOPs in ~25% less time,
  # behaviour cloning 29% fewer. The same mathematics in other rounding; the committed initial
  # policy was made with `all` and stays fresh (no hash holds the key).
  last_layer_rows: auto
  # RL's adapter on the last decoder layer only (issue 12): the layer below is frozen, so a PPO
  # update computes it once per rollout epoch (`ppo.prefix_cache`) and its 4 passes run the last
  # layer alone: 148 -> 40 MFLOP per transition, the update 2.0-2.7x as fast. Chosen on val
  # (`recoverfly study --study val_lora_layers`, 3 training seeds): 37.50 val SR on both layers
  # and on the last one, paired difference +0.00 [-5.28, +5.28]. On test, measured afterwards:
  # -1.77 [-4.38, +0.83] pp SR on the mean, -4.46 on Seen, +5.27 m NE (README, "Where the
  # adapter goes, on test"); `null` puts the adapter on every layer.
  lora:
    layers: 1
bc:
  epochs: 8
  augment: true        # corrective states (the TravelUAV-DA analogue): +14 pp seen SR in our runs
ppo:
  adapter: fresh       # a fresh adapter over the merged start policy (BC trains the full model)
  # The paper's budget: fresh tasks capped at 25% of the training set over both stages (~30%
  # with replays); it ends each stage before rollout_epochs.
  fresh_fraction: 0.25
  rollout_epochs: 8
  # RLinf's semantics (the paper ran on it): 640 transitions per rollout epoch (40 steps per env
  # slot, episodes cut and continued), one AdamW step per 32 of them, 4 passes, the LR schedule
  # per optimizer step with 10 warm-up steps, the reference once per rollout epoch. Chosen on
  # val: global batch 32 of 32 / 128 / 320, policy lr 1e-3 of 5e-4 / 1e-3 / 2e-3, rollout 640 of
  # 640 / 1280 (val_sweep, one training seed), 4 passes over 1 (val_select, two seeds: 38.8 vs
  # 30.0 val SR); a critic warm-up epoch was not resolved from none (40.0 vs 38.8) and is off.
  rollout: steps
  rollout_batch: 640
  global_batch: 32
  micro_batch: 32
  lr_schedule_unit: optimizer_step
  warmup_steps: 10
  update_epochs: 4
  reference_pass: rollout
  num_envs: 16
  pipeline_stages: 1  # lockstep: on 2 cores two stages buy nothing (docs/PERFORMANCE.md, "Pipeline stages")
  policy_lr: 1.0e-3
  value_lr: 1.0e-3
replay:
  seed_episodes: 48
  scope: scene         # the paper: "replay is conditioned on the sampled scene"
curriculum:
  quota: 5
  rare_threshold: 5
