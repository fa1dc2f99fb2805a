"""Per-step event detection: the paper's Appendix B.1 events, and TravelUAV's evaluation rules.

Paper rules (training, always): one event at most per step, by priority: collision, then LAND
(success inside the target region, early_stop outside), then near-zero movement for
`still_steps` consecutive steps (success inside, stuck outside), then distance increasing
`away_steps` consecutive steps (away), then the step limit (timeout). A counter that fired is
reset, so a non-terminating event (see `cfg.terminate`) can fire again after another full run
of steps.

TravelUAV's closed-loop evaluation (`closeloop_util.py`: `update_from_env_output`,
`update_metric`, `target_distance_increasing_for_10frames`) differs in two rules, each its own
switch of `EpisodeRules` (set from `eval.*` by the evaluation):
- `far_stop="continue"`: a stop (LAND or the still rule) outside the radius sets `early_end`
  and does not end the flight: no later success is possible, and the episode ends at the first
  stop (this one included) made once oracle success was reached, at a collision or at the step
  limit.
- `away_rule="traveluav"`: the last `away_steps` distances, the start's included, never
  decrease (so `away_steps - 1` steps, hovering and turning on the spot counting too): recorded
  as a collision. It is checked, as collisions are, before the stop of the same step.
`oracle="commanded"` counts oracle success at the position the command aimed at (TravelUAV's
waypoints) instead of the position reached; the two differ only on a blocked move.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from recoverfly.config.sim import EventsConfig, SimConfig


@dataclass(frozen=True)
class EpisodeRules:
    """How an episode's stops and distance trend end it: the paper's (the defaults) or TravelUAV's."""

    far_stop: Literal["end", "continue"] = "end"
    away_rule: Literal["paper", "traveluav"] = "paper"
    oracle: Literal["achieved", "commanded"] = "achieved"


PAPER_RULES = EpisodeRules()


@dataclass(frozen=True)
class StepOutcome:
    """What the tracker decided for one step."""

    event: str | None
    terminated: bool
    truncated: bool


class EventTracker:
    """Feed it each step's achieved movement, new distance and flags; it names the event."""

    def __init__(self, cfg: EventsConfig, rules: EpisodeRules = PAPER_RULES):
        self.cfg = cfg
        self.rules = rules
        self.reset(0.0)

    def reset(self, distance: float) -> None:
        self.distance = float(distance)
        self.step_count = 0
        self.still = 0
        self.away = 0
        self.distances: deque[float] = deque([self.distance], maxlen=self.cfg.away_steps)
        self.succeeded = False
        self.early_end = False
        self.oracle_success = distance <= self.cfg.success_radius

    def inside(self, distance: float) -> bool:
        return distance <= self.cfg.success_radius

    def update(self, moved: float, distance: float, land: bool = False, collided: bool = False,
               commanded_distance: float | None = None) -> StepOutcome:
        """Advance one step. `moved` is the achieved segment length (0 for a no-op or a blocked
        move); `commanded_distance` the distance of the commanded end point (default: `distance`)."""
        cfg, rules = self.cfg, self.rules
        self.step_count += 1
        inside = self.inside(distance)
        aimed = distance if commanded_distance is None or rules.oracle == "achieved" else commanded_distance
        self.oracle_success = self.oracle_success or self.inside(aimed)
        self.still = self.still + 1 if moved < cfg.near_zero_move else 0
        self.away = self.away + 1 if distance > self.distance + 1e-9 else 0
        self.distance = float(distance)
        self.distances.append(self.distance)

        event: str | None = None
        if collided:
            event = "collision"
        elif rules.away_rule == "traveluav" and self._never_closer():
            event = "collision"
            self.distances = deque([self.distance], maxlen=cfg.away_steps)
        elif land:
            event = "success" if inside else "early_stop"
        elif self.still >= cfg.still_steps:
            event = "success" if inside else "stuck"
            self.still = 0
        elif rules.away_rule == "paper" and self.away >= cfg.away_steps:
            event = "away"
            self.away = 0
        terminated = event is not None and cfg.terminate[event]
        if rules.far_stop == "continue" and event in ("success", "early_stop", "stuck"):
            terminated = self._stop_ends(event == "success")
            if event == "success" and self.early_end:  # a stop inside after an early end is no success
                event = "early_stop" if land else "stuck"
        if event == "success":
            self.succeeded = True

        truncated = False
        if not terminated and self.step_count >= cfg.max_steps:
            # The horizon always ends the episode; a non-terminating event of this step is kept.
            if event is None:
                event = "timeout"
            if cfg.timeout_is_truncation or not cfg.terminate["timeout"]:
                truncated = True
            else:
                terminated = True
        return StepOutcome(event, terminated, truncated)

    def _never_closer(self) -> bool:
        """TravelUAV's `target_distance_increasing_for_10frames` over the last `away_steps` distances."""
        d = self.distances
        return len(d) == d.maxlen and all(b >= a for a, b in zip(list(d)[:-1], list(d)[1:]))

    def _stop_ends(self, inside: bool) -> bool:
        """TravelUAV's `update_metric` for a stop: success inside unless an early end came first;
        outside, an early end; the episode ends on a success or once oracle success is reached."""
        if inside and not self.early_end:
            return True
        self.early_end = self.early_end or not inside
        return self.oracle_success


def depth_too_close(front_depth: np.ndarray, sim_cfg: SimConfig) -> bool:
    """The paper's depth check, a collision: too large a share of front pixels closer than the limit."""
    close = np.count_nonzero(front_depth < sim_cfg.depth_collision_distance)
    return close > sim_cfg.depth_collision_fraction * front_depth.size
