"""The CLI through Typer's CliRunner: short forms, one-line errors with exit code 2, evaluate."""

from __future__ import annotations

import json

import pytest
import yaml
from typer.testing import CliRunner

from recoverfly.cli import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, list(args))


def sets(overrides):
    return [a for o in overrides for a in ("--set", o)]


def test_config_show_prints_resolved_yaml():
    res = run("config", "show", "-c", "tiny", "--set", "ppo.clip=0.15")
    assert res.exit_code == 0
    assert "clip: 0.15" in res.stdout and "preset: tiny" in res.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["config", "show", "-c", "tiny", "--set", "ppo.clipp=1"], "did you mean 'ppo.clip'"),
        (["config", "show", "-c", "nosuch"], "unknown preset 'nosuch'"),
        (["train", "--stage", "3", "-c", "tiny"], "allowed values are 1 and 2"),
        (["evaluate", "-c", "tiny", "--seeds", "1,x"], "expected comma-separated integers"),
        (["report", "sideways", "-c", "tiny"], "allowed kinds"),
        (["study", "--study", "nosuch", "-c", "tiny"], "unknown study"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, message):
    res = run(*args)
    assert res.exit_code == 2
    assert message in res.stderr
    assert "Traceback" not in res.output and len(res.stderr.strip().splitlines()) == 1


def test_missing_prerequisites_name_the_command(tmp_path):
    res = run("evaluate", "-c", "tiny", "--set", f"run.dir={tmp_path}", "--policy", "expert")
    assert res.exit_code == 2 and "recoverfly prepare-data" in res.stderr
    res = run("train", "--stage", "1", "-c", "tiny", "--set", f"run.dir={tmp_path}")
    assert res.exit_code == 2 and "recoverfly pretrain" in res.stderr


def test_evaluate_baselines_json_and_resume(tiny_run, tmp_path):
    overrides, cfg = tiny_run
    out = tmp_path / "expert"
    res = run("evaluate", "-c", "tiny", *sets(overrides), "--policy", "expert", "--split", "seen", "--out", str(out), "--json")
    assert res.exit_code == 0, res.output
    metrics = json.loads(res.stdout)  # --json prints only the metrics (no progress bar)
    assert yaml.safe_load((out / "config.yaml").read_text())["eval"]["split"] == "seen"
    assert set(metrics) == {"seen"} and metrics["seen"]["full"]["SR"] == 100.0
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == cfg.eval.max_episodes * len(cfg.eval.seeds)
    keys = {"episode_id", "split", "scene", "difficulty", "seed", "success", "oracle_success", "ne",
            "path_length", "gt_length", "steps", "termination"}
    assert keys <= set(json.loads(lines[0]))
    # an interrupted run (last line lost) resumes and only plays what is missing
    (out / "episodes.jsonl").write_text("\n".join(lines[:-1]) + "\n")
    res = run("evaluate", "-c", "tiny", *sets(overrides), "--policy", "expert", "--split", "seen", "--out", str(out), "--json")
    assert res.exit_code == 0
    assert (out / "episodes.jsonl").read_text().splitlines() == lines
    # the same directory refuses results of another policy
    res = run("evaluate", "-c", "tiny", *sets(overrides), "--policy", "random", "--split", "seen", "--out", str(out))
    assert res.exit_code == 2 and "another evaluation" in res.stderr


def test_evaluate_default_policy_is_newest_checkpoint(tiny_run):
    overrides, cfg = tiny_run
    res = run("evaluate", "-c", "tiny", *sets(overrides), "--split", "unseen-object", "--json")
    assert res.exit_code == 0, res.output
    assert (cfg.run_dir / "eval" / "init" / "metrics.json").is_file()  # only init/ exists in this run


def test_corrupt_checkpoint_is_refused(tiny_run, tmp_path):
    import shutil

    overrides, cfg = tiny_run
    bad = tmp_path / "bad"
    shutil.copytree(cfg.run_dir / "init" / "policy", bad)
    (bad / "grammar.json").write_text(json.dumps({"n_bins": 7}))
    res = run("evaluate", "-c", "tiny", *sets(overrides), "--policy", str(bad), "--split", "seen")
    assert res.exit_code == 2 and str(bad) in res.stderr


def test_sampled_evaluation_does_not_depend_on_batching(tiny_run, tmp_path):
    """Temperature sampling draws per (episode, seed): the batch size leaves results unchanged."""
    overrides, cfg = tiny_run
    sampled = [*overrides, "eval.greedy=false", "eval.temperature=1.0", "eval.max_episodes=3"]
    lines = {}
    for num_envs in (1, 3):
        out = tmp_path / f"envs{num_envs}"
        res = run("evaluate", "-c", "tiny", *sets([*sampled, f"eval.num_envs={num_envs}"]), "--policy",
                  str(cfg.run_dir / "init"), "--split", "seen", "--out", str(out), "--json")
        assert res.exit_code == 0, res.output
        rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
        lines[num_envs] = sorted((r["episode_id"], r["seed"], r["steps"], r["path_length"]) for r in rows)
    assert lines[1] == lines[3] and len(lines[1]) == 3
