"""A short rollout epoch (cut off by the fresh-task budget) gets proportionally fewer passes."""

from recoverfly.rl.ppo import update_passes


def test_full_and_longer_epochs_get_all_passes():
    assert update_passes(4, 128, 128) == 4
    assert update_passes(4, 140, 128) == 4  # complete episodes overshoot the batch a little


def test_short_epochs_get_proportionally_fewer_passes_but_at_least_one():
    assert update_passes(8, 64, 128) == 4
    assert update_passes(8, 15, 128) == 1
    assert update_passes(4, 1, 128) == 1
    assert update_passes(1, 10, 128) == 1
