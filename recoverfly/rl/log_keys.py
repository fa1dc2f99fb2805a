"""The keys of a stage's `log.jsonl` (one record per PPO update): the one home of their names.

Namespaced as SB3 and TRL log them: `rollout/` (the epoch's steps and finished episodes),
`train/` (the update), `pool/` (failure replay), `curriculum/` (fresh tasks and the budget),
`time/` (wall times, the only fields that differ between equal runs). `update` and `stage`
identify the record. Readers (the report layer, tests, bench) import the names from here;
`upgrade` renames the flat keys of logs written before the namespaces.
"""

from __future__ import annotations

UPDATE = "update"
STAGE = "stage"

# rollout/: what the epoch's rollout held
ENV_STEPS = "rollout/env_steps"  # transitions over all ranks
EPISODES = "rollout/episodes"  # episodes finished in the epoch
MEAN_RETURN = "rollout/mean_return"
SUCCESS_RATE = "rollout/success_rate"
REPLAY_SUCCESS_RATE = "rollout/replay_success_rate"
REPLAY_SHARE = "rollout/replay_share"  # share of the finished episodes that were replays
EVENTS = "rollout/events"  # {termination: count} of the finished episodes
STEP_EVENTS = "rollout/step_events"  # {event: count} raised on any step
INVALID_ACTIONS = "rollout/invalid_actions"
ADV_MEAN = "rollout/adv_mean"  # before normalisation
ADV_STD = "rollout/adv_std"

# train/: the update
LOSS = "train/loss"
POLICY_LOSS = "train/policy_loss"
VALUE_LOSS = "train/value_loss"
KL_REF = "train/kl_ref"
ENTROPY = "train/entropy"
GRAD_NORM = "train/grad_norm"
APPROX_KL = "train/approx_kl"
CLIP_FRAC = "train/clip_frac"
RATIO_MIN = "train/ratio_min"
RATIO_MAX = "train/ratio_max"
EXPLAINED_VARIANCE = "train/explained_variance"  # of the rollout values against the returns
TRANSITIONS = "train/transitions"  # this rank's transitions the update read
PASSES = "train/passes"
OPTIMIZER_STEPS = "train/optimizer_steps"
MICRO_BATCHES = "train/micro_batches"  # this rank's forward/backward chunks
VALUE_ONLY = "train/value_only"  # a critic warm-up epoch: the policy was not updated
LR_POLICY = "train/lr_policy"  # the learning rates the update used
LR_VALUE = "train/lr_value"

# pool/: failure replay
POOL_ACTIVE = "pool/active"
POOL_SOLVED = "pool/solved"
POOL_DROPPED = "pool/dropped"
REPLAYED_TASKS = "pool/replayed_tasks"  # cumulative over the stage (this rank)

# curriculum/: fresh tasks and the rollout budget
SCENE_MIX = "curriculum/scene_mix"  # {scene: finished episodes}
FRESH_TASKS = "curriculum/fresh_tasks"  # cumulative over the stage (this rank)
BUDGET_SHARE = "curriculum/budget_share"  # tasks played so far over all ranks / training tasks

# time/: wall times
ROLLOUT_S = "time/rollout_s"
UPDATE_S = "time/update_s"
TIMING = (ROLLOUT_S, UPDATE_S)

POOL_STATES = {"active": POOL_ACTIVE, "solved": POOL_SOLVED, "dropped": POOL_DROPPED}

# the flat names of logs written before the namespaces
_LEGACY = {
    "env_steps": ENV_STEPS, "episodes": EPISODES, "mean_return": MEAN_RETURN, "success_rate": SUCCESS_RATE,
    "replay_success_rate": REPLAY_SUCCESS_RATE, "replay_share": REPLAY_SHARE, "events": EVENTS,
    "step_events": STEP_EVENTS, "invalid_actions": INVALID_ACTIONS, "adv_mean": ADV_MEAN, "adv_std": ADV_STD,
    "loss": LOSS, "policy_loss": POLICY_LOSS, "value_loss": VALUE_LOSS, "kl_ref": KL_REF, "entropy": ENTROPY,
    "grad_norm": GRAD_NORM, "approx_kl": APPROX_KL, "clip_frac": CLIP_FRAC, "ratio_min": RATIO_MIN,
    "ratio_max": RATIO_MAX, "explained_variance": EXPLAINED_VARIANCE, "transitions": TRANSITIONS,
    "passes": PASSES, "minibatches": OPTIMIZER_STEPS, "lr_policy": LR_POLICY, "lr_value": LR_VALUE,
    "replayed_tasks": REPLAYED_TASKS, "scene_mix": SCENE_MIX, "fresh_tasks": FRESH_TASKS,
    "budget_share": BUDGET_SHARE, "rollout_s": ROLLOUT_S, "update_s": UPDATE_S,
}


def pool_counts(record: dict) -> dict[str, int]:
    """`{active, solved, dropped}` of a record's failure pool."""
    return {state: int(record.get(key, 0)) for state, key in POOL_STATES.items()}


def upgrade(record: dict) -> dict:
    """A record with the namespaced keys, whether it was written with them or before them."""
    out = {}
    for key, value in record.items():
        if key == "replay" and isinstance(value, dict):  # the old pool-state counts
            out.update({POOL_STATES[s]: n for s, n in value.items() if s in POOL_STATES})
        else:
            out[_LEGACY.get(key, key)] = value
    return out
