"""8-sector direction phrase (right = negative yaw side) and prompt hint modes."""

import math

import pytest

from recoverfly.config.sim import PromptConfig
from recoverfly.sim.prompt import PromptBuilder, bearing_right_deg, direction_phrase, format_prompt


def _phrase_at(angle_left_deg, yaw=0.0):
    """Target placed `angle_left_deg` to the left of the heading (positive yaw side), 50 m away."""
    a = yaw + math.radians(angle_left_deg)
    return direction_phrase(bearing_right_deg((0.0, 0.0, 10.0, yaw), (50 * math.cos(a), 50 * math.sin(a), 0.0)))


@pytest.mark.parametrize(
    "left_deg, phrase",
    [
        (0, "straight ahead"), (14, "straight ahead"), (-14, "straight ahead"),
        (-30, "forward-right"), (-59, "forward-right"), (-90, "to your right"), (-119, "to your right"),
        (-150, "to your right rear"), (30, "forward-left"), (90, "to your left"), (150, "to your left rear"),
        (179, "to your left rear"), (-179, "to your right rear"),
    ],
)
def test_sectors(left_deg, phrase):
    assert _phrase_at(left_deg) == phrase
    assert _phrase_at(left_deg, yaw=2.5) == phrase  # body frame, not world frame


def test_right_is_the_negative_y_side_at_yaw_zero():
    assert direction_phrase(bearing_right_deg((0, 0, 10, 0), (0, -30, 0))) == "to your right"
    assert direction_phrase(bearing_right_deg((0, 0, 10, 0), (0, 30, 0))) == "to your left"
    assert bearing_right_deg((0, 0, 10, 0), (0, -30, 0)) == pytest.approx(90.0)


def test_no_phrase_straight_above_the_target():
    assert direction_phrase(bearing_right_deg((3, 4, 30, 1.0), (3.1, 4.0, 0))) == ""
    assert format_prompt("", "The target is a red car.", PromptConfig()) == "Fly and find the target. The target is a red car."


def test_hint_modes():
    desc, target = "The target is a small red car.", (0.0, 50.0, 0.0)
    per = PromptBuilder(PromptConfig(hint="per_step"), desc, target)
    assert per((0, 0, 10, 0)) == "Fly to your left and find the target. The target is a small red car."
    assert per((0, 0, 10, math.pi / 2)) == "Fly straight ahead and find the target. The target is a small red car."
    init = PromptBuilder(PromptConfig(hint="initial"), desc, target)
    assert init((0, 0, 10, 0)) == per((0, 0, 10, 0))
    assert init((0, 0, 10, math.pi / 2)) == per((0, 0, 10, 0))  # first phrase kept
    none = PromptBuilder(PromptConfig(hint="none"), desc, target)
    assert none((0, 0, 10, 0)) == "Fly and find the target. The target is a small red car."


def test_prompt_is_cut_and_sanitised():
    cfg = PromptConfig(max_chars=40)
    out = format_prompt("forward-left", "Target:\n a café " + "x" * 100, cfg)
    assert len(out) == 40 and "\n" not in out and "é" not in out


def test_direction_phrases_are_every_phrase_the_sectors_give():
    from recoverfly.sim.prompt import DIRECTION_PHRASES

    given = {direction_phrase(b / 2) for b in range(-359, 361)} | {direction_phrase(None)}
    assert given == set(DIRECTION_PHRASES) and len(DIRECTION_PHRASES) == len(given)
