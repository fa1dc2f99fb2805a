"""Training seeds of a run: where they live and how their evaluations are pooled."""

import json

import pytest

from recoverfly.errors import DataError
from recoverfly.eval.metrics import aggregate
from recoverfly.report.build import report
from recoverfly.report.runs import ROOT_SEED, load_evaluations, pooled_metrics, seed_runs
from report_runs import episodes, write_eval


def test_seed_runs_from_the_listing_or_the_run_itself(tmp_path):
    assert seed_runs(tmp_path) == {ROOT_SEED: tmp_path}
    (tmp_path / "train_seeds.json").write_text(json.dumps({"seeds": {"0": ".", "1": "seed1"}}))
    assert seed_runs(tmp_path) == {"0": tmp_path / ".", "1": tmp_path / "seed1"}
    (tmp_path / "train_seeds.json").write_text("[1, 2]")
    with pytest.raises(DataError, match="train_seeds.json"):
        seed_runs(tmp_path)


def test_pooled_metrics_average_training_seeds_within_each_evaluation_seed():
    a = aggregate(episodes(lambda s, i, seed: i == 0))            # SR 25 on every seed
    b = aggregate(episodes(lambda s, i, seed: i < 3))             # SR 75
    short = aggregate([r for r in episodes(lambda s, i, seed: True) if not r["episode_id"].endswith("-3")])
    pooled = pooled_metrics({"0": a, "1": b})
    assert pooled["seen"]["full"]["SR"] == 50.0 and pooled["seen"]["per_seed"]["42"]["full"]["n"] == 4
    assert pooled["seen"]["terminations"]["collision"] == a["seen"]["terminations"]["collision"] + 3
    # a training seed with fewer episodes makes the pooled seed incomplete (the table then names it)
    assert pooled_metrics({"0": a, "2": short})["seen"]["per_seed"]["1"]["full"]["n"] == 3


def test_a_missing_training_seed_is_named_and_left_out(tmp_path):
    run = tmp_path / "run"
    write_eval(run, "init", episodes(lambda s, i, seed: i == 0))
    write_eval(run, "final", episodes(lambda s, i, seed: i < 2))
    (run / "train_seeds.json").write_text(json.dumps({"seeds": {"0": ".", "1": "seed1"}}))
    metrics, eps, notes = load_evaluations({"0": run / "eval" / "final", "1": run / "seed1" / "eval" / "final"})
    assert set(eps) == {"0"} and metrics["seen"]["full"]["SR"] == 50.0
    assert notes == [f"training seed 1 missing ({run / 'seed1' / 'eval' / 'final' / 'metrics.json'}): left out"]
    report("main", [run], tmp_path / "out", formats=["md"])
    assert "RecoverFly — training seed 1 missing" in (tmp_path / "out" / "main_seen.md").read_text()
