"""Eq. 2 reward values from the paper's parameter table."""

import pytest

from recoverfly.config.sim import RewardConfig
from recoverfly.sim.reward import reward_terms, step_reward

R = RewardConfig()


@pytest.mark.parametrize(
    "prev, now, event, invalid, expected",
    [
        (100.0, 99.0, None, False, 0.02),  # 1 m closer
        (100.0, 98.5, None, False, 0.03),
        (100.0, 90.0, None, False, 0.06),  # clipped at +0.06
        (100.0, 110.0, None, False, -0.06),  # clipped at -0.06
        (100.0, 102.0, None, False, -0.04),
        (21.0, 19.0, "success", False, 3.04),
        (10.0, 10.0, "collision", False, -2.0),
        (10.0, 10.0, "timeout", False, -1.0),
        (50.0, 50.0, "early_stop", False, -0.8),
        (50.0, 50.0, "stuck", True, -1.2 - 0.5),
        (50.0, 52.0, "away", False, -1.5 - 0.04),
        (50.0, 50.0, None, True, -0.5),
    ],
)
def test_step_reward(prev, now, event, invalid, expected):
    assert step_reward(prev, now, event, invalid, R) == pytest.approx(expected)


def test_terms_and_config_values():
    cfg = RewardConfig(progress_per_m=0.1, progress_max=1.0, success=10.0)
    t = reward_terms(5.0, 2.0, "success", False, cfg)
    assert t == pytest.approx({"progress": 0.3, "event": 10.0, "invalid": 0.0})
    with pytest.raises(ValueError):
        step_reward(1.0, 1.0, "crashed", False, R)
