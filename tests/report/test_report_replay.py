"""Replay report (Table 6) between any two evaluated policies: evaluation dirs, run dirs, a
study's init dir; and Figure 6's cold-start failures read back from the stage-1 pool."""

import json

import pytest

from recoverfly.report import build, figures
from recoverfly.report.build import report
from recoverfly.rl import log_keys as K
from report_runs import episodes, make_ablation_study, write_eval, write_stage


@pytest.fixture
def run_dir(tmp_path):
    run = tmp_path / "runs" / "tiny"
    write_eval(run, "init", episodes(lambda s, i, seed: i == 0))
    write_eval(run, "final", episodes(lambda s, i, seed: i < 2 or (i == 2 and seed == 42)))
    write_stage(run, "stage1", [0.1], {"collision": 2}, pool=[
        {"task_id": "t", "scene": "s0", "failure": "collision", "state": "active", "attempts": 0}])
    return run


def rows(md):
    return [line for line in md.splitlines() if line.startswith("| ") and "---" not in line]


# init: success on episode 0; final: on 0, 1 and, for seed 42, 2 -> per split over 3 seeds
# S->S 3, S->F 0, F->S 4, F->F 5: recovery 4/9, regression 0/3, delta SR 4/12
INIT_TO_FINAL = "| Seen | 3 | 0 | 4 | 5 | +4 | 44.44 | 0.00 | +33.33 |"


def test_init_vs_final_eval_dirs_of_one_run(run_dir, tmp_path):
    out = tmp_path / "out"
    report("replay", [run_dir / "eval" / "init", run_dir / "eval" / "final"], out, formats=["md"])
    md = (out / "replay.md").read_text()
    assert "Paired outcome transitions: tiny/eval/init → tiny/eval/final" in md
    assert INIT_TO_FINAL in md and "| All Splits | 9 | 0 | 12 | 15 | +12 |" in md
    assert f"Baseline episodes: {run_dir / 'eval' / 'init' / 'episodes.jsonl'}" in md
    # the new policy was trained by the run: its Figures 6 and 7
    assert (out / "figures" / "failure_events.png").is_file() and (out / "figures" / "replay_pool.png").is_file()


def test_run_dir_arguments_use_final_and_name_it(run_dir, tmp_path):
    other = tmp_path / "runs" / "other"
    write_eval(other, "final", episodes(lambda s, i, seed: i == 0))
    report("replay", [other, run_dir], tmp_path / "out", formats=["md"])
    md = (tmp_path / "out" / "replay.md").read_text()
    assert "other (final policy) → tiny (final policy)" in md
    assert "| Seen | 3 | 0 | 4 | 5 |" in md


def test_study_init_dir_vs_variant(tmp_path):
    study = make_ablation_study(tmp_path)
    sections = build.build_sections("replay", [study / "init", study / "id2"], tmp_path / "out")
    [table] = sections[0].tables
    assert table.title == "Paired outcome transitions: init (initial policy) → id2 (final policy)"
    seen = table.rows[0]
    # init succeeds on episode 0, id2 on 0 and 2: S->S 3, S->F 0, F->S 3, F->F 6 over 3 seeds
    assert [c.value for c in seen.cells[1:6]] == [3, 0, 3, 6, 3]
    assert str(study / "init" / "eval" / "init" / "episodes.jsonl") in " ".join(table.notes)


def test_untrained_new_policy_has_no_training_figures(run_dir, tmp_path):
    [section] = build.build_sections("replay", [run_dir / "eval" / "final", run_dir / "eval" / "init"], tmp_path)
    assert section.figures == []
    assert "no training figures: tiny/eval/init is not a trained policy" in section.notes


def test_study_default_pair_unchanged(tmp_path):
    study = make_ablation_study(tmp_path)
    report("replay", [study], tmp_path / "out", formats=["md"])
    md = (tmp_path / "out" / "ablations_replay.md").read_text()
    assert "ID 1 → ID 2" in md and "| Seen | 3 | 3 | 3 | 3 | +0 |" in md


# -- Figure 6: the cold start ---------------------------------------------------------------
# Update 1: 10 episodes, 2 of them replays (1 solved, 1 failed); 4 failure events, so 3 fresh
# failures; the pool holds 8 entries after it, so the first 5 entries were seeded.
UPDATE1 = {K.UPDATE: 1, K.EPISODES: 10, K.REPLAY_SHARE: 0.2, K.REPLAY_SUCCESS_RATE: 0.5,
           K.EVENTS: {"collision": 3, "stuck": 1, "success": 6}, K.INVALID_ACTIONS: 0,
           K.POOL_ACTIVE: 7, K.POOL_SOLVED: 1, K.POOL_DROPPED: 0, K.MEAN_RETURN: 0.0}
UPDATE2 = {**UPDATE1, K.UPDATE: 2, K.EVENTS: {"collision": 2, "success": 8}, K.POOL_ACTIVE: 8, K.POOL_SOLVED: 2}
# the same two records as logs wrote them before the namespaced keys
LEGACY = [{"update": 1, "episodes": 10, "replay_share": 0.2, "replay_success_rate": 0.5,
           "events": {"collision": 3, "stuck": 1, "success": 6}, "invalid_actions": 0,
           "replay": {"active": 7, "solved": 1, "dropped": 0}, "mean_return": 0.0},
          {"update": 2, "episodes": 10, "replay_share": 0.2, "replay_success_rate": 0.5,
           "events": {"collision": 2, "success": 8}, "invalid_actions": 0,
           "replay": {"active": 8, "solved": 2, "dropped": 0}, "mean_return": 0.0}]
POOL = {"entries": [{"task_id": f"t{i}", "scene": "s0", "failure": f, "state": "active", "attempts": 0}
                    for i, f in enumerate(["collision", "timeout", "collision", "away", "collision",
                                           "collision", "stuck", "collision", "collision", "collision"])]}


def test_cold_start_failures_from_first_update_and_pool():
    assert figures.cold_start_failures([UPDATE2, UPDATE1], POOL) == {"collision": 3, "timeout": 1, "away": 1}
    no_replay = {**UPDATE1, K.REPLAY_SHARE: 0.0, K.POOL_ACTIVE: 0, K.POOL_SOLVED: 0}
    assert figures.cold_start_failures([no_replay], {"entries": []}) == {}
    assert figures.cold_start_failures([{K.UPDATE: 1, K.EVENTS: {}}], POOL) is None


def test_logs_written_before_the_namespaced_keys_read_the_same():
    assert [K.upgrade(r) for r in LEGACY] == [UPDATE1, UPDATE2]


@pytest.mark.parametrize("records", [[UPDATE1, UPDATE2], LEGACY], ids=["namespaced", "legacy"])
def test_replay_figures_add_the_cold_start(tmp_path, monkeypatch, records):
    run = tmp_path / "run"
    (run / "stage1").mkdir(parents=True)
    (run / "stage1" / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (run / "stage1" / "replay_pool.json").write_text(json.dumps(POOL))
    seen = {}
    real = figures.failure_events_figure

    def spy(records, path, cold_start=None):
        seen["cold"], seen["logged"] = cold_start, figures.failure_event_counts(records)
        return real(records, path, cold_start)

    monkeypatch.setattr(figures, "failure_events_figure", spy)
    section = build.training_figures(run, tmp_path / "fig")
    assert seen["cold"] == {"collision": 3, "timeout": 1, "away": 1}
    assert sum(seen["logged"].values()) == 6            # the logged events alone miss the 5 seeded
    assert (tmp_path / "fig" / "failure_events.png").read_bytes()[:4] == b"\x89PNG"
    assert any("replay_pool" in p.name for p in section.figures)


def test_missing_eval_dir_is_named(run_dir, tmp_path):
    (run_dir / "eval" / "expert").mkdir()             # started, no episode finished
    report("replay", [run_dir / "eval" / "expert", run_dir / "eval" / "final"], tmp_path / "out", formats=["md"])
    md = (tmp_path / "out" / "replay.md").read_text()
    assert f"missing: {run_dir / 'eval' / 'expert' / 'episodes.jsonl'}" in md and "| Seen | – |" in md


def test_table6_pools_training_seeds_pair_by_pair(tmp_path):
    """Two runs with training seeds 0 and 1: seed 0 pairs with seed 0, 1 with 1, counts summed."""
    base, new = tmp_path / "runs" / "base", tmp_path / "runs" / "new"
    for run, seeds in ((base, (lambda s, i, seed: i == 0, lambda s, i, seed: i < 2)),
                       (new, (lambda s, i, seed: i < 2, lambda s, i, seed: i < 2))):
        write_eval(run, "final", episodes(seeds[0]))
        write_eval(run / "seed1", "final", episodes(seeds[1]))
        (run / "train_seeds.json").write_text(json.dumps({"seeds": {"0": ".", "1": "seed1"}}))
    report("replay", [base, new], tmp_path / "out", formats=["md"])
    md = (tmp_path / "out" / "replay.md").read_text()
    # seed 0: S->S 3, F->S 3, F->F 6 per split; seed 1: S->S 6, F->F 6 -> summed
    assert "| Seen | 9 | 0 | 3 | 12 | +3 |" in md
    assert "Pooled over training seeds 0, 1" in md


def test_figures_6_and_7_sum_the_training_seeds(tmp_path, monkeypatch):
    run = tmp_path / "runs" / "two"
    entry = {"task_id": "t", "scene": "s0", "failure": "collision", "state": "active", "attempts": 0}
    write_stage(run, "stage1", [0.1], {"collision": 2}, pool=[entry])
    write_stage(run / "seed1", "stage1", [0.2], {"collision": 3, "stuck": 1}, pool=[entry, {**entry, "state": "solved"}])
    (run / "train_seeds.json").write_text(json.dumps({"seeds": {"0": ".", "1": "seed1"}}))
    seen = {}
    monkeypatch.setattr(figures, "failure_events_figure",
                        lambda records, path, cold=None: seen.setdefault("events", figures.failure_event_counts(records)))
    monkeypatch.setattr(figures, "replay_states_figure",
                        lambda pool, path: seen.setdefault("pool", figures.pool_state_counts(pool)))
    section = build.training_figures(run, tmp_path / "fig")
    assert seen["events"]["collision"] == 5 and seen["events"]["stuck"] == 1
    assert seen["pool"]["active"] == 2 and seen["pool"]["solved"] == 1
    assert any("summed over training seeds 0, 1" in n for n in section.notes)
