"""The reports accept val results: their own table and column, never part of Avg. or 'All Splits'."""

from recoverfly.eval.transitions import transitions_by_split
from recoverfly.report.build import main_section
from recoverfly.report.tables import Entry, ablation_table, main_table, ppo_table, replay_table


def _with_val(helpers, tests, val):
    return {**helpers.sr_metrics(dict(zip(helpers.SPLITS, tests))), **helpers.sr_metrics({"val": val})}


def test_sr_tables_add_a_val_column_after_avg_which_leaves_it_out(helpers):
    init = Entry("BC init", _with_val(helpers, (30.0, 20.0, 10.0), 90.0))
    v1 = Entry("ID 1", _with_val(helpers, (40.0, 20.0, 30.0), 50.0), components={"failure_replay": False})
    t = ablation_table(init, [v1], ["failure_replay"])
    keys = [c.key for c in t.columns]
    assert keys[-5:] == ["seen", "unseen-map", "unseen-object", "avg", "val"]
    avg, val = keys.index("avg"), keys.index("val")
    assert [r.cells[avg].value for r in t.rows] == [20.0, 30.0]
    assert [r.cells[val].value for r in t.rows] == [90.0, 50.0] and t.rows[1].cells[val].delta == -40.0
    no_val = ablation_table(Entry("BC init", helpers.sr_metrics(dict(zip(helpers.SPLITS, (1, 2, 3))))), [], [])
    assert "val" not in [c.key for c in no_val.columns]
    assert [r.label for r in ppo_table([init, v1]).rows] == ["Seen", "Unseen Map", "Unseen Object", "Val"]
    assert main_table("val", [init]).title == "Comparison on the Validation set"


def test_main_report_shows_val_only_where_it_was_evaluated(helpers, tmp_path):
    run = tmp_path / "run"
    helpers.write_json(run / "eval" / "init" / "metrics.json", _with_val(helpers, (1.0, 2.0, 3.0), 4.0))
    section = main_section(run)
    assert [t.name for t in section.tables] == ["main_seen", "main_unseen-map", "main_unseen-object", "main_val"]
    helpers.write_json(run / "eval" / "init" / "metrics.json", helpers.sr_metrics({"seen": 1.0}))
    notes = main_section(run).notes
    assert any("no unseen-map results" in n for n in notes) and not any("no val results" in n for n in notes)


def _result(eid, split, success):
    return {"episode_id": eid, "split": split, "scene": "s", "difficulty": "easy", "seed": 1, "success": success,
            "oracle_success": success, "ne": 1.0, "path_length": 50.0, "gt_length": 60.0, "steps": 9,
            "termination": "success" if success else "collision"}


def test_replay_all_splits_means_the_test_splits_and_val_is_its_own_row():
    base = [_result("a", "test-seen", False), _result("v", "val", False)]
    new = [_result("a", "test-seen", True), _result("v", "val", True)]
    by_split = transitions_by_split(base, new)
    assert by_split["all"]["FS"] == 1 and by_split["val"]["FS"] == 1
    assert [r.label for r in replay_table(by_split, "t").rows] == ["Seen", "All Splits", "Val"]
