# The paper's counts and parameters (Table of training parameters), for GPUs.
sim:
  image_size: 224
data:
  scale: 1.0
eval:
  seeds: [1, 42, 12345]
  num_envs: 32
  far_stop: continue     # TravelUAV's closed-loop rules (the code default)
  away_rule: traveluav
policy:
  backbone: {hidden_size: 1024, num_layers: 16, num_heads: 16, intermediate_size: 2816, max_position_embeddings: 512, vocab_size: 4096}
  vision: {channels: 128, tokens_per_view: 16}
  lora: {r: 64, alpha: 128, dropout: 0.05}
  value_hidden: 1024
ppo:
  rollout_epochs: 100
  # RLinf's batch semantics (the paper ran on RLinf): one AdamW step per global batch of 320
  # transitions, accumulated over micro-batches of 8; the LR schedule steps per optimizer step.
  # The paper does not state the rollout epoch's size: 320 (10 steps per env slot, rollout=steps)
  # gives one optimizer step per epoch, so the 10 warm-up steps and the cosine span the epochs.
  rollout_batch: 320
  global_batch: 320
  micro_batch: 8
  lr_schedule_unit: optimizer_step
  num_envs: 32
  temperature: 0.6
  gamma: 0.995
  lam: 0.97
  clip: 0.2
  value_coef: 0.1
  policy_lr: 5.0e-5
  value_lr: 1.0e-4
  weight_decay: 0.03
  grad_clip: 1.0
  warmup_steps: 10
  schedule_decay: 0.01
  fresh_fraction: 0.25
replay: {enabled: true, eta: 0.2, max_attempts: 2, seed_episodes: 512, scope: scene}
curriculum: {stage1: empirical, stage2: quota, quota: 100, rare_threshold: 100}
kl: {enabled: true, beta: 0.03}
