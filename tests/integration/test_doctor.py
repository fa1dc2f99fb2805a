"""`recoverfly doctor RUN_DIR`: a sound run is ok (exit 0); each problem is one line (exit 2)."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from recoverfly.cli import app
from recoverfly.config import load_config
from recoverfly.eval.evaluate import evaluate

runner = CliRunner()


@pytest.fixture(scope="module")
def sound_run(tiny_run, tmp_path_factory):
    """A copy of the tiny run with an expert evaluation (the dataset and init/ of tiny_run)."""
    overrides, cfg = tiny_run
    run_dir = tmp_path_factory.mktemp("doctor") / "run"
    shutil.copytree(cfg.run_dir, run_dir, ignore=shutil.ignore_patterns("eval"))
    moved = [o for o in overrides if not o.startswith("run.dir=")]
    ecfg = load_config("tiny", [f"run.dir={run_dir}", *moved, "eval.split=seen", "eval.seeds=[1,42]"])
    evaluate(ecfg, policy="expert", out=run_dir / "eval" / "expert", progress=False)
    return run_dir


def _copy(sound_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(sound_run, run_dir)
    return run_dir


def test_a_sound_run_is_ok(sound_run):
    res = runner.invoke(app, ["doctor", str(sound_run)])
    assert res.exit_code == 0, res.output
    assert "ok (3 outputs checked)" in res.stdout  # data/, init/, eval/expert/


def _edit_line(run_dir):
    path = run_dir / "data" / "train.jsonl"
    lines = path.read_text().splitlines(keepends=True)
    swap = {'"difficulty":"easy"': '"difficulty":"hard"', '"difficulty":"hard"': '"difficulty":"easy"'}
    old = next(k for k in swap if k in lines[1])
    lines[1] = lines[1].replace(old, swap[old])  # still valid JSON and schema: only the checksum tells
    path.write_text("".join(lines))
    return "train.jsonl: line 2: edited after prepare-data"


def _damaged_weights(run_dir):
    path = run_dir / "init" / "policy" / "model.safetensors"
    path.write_bytes(path.read_bytes()[:1000])
    return "model.safetensors"


def _nan_weights(run_dir):
    from safetensors.torch import load_file, save_file

    path = run_dir / "init" / "policy" / "model.safetensors"
    state = load_file(str(path))
    name = next(k for k, v in state.items() if v.is_floating_point())
    state[name][0] = float("nan")
    save_file(state, str(path), metadata={"format": "recoverfly-policy/1"})
    return "non-finite weights"


def _missing_episode(run_dir):
    path = run_dir / "eval" / "expert" / "episodes.jsonl"
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:-1]))
    return "metrics.json: does not match episodes.jsonl", "incomplete evaluation, 1 of 4 episodes missing"


def _incomplete_eval(run_dir):
    path = run_dir / "eval" / "expert"
    lines = (path / "episodes.jsonl").read_text().splitlines(keepends=True)
    (path / "episodes.jsonl").write_text("".join(lines[:-1]))
    (path / "metrics.json").unlink()
    return "metrics.json: file is missing"


def _unfinished_stage(run_dir):
    (run_dir / "init" / "train_meta.json").unlink()
    return "unfinished"


def _damaged_meta(run_dir):
    (run_dir / "eval" / "expert" / "eval_meta.json").write_bytes(b"\xff")
    return "eval_meta.json: damaged"


DAMAGES = [_edit_line, _damaged_weights, _nan_weights, _missing_episode, _incomplete_eval, _unfinished_stage,
           _damaged_meta]


@pytest.mark.parametrize("damage", DAMAGES, ids=lambda f: f.__name__.strip("_"))
def test_each_damage_is_one_line_and_exit_2(sound_run, tmp_path, damage):
    run_dir = _copy(sound_run, tmp_path)
    needles = damage(run_dir)
    needles = [needles] if isinstance(needles, str) else list(needles)
    res = runner.invoke(app, ["doctor", str(run_dir)])
    assert res.exit_code == 2, res.output
    lines = res.stdout.strip().splitlines()  # one line per problem
    assert len(lines) == len(needles) and all(n in line for n, line in zip(needles, lines)), lines
    assert "Traceback" not in res.output


def test_missing_episodes_are_counted_from_the_evaluation_config(sound_run, tmp_path):
    run_dir = _copy(sound_run, tmp_path)
    path = run_dir / "eval" / "expert"
    rows = [json.loads(x) for x in (path / "episodes.jsonl").read_text().splitlines()]
    keep = rows[:-2]
    (path / "episodes.jsonl").write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in keep))
    from recoverfly.eval.metrics import aggregate, write_metrics

    write_metrics(path / "metrics.json", aggregate(keep, [1, 42]))  # consistent, but short
    res = runner.invoke(app, ["doctor", str(run_dir)])
    assert res.exit_code == 2
    assert f"2 of {len(rows)} episodes missing" in res.stdout


def test_a_directory_that_is_no_run_is_one_line(tmp_path):
    res = runner.invoke(app, ["doctor", str(tmp_path)])
    assert res.exit_code == 2 and "holds no dataset, training or evaluation output" in res.stdout
