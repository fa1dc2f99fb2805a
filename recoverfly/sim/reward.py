"""The event-aware step reward of the paper's eq. 2.

r_t = clip(k * (D_{t-1} - D_t), r_min, r_max) + R(event_t) [+ invalid penalty], with
D the 3-D distance to the target and every constant from `cfg.reward`.
"""

from __future__ import annotations

from recoverfly.config.sim import RewardConfig

EVENT_NAMES = ("success", "collision", "stuck", "away", "early_stop", "timeout")


def reward_terms(
    prev_distance: float, distance: float, event: str | None, invalid: bool, cfg: RewardConfig
) -> dict[str, float]:
    """The three parts of the step reward, for logging: progress, event, invalid."""
    raw = cfg.progress_per_m * (prev_distance - distance)
    progress = min(max(raw, cfg.progress_min), cfg.progress_max)
    if event is not None and event not in EVENT_NAMES:
        raise ValueError(f"unknown event {event!r}; expected one of {EVENT_NAMES}")
    ev = float(getattr(cfg, event)) if event is not None else 0.0
    return {"progress": float(progress), "event": ev, "invalid": float(cfg.invalid) if invalid else 0.0}


def step_reward(
    prev_distance: float, distance: float, event: str | None, invalid: bool, cfg: RewardConfig
) -> float:
    """Eq. 2: clipped progress plus the event's reward plus the invalid-action penalty."""
    return sum(reward_terms(prev_distance, distance, event, invalid, cfg).values())
