# default's training semantics and episode rules before they were chosen on val: the settings
# of the earlier published results (docs/results/default_earlier), in RLinf's keys. `tiny` and
# `quickstart` build on it, so their results do not change with default's. Only these keys
# differ from default; its test splits and seeds are default's (and its last layer at every row,
# as those results were computed: `read` is default's other rounding of the same mathematics).
base: default
policy:
  last_layer_rows: all
  lora:
    layers: null        # RL's adapter on every decoder layer, as those results were trained
eval:
  far_stop: end         # the paper's episode rules
  away_rule: paper
ppo:
  rollout: episodes     # whole episodes per epoch
  rollout_batch: 128
  global_batch: 32      # every 32 transitions take their own optimizer step...
  micro_batch: 32
  lr_schedule_unit: epoch  # ...and the LR schedule steps once per rollout epoch
  update_epochs: 4
  reference_pass: micro_batch  # the reference recomputed per micro-batch
  pipeline_stages: 1
  policy_lr: 2.0e-3
  warmup_steps: 2
  critic_warmup_epochs: 0
replay:
  scope: pool           # a replay slot draws from the whole active pool
