"""eval_meta.json names a checkpoint by its resolved path: the same evaluation reached through a
relative or an absolute path is skipped, not wiped and played again."""

import json
from types import SimpleNamespace

import pytest

from recoverfly.config import load_config
from recoverfly.errors import UserError
from recoverfly.eval import evaluate as ev


class StubAgent:
    name, fingerprint = "stage2", "fp"


@pytest.fixture
def harness(tmp_path, monkeypatch):
    """evaluate() over a 2-episode fake split whose jobs are counted instead of simulated."""
    episodes = [SimpleNamespace(id=f"e{i}", reference_length=40.0) for i in range(2)]
    monkeypatch.setattr(ev, "load_dataset", lambda cfg: SimpleNamespace(split=lambda n: episodes))
    played = []

    def run_jobs(cfg, agent, jobs, on_result):
        for ep, seed in jobs:
            played.append((ep.id, seed))
            on_result({"episode_id": ep.id, "split": "test-seen", "scene": "s", "difficulty": "easy",
                       "seed": seed, "success": True, "oracle_success": True, "ne": 1.0, "path_length": 50.0,
                       "gt_length": 60.0, "steps": 3, "termination": "success"})

    monkeypatch.setattr(ev, "run_jobs", run_jobs)
    cfg = load_config("tiny", ["eval.split=seen", "eval.seeds=[1]"])
    (tmp_path / "run" / "stage2").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    return cfg, played


def evaluate(cfg, policy, out):
    return ev.evaluate(cfg, policy=policy, out=out, agent=StubAgent(), progress=False)


def test_relative_and_absolute_policy_paths_are_one_evaluation(harness, tmp_path):
    cfg, played = harness
    evaluate(cfg, "run/stage2", tmp_path / "run" / "eval" / "final")
    assert len(played) == 2
    meta = json.loads((tmp_path / "run" / "eval" / "final" / "eval_meta.json").read_text())
    assert meta["policy"] == str((tmp_path / "run" / "stage2").resolve())
    evaluate(cfg, str(tmp_path / "run" / "stage2"), "run/eval/final")   # absolute policy, relative --out
    assert len(played) == 2                                           # skipped: nothing played again


def test_baseline_names_stay_names_and_another_policy_is_refused(harness, tmp_path):
    cfg, played = harness
    evaluate(cfg, "expert", tmp_path / "x")
    assert json.loads((tmp_path / "x" / "eval_meta.json").read_text())["policy"] == "expert"
    (tmp_path / "run" / "stage1").mkdir()
    with pytest.raises(UserError, match="another evaluation"):
        evaluate(cfg, "run/stage1", tmp_path / "x")


def test_meta_with_a_relative_path_from_an_older_version_is_kept(harness, tmp_path):
    cfg, played = harness
    out = tmp_path / "run" / "eval" / "final"
    evaluate(cfg, "run/stage2", out)
    meta_path = out / "eval_meta.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "policy": "run/stage2"}))   # as stored before the fix
    evaluate(cfg, "run/stage2", out)
    assert len(played) == 2
    assert json.loads(meta_path.read_text())["policy"] == str((tmp_path / "run" / "stage2").resolve())
