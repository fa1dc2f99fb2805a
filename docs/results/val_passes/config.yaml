preset: default
run:
  dir: null
  seed: 0
  train_seeds:
  - 0
  - 1
  - 2
  device: cpu
  dtype: float32
  threads: 1
  num_workers: 2
  jobs: 2
  idle_worlds: 16
  tensorboard: false
sim:
  image_size: 64
  fov_deg: 90.0
  near: 0.1
  far: 150.0
  down_camera: true
  front_pitch_deg: 15.0
  drone_radius: 0.5
  max_altitude: 60.0
  min_altitude: 0.5
  depth_collision_distance: 1.0
  depth_collision_fraction: 0.1
  actions:
    forward:
    - 0.0
    - 5.0
    vertical:
    - -5.0
    - 5.0
    yaw:
    - -3.141592653589793
    - 3.141592653589793
    n_bins: 99
events:
  success_radius: 20.0
  near_zero_move: 0.2
  still_steps: 10
  away_steps: 10
  max_steps: 200
  terminate:
    success: true
    collision: true
    stuck: true
    away: true
    early_stop: true
    timeout: true
  timeout_is_truncation: false
reward:
  progress_per_m: 0.02
  progress_min: -0.06
  progress_max: 0.06
  success: 3.0
  collision: -2.0
  timeout: -1.0
  early_stop: -0.8
  stuck: -1.2
  away: -1.5
  invalid: -0.5
prompt:
  hint: per_step
  template: Fly {direction} and find the target. {description}
  max_chars: 256
data:
  dir: null
  seed: 0
  scale: 0.1
  common_counts:
  - 1545
  - 1232
  - 1010
  - 842
  - 710
  - 596
  - 520
  - 413
  - 330
  - 243
  - 170
  rare_counts:
  - 59
  - 52
  - 45
  - 40
  - 36
  - 31
  - 31
  - 17
  test_seen: 2840
  test_unseen_map: 1920
  test_unseen_object: 1260
  unseen_map_scenes: 4
  easy_threshold_m: 250.0
  city_size_m: 600.0
  route_min_m: 40.0
  route_max_m: 450.0
  expert_grid_m: 2.0
  expert_margin_m: 1.5
  cruise_altitude_m:
  - 12.0
  - 50.0
  land_altitude_m:
  - 8.0
  - 12.0
  land_offset_m:
  - 4.0
  - 8.0
  start_yaw_spread_deg: 180.0
  distractors:
  - 2
  - 4
  distractor_radius_m:
  - 26.0
  - 45.0
  easy_fraction:
  - 0.5522
  - 0.5522
  - 0.5856
  - 0.3323
eval:
  seeds:
  - 1
  - 42
  - 12345
  split: val
  max_episodes: null
  osr_mode: achieved
  far_stop: continue
  away_rule: traveluav
  save_trajectories: false
  greedy: true
  temperature: 1.0
  num_envs: 32
  pipeline_stages: 2
  pipeline_workers: shared
  threads: null
  fixed_command:
  - 2.5
  - 0.0
  - 0.0
  start_jitter_m: 0.5
policy:
  backbone:
    path: null
    kind: auto
    hidden_size: 128
    num_layers: 2
    num_heads: 4
    intermediate_size: 256
    max_position_embeddings: 256
    vocab_size: 512
  vision:
    channels: 32
    tokens_per_view: 4
  lora:
    r: 8
    alpha: 16
    dropout: 0.0
    target_modules:
    - q_proj
    - k_proj
    - v_proj
    - o_proj
    - gate_proj
    - up_proj
    - down_proj
    layers: 1
  value_hidden: 64
  value_detach: true
  attn_implementation: sdpa
  action_tokens: add
  freeze_vision_tower: true
  gradient_checkpointing: false
  last_layer_rows: auto
bc:
  train: full
  epochs: 8
  batch_size: 32
  lr: 0.001
  weight_decay: 0.01
  warmup_steps: 10
  schedule_decay: 0.01
  grad_clip: 1.0
  val_fraction: 0.05
  max_episodes: null
  augment: true
  augment_fraction: 0.3
ppo:
  rollout_epochs: 8
  rollout_batch: 640
  rollout: steps
  global_batch: 32
  micro_batch: 32
  lr_schedule_unit: optimizer_step
  update_epochs: 4
  reference_pass: rollout
  visual_cache: true
  prefix_cache: true
  critic_warmup_epochs: 0
  num_envs: 16
  pipeline_stages: 1
  temperature: 0.6
  gamma: 0.995
  lam: 0.97
  clip: 0.2
  value_clip: 0.2
  value_coef: 0.1
  policy_lr: 0.001
  value_lr: 0.001
  weight_decay: 0.03
  grad_clip: 1.0
  warmup_steps: 10
  schedule_decay: 0.01
  level: token
  finetune: lora
  adapter: fresh
  fresh_fraction: 0.25
  normalize_advantages: true
replay:
  enabled: true
  eta: 0.2
  max_attempts: 2
  seed_episodes: 48
  scope: scene
curriculum:
  stage1: empirical
  stage2: quota
  quota: 5
  rare_threshold: 5
kl:
  enabled: true
  beta: 0.03
