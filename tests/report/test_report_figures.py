"""Figure data helpers and non-empty PNG output."""

import pytest

from recoverfly.report import figures

PNG = b"\x89PNG\r\n\x1a\n"

LOG1 = [{"update": 1, "mean_return": 0.5, "events": {"collision": 3, "success": 5, "away": 1, "invalid": 7}},
        {"update": 0, "mean_return": 0.1, "events": {"timeout": 2}}]
LOG2 = [{"update": 0, "mean_return": 1.5, "events": {"collision": 1, "stuck": 2, "early_stop": 1}}]
POOL = {"entries": [{"task_id": "a", "scene": "s", "failure": "collision", "state": "active", "attempts": 1},
                    {"task_id": "b", "scene": "s", "failure": "away", "state": "solved", "attempts": 1},
                    {"task_id": "c", "scene": "s", "failure": "stuck", "state": "solved", "attempts": 2},
                    {"task_id": "d", "scene": "s", "failure": "timeout", "state": "dropped", "attempts": 2}]}
MANIFEST = {"splits": {"train": {"per_scene": {"s1": 40, "s0": 1545, "s2": 40, "s3": 17}}},
            "scenes": [{"scene_id": "s0", "role": "train"}]}


def assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG and len(data) > 1000
    assert not list(path.parent.glob("*.tmp*"))


def test_failure_event_counts_exclude_success_and_invalid():
    assert figures.failure_event_counts(LOG1 + LOG2) == {
        "collision": 4, "away": 1, "timeout": 2, "early_stop": 1, "stuck": 2}


def test_pool_states_and_returns_and_scene_counts():
    assert figures.pool_state_counts(POOL) == {"active": 1, "solved": 2, "dropped": 1}
    assert figures.return_series([LOG1, LOG2]) == [0.1, 0.5, 1.5]   # stage 1 by update, then stage 2
    assert figures.train_scene_counts(MANIFEST) == [("s0", 1545), ("s1", 40), ("s2", 40), ("s3", 17)]


def test_figures_write_pngs(tmp_path):
    paths = [
        figures.failure_events_figure(LOG1 + LOG2, tmp_path / "f" / "events.png"),
        figures.replay_states_figure(POOL, tmp_path / "f" / "pool.png"),
        figures.returns_figure({"token": [0.1, 0.5, 1.5], "sequence": [0.0, 0.2]}, tmp_path / "f" / "ret.png"),
        figures.scene_distribution_figure(MANIFEST, tmp_path / "f" / "scenes.png", rare_threshold=100),
    ]
    for p in paths:
        assert_png(p)


def test_same_input_same_png(tmp_path):
    a = figures.replay_states_figure(POOL, tmp_path / "a.png").read_bytes()
    b = figures.replay_states_figure(POOL, tmp_path / "b.png").read_bytes()
    assert a == b


def test_manifest_without_counts_raises():
    with pytest.raises(KeyError):
        figures.train_scene_counts({"scenes": []})
