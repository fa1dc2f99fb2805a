"""Figure data helpers and non-empty PNG output."""

import json

import pytest

from recoverfly.report import figures
from recoverfly.rl import log_keys as K

PNG = b"\x89PNG\r\n\x1a\n"

LOG1 = [{K.UPDATE: 1, K.MEAN_RETURN: 0.5, K.EVENTS: {"collision": 3, "success": 5, "away": 1, "invalid": 7}},
        {K.UPDATE: 0, K.MEAN_RETURN: 0.1, K.EVENTS: {"timeout": 2}}]
LOG2 = [{K.UPDATE: 0, K.MEAN_RETURN: 1.5, K.EVENTS: {"collision": 1, "stuck": 2, "early_stop": 1}}]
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


def test_rare_scenes_marked_by_the_curriculum_threshold(tmp_path):
    assert figures.scene_rarity(MANIFEST, 100) == [("s0", 1545, False), ("s1", 40, True), ("s2", 40, True),
                                                   ("s3", 17, True)]
    assert not any(rare for *_, rare in figures.scene_rarity(MANIFEST, None))
    marked = figures.scene_distribution_figure(MANIFEST, tmp_path / "marked.png", rare_threshold=100)
    plain = figures.scene_distribution_figure(MANIFEST, tmp_path / "plain.png")
    assert_png(marked)
    assert marked.read_bytes() != plain.read_bytes()      # colours and legend


def test_report_passes_rare_threshold_to_figure_9(tmp_path, monkeypatch):
    from recoverfly.report.build import report

    run = tmp_path / "run"
    (run / "data").mkdir(parents=True)
    (run / "data" / "manifest.json").write_text(json.dumps(MANIFEST))
    (run / "eval" / "final").mkdir(parents=True)
    (run / "eval" / "final" / "metrics.json").write_text(json.dumps({"seen": {}}))
    seen = []
    real = figures.scene_distribution_figure
    monkeypatch.setattr(figures, "scene_distribution_figure",
                        lambda m, path, rare_threshold=None: seen.append(rare_threshold) or real(m, path, rare_threshold))
    report("all", [run], tmp_path / "a", formats=["md"], rare_threshold=5)
    report("all", [run], tmp_path / "b", formats=["md"])
    assert seen == [5, None]
    assert "rare scenes not marked" in (tmp_path / "b" / "report.md").read_text()
    assert "rare scenes not marked" not in (tmp_path / "a" / "report.md").read_text()


def test_cold_start_segment_figure(tmp_path):
    path = figures.failure_events_figure(LOG1 + LOG2, tmp_path / "cold.png", cold_start={"collision": 5, "away": 2})
    assert_png(path)
    assert path.read_bytes() != figures.failure_events_figure(LOG1 + LOG2, tmp_path / "plain.png").read_bytes()
