"""AerialVLA's per-step text prompt: an 8-sector direction phrase plus the object description.

The phrase comes from the body-frame bearing to the target (privileged). The benchmark's
sector table (the paper's prompt, after AerialVLA) states the bearing with right positive; in
our convention positive yaw turns left, so right is the negative-yaw side.
"""

from __future__ import annotations

import math
import string

from recoverfly.config.sim import PromptConfig
from recoverfly.sim.kinematics import wrap_bearing

PROMPT_CHARSET = string.ascii_letters + string.digits + string.punctuation + " "
_ALLOWED = frozenset(PROMPT_CHARSET)
HORIZONTAL_EPS_M = 0.5  # closer than this horizontally, the bearing is meaningless: no phrase
# Every phrase `direction_phrase` can return, '' (no bearing) last: the tokenizer's corpus.
DIRECTION_PHRASES = ("straight ahead", "forward-right", "to your right", "to your right rear",
                     "forward-left", "to your left", "to your left rear", "")


def bearing_right_deg(pose: tuple[float, float, float, float], target: tuple[float, float, float]) -> float | None:
    """Body-frame bearing to the target in degrees, right positive, in (-180, 180]; None if above it."""
    x, y, _z, yaw = pose
    dx, dy = target[0] - x, target[1] - y
    if math.hypot(dx, dy) < HORIZONTAL_EPS_M:
        return None
    return -math.degrees(wrap_bearing(math.atan2(dy, dx) - yaw))


def direction_phrase(bearing_right: float | None) -> str:
    """The 8-sector phrase of the benchmark's table ('' when the bearing is undefined)."""
    if bearing_right is None:
        return ""
    a = abs(bearing_right)
    side = "right" if bearing_right > 0 else "left"
    if a <= 15.0:
        return "straight ahead"
    if a <= 60.0:
        return f"forward-{side}"
    if a <= 120.0:
        return f"to your {side}"
    return f"to your {side} rear"


def format_prompt(direction: str, description: str, cfg: PromptConfig) -> str:
    """Fill the template; an empty phrase leaves no double space behind. Characters outside
    `PROMPT_CHARSET` become spaces (the observation space's charset); cut to `max_chars`."""
    text = cfg.template.format(direction=direction if cfg.hint != "none" else "", description=description)
    if not _ALLOWED.issuperset(text):
        text = "".join(ch if ch in _ALLOWED else " " for ch in text)
    return " ".join(text.split())[: cfg.max_chars]


class PromptBuilder:
    """Keeps the episode's description and, for `hint: initial`, the first step's phrase."""

    def __init__(self, cfg: PromptConfig, description: str, target: tuple[float, float, float]):
        self.cfg = cfg
        self.description = description
        self.target = target
        self._initial: str | None = None

    def __call__(self, pose: tuple[float, float, float, float]) -> str:
        phrase = direction_phrase(bearing_right_deg(pose, self.target))
        if self.cfg.hint == "initial":
            if self._initial is None:
                self._initial = phrase
            phrase = self._initial
        return format_prompt(phrase, self.description, self.cfg)
