"""`evaluate --split val`: the validation split, `--split all` = the three test splits, and one
clear line for a dataset written before val existed."""

import json
import shutil

from typer.testing import CliRunner

from recoverfly.cli import app


def _run(*args):
    return CliRunner().invoke(app, list(args))


def _sets(overrides):
    return [a for o in overrides for a in ("--set", o)]


def test_evaluate_val_plays_the_val_split_only(tiny_run, tmp_path):
    overrides, cfg = tiny_run
    res = _run("evaluate", "-c", "tiny", *_sets(overrides), "--policy", "expert", "--split", "val",
               "--out", str(tmp_path / "val"), "--json")
    assert res.exit_code == 0, res.output
    assert set(json.loads(res.stdout)) == {"val"}
    lines = [json.loads(x) for x in (tmp_path / "val" / "episodes.jsonl").read_text().splitlines()]
    assert {x["split"] for x in lines} == {"val"} and len(lines) == cfg.eval.max_episodes


def test_all_means_the_three_test_splits(tiny_run, tmp_path):
    overrides, _ = tiny_run
    res = _run("evaluate", "-c", "tiny", *_sets([*overrides, "eval.max_episodes=1"]), "--policy", "fixed",
               "--split", "all", "--out", str(tmp_path / "all"), "--json")
    assert res.exit_code == 0, res.output
    assert list(json.loads(res.stdout)) == ["seen", "unseen-map", "unseen-object"]


def test_a_dataset_without_val_is_one_line(tiny_run, tmp_path):
    overrides, cfg = tiny_run
    data = tmp_path / "old-data"
    shutil.copytree(cfg.data_dir, data)
    manifest = json.loads((data / "manifest.json").read_text())
    del manifest["splits"]["val"]
    (data / "manifest.json").write_text(json.dumps(manifest))
    (data / "val.jsonl").unlink()
    out = tmp_path / "never"
    res = _run("evaluate", "-c", "tiny", *_sets([*overrides, f"data.dir={data}"]), "--policy", "expert",
               "--split", "val", "--out", str(out))
    assert res.exit_code == 2
    assert "dataset has no val split; rerun prepare-data --force" in res.stderr
    assert "Traceback" not in res.output and len(res.stderr.strip().splitlines()) == 1
    assert not out.exists()  # refused before anything was written
