"""`recoverfly pipeline` on tiny: the whole chain, skip on re-run, re-run only what a change touches."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from conftest import TINY_RUN
from recoverfly.cli import app

runner = CliRunner()


def mtimes(run_dir):
    """Every output file's mtime (not the lock files: each run writes its pid there)."""
    return {str(p.relative_to(run_dir)): p.stat().st_mtime_ns for p in run_dir.rglob("*")
            if p.is_file() and not p.name.endswith(".lock")}


def pipeline(run_dir, *extra):
    args = ["pipeline", "-c", "tiny", "--out", str(run_dir), "--seeds", "1"]
    for o in [*TINY_RUN, "ppo.rollout_epochs=1", *extra]:
        args += ["--set", o]
    return runner.invoke(app, args)


def test_pipeline_runs_skips_and_reruns_only_dependents(tmp_path):
    run_dir = tmp_path / "run"
    res = pipeline(run_dir)
    assert res.exit_code == 0, res.output
    for name in ("expert", "random", "fixed", "init", "final"):
        metrics = json.loads((run_dir / "eval" / name / "metrics.json").read_text())
        assert set(metrics) == {"seen", "unseen-map", "unseen-object"}
    assert (run_dir / "stage1" / "policy").is_dir() and (run_dir / "stage2" / "policy").is_dir()
    report = (run_dir / "report" / "report.md").read_text()
    assert "RecoverFly" in report and "Expert" in report
    assert "A small-scale run: preset `tiny`, 82 training episodes (1% of the paper's 7922)" in report

    before = mtimes(run_dir)
    res = pipeline(run_dir)
    assert res.exit_code == 0, res.output
    after = mtimes(run_dir)
    unchanged = [k for k in before if not k.startswith("report/")]
    assert all(after[k] == before[k] for k in unchanged)  # nothing but the report was rewritten

    res = pipeline(run_dir, "ppo.clip=0.1")  # touches RL only: data, init and baselines stay
    assert res.exit_code == 0, res.output
    again = mtimes(run_dir)
    for kept in ("data/train.jsonl", "init/log.jsonl", "eval/expert/episodes.jsonl", "eval/init/episodes.jsonl"):
        assert again[kept] == before[kept]
    for redone in ("stage1/log.jsonl", "stage2/log.jsonl", "eval/final/episodes.jsonl"):
        assert again[redone] != before[redone]

    # A study reuses the run's dataset, initial policy and the pipeline's evaluation of it.
    args = ["study", "--study", "ppo", "-c", "tiny", "--set", f"run.dir={run_dir}", "--seeds", "1"]
    for o in [*TINY_RUN, "ppo.rollout_epochs=1"]:
        args += ["--set", o]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    study = run_dir / "studies" / "ppo"
    assert (study / "init/eval/init/episodes.jsonl").read_text() == (run_dir / "eval/init/episodes.jsonl").read_text()
    for variant in ("sequence", "token"):
        assert json.loads((study / variant / "eval/final/metrics.json").read_text()).keys() == {
            "seen", "unseen-map", "unseen-object"}
    assert (study / "report" / "ppo.md").is_file()
    final = mtimes(run_dir)
    assert all(final[k] == again[k] for k in ("data/train.jsonl", "init/log.jsonl", "eval/init/episodes.jsonl"))


def test_interrupted_pipeline_resumes_where_it_stopped(tmp_path, monkeypatch):
    """Killed after stage 2's first epoch checkpoint: the re-run keeps the dataset, the initial
    policy and stage 1, continues stage 2 from its checkpoint and finishes the chain."""
    import recoverfly.rl.trainer as trainer

    real = trainer.train_stage

    def killed_in_stage2(cfg, stage, *args, **kwargs):
        if stage == 2:
            real(cfg, stage, *args, **{**kwargs, "stop_after": 1})
            raise RuntimeError("killed")
        return real(cfg, stage, *args, **kwargs)

    run_dir = tmp_path / "run"
    monkeypatch.setattr(trainer, "train_stage", killed_in_stage2)
    res = pipeline(run_dir, "ppo.rollout_epochs=2")
    assert res.exit_code != 0 and "killed" in str(res.exception)
    assert (run_dir / "stage2" / "train_state.pt").is_file() and not (run_dir / "stage2" / "policy").exists()
    before = mtimes(run_dir)
    first_epoch = (run_dir / "stage2" / "log.jsonl").read_text().splitlines()
    monkeypatch.setattr(trainer, "train_stage", real)
    res = pipeline(run_dir, "ppo.rollout_epochs=2")
    assert res.exit_code == 0, res.output
    after = mtimes(run_dir)
    for kept in ("data/train.jsonl", "init/log.jsonl", "stage1/log.jsonl", "stage1/train_meta.json"):
        assert after[kept] == before[kept]
    lines = (run_dir / "stage2" / "log.jsonl").read_text().splitlines()
    assert len(first_epoch) == 1 and len(lines) == 2 and lines[0] == first_epoch[0]  # continued, not redone
    assert (run_dir / "eval" / "final" / "metrics.json").is_file() and (run_dir / "report" / "report.md").is_file()
