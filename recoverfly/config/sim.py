"""Config sections of the embedded benchmark world: simulator, events, reward, prompt."""

from __future__ import annotations

import math
import string
from typing import Literal

from pydantic import Field, field_validator, model_validator

from recoverfly.config.base import Section


class ActionRanges(Section):
    """Ranges of the 3-DoF command <dx, dz, dpsi>; the policy's grammar quantises the same ranges."""

    forward: tuple[float, float] = (0.0, 5.0)
    vertical: tuple[float, float] = (-5.0, 5.0)
    yaw: tuple[float, float] = (-math.pi, math.pi)
    n_bins: int = Field(99, ge=3)

    @model_validator(mode="after")
    def _ordered(self) -> "ActionRanges":
        for name in ("forward", "vertical", "yaw"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name} range must have min < max, got {lo}, {hi}")
        return self


class SimConfig(Section):
    """PyBullet world: cameras, drone footprint, altitude limits."""

    image_size: int = Field(64, ge=16, le=512, description="square camera resolution in pixels")
    fov_deg: float = Field(90.0, gt=10, lt=170)
    near: float = Field(0.1, gt=0)
    far: float = Field(150.0, gt=1)
    down_camera: bool = True
    front_pitch_deg: float = Field(15.0, ge=0, le=60, description="front camera pitched down by this, deg")
    drone_radius: float = Field(0.5, gt=0, description="swept-sphere radius for collisions, m")
    max_altitude: float = Field(60.0, gt=1, description="ceiling, m; flying above it is a collision")
    min_altitude: float = Field(0.5, ge=0, description="ground clearance, m; below it is a collision")
    depth_collision_distance: float = Field(1.0, gt=0, description="front depth closer than this counts")
    depth_collision_fraction: float = Field(0.1, gt=0, le=1, description="share of close pixels for a collision")
    actions: ActionRanges = ActionRanges()

    @model_validator(mode="after")
    def _near_before_far(self) -> "SimConfig":
        if self.near >= self.far:
            raise ValueError(f"sim.near ({self.near}) must be less than sim.far ({self.far})")
        return self


EventName = Literal["success", "collision", "stuck", "away", "early_stop", "timeout"]


class EventsConfig(Section):
    """Event definitions of the paper's Appendix B.1 and which of them end an episode."""

    success_radius: float = Field(20.0, gt=0)
    near_zero_move: float = Field(0.2, ge=0, description="a step moving less than this (m) counts as still")
    still_steps: int = Field(10, ge=1, description="consecutive still steps for success/stuck")
    away_steps: int = Field(10, ge=1, description="consecutive distance increases for continuous-away")
    max_steps: int = Field(200, ge=1)
    terminate: dict[EventName, bool] = Field(
        default_factory=lambda: {
            "success": True,
            "collision": True,
            "stuck": True,
            "away": True,
            "early_stop": True,
            "timeout": True,
        }
    )
    timeout_is_truncation: bool = Field(False, description="treat the step limit as a truncation for GAE")


class RewardConfig(Section):
    """Event-aware reward of eq. 2; values from the paper's parameter table."""

    progress_per_m: float = 0.02
    progress_min: float = -0.06
    progress_max: float = 0.06
    success: float = 3.0
    collision: float = -2.0
    timeout: float = -1.0
    early_stop: float = -0.8
    stuck: float = -1.2
    away: float = -1.5
    invalid: float = -0.5


PROMPT_FIELDS = ("direction", "description")  # what sim.prompt.format_prompt fills in


class PromptConfig(Section):
    """AerialVLA-style per-step text prompt."""

    hint: Literal["per_step", "initial", "none"] = "per_step"
    template: str = "Fly {direction} and find the target. {description}"
    max_chars: int = Field(256, ge=32, description="prompt text is cut to this many characters")

    @field_validator("template")
    @classmethod
    def _known_fields(cls, template: str) -> str:
        """Only {direction} and {description} are filled in; anything else would fail mid-run."""
        try:
            fields = [f for _, f, _, _ in string.Formatter().parse(template) if f is not None]
        except ValueError as exc:
            raise ValueError(f"not a valid template ({exc})") from None
        unknown = sorted({f for f in fields if f not in PROMPT_FIELDS})
        if unknown:
            raise ValueError(f"unknown field(s) {', '.join('{' + f + '}' for f in unknown)}; "
                             f"allowed: {', '.join('{' + f + '}' for f in PROMPT_FIELDS)}")
        return template
