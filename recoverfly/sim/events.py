"""Per-step event detection of the paper's Appendix B.1.

One event at most per step, by priority: collision, then LAND (success inside the target
region, early_stop outside), then near-zero movement for `still_steps` consecutive steps
(success inside, stuck outside), then distance increasing `away_steps` consecutive steps
(away), then the step limit (timeout). A counter that fired is reset, so a non-terminating
event (see `cfg.terminate`) can fire again after another full run of steps.
"""

from __future__ import annotations

from dataclasses import dataclass

from recoverfly.config.sim import EventsConfig


@dataclass(frozen=True)
class StepOutcome:
    """What the tracker decided for one step."""

    event: str | None
    terminated: bool
    truncated: bool


class EventTracker:
    """Feed it each step's achieved movement, new distance and flags; it names the event."""

    def __init__(self, cfg: EventsConfig):
        self.cfg = cfg
        self.reset(0.0)

    def reset(self, distance: float) -> None:
        self.distance = float(distance)
        self.step_count = 0
        self.still = 0
        self.away = 0
        self.succeeded = False
        self.oracle_success = distance <= self.cfg.success_radius

    def inside(self, distance: float) -> bool:
        return distance <= self.cfg.success_radius

    def update(self, moved: float, distance: float, land: bool = False, collided: bool = False) -> StepOutcome:
        """Advance one step. `moved` is the achieved segment length (0 for a no-op or a blocked move)."""
        cfg = self.cfg
        self.step_count += 1
        inside = self.inside(distance)
        self.oracle_success = self.oracle_success or inside
        self.still = self.still + 1 if moved < cfg.near_zero_move else 0
        self.away = self.away + 1 if distance > self.distance + 1e-9 else 0
        self.distance = float(distance)

        event: str | None = None
        if collided:
            event = "collision"
        elif land:
            event = "success" if inside else "early_stop"
        elif self.still >= cfg.still_steps:
            event = "success" if inside else "stuck"
            self.still = 0
        elif self.away >= cfg.away_steps:
            event = "away"
            self.away = 0
        if event == "success":
            self.succeeded = True

        terminated = event is not None and cfg.terminate[event]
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
