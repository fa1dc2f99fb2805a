"""Seeing episodes: `eval.save_trajectories` keeps every step's position in episodes.jsonl, and
`evaluate --record N` writes N episodes per split as GIFs that fly as in the evaluation."""

from __future__ import annotations

import json
import math

import importlib.util

import imageio.v3 as iio
import pytest
from typer.testing import CliRunner

from recoverfly.cli import app
from recoverfly.data.prepare import load_dataset

runner = CliRunner()


def sets(overrides):
    return [a for o in overrides for a in ("--set", o)]


def test_trajectories_and_recorded_episodes(tiny_run, tmp_path):
    overrides, cfg = tiny_run
    out = tmp_path / "init"
    res = runner.invoke(app, ["evaluate", "-c", "tiny", *sets(overrides), "--set", "eval.save_trajectories=true",
                              "--policy", str(cfg.run_dir / "init"), "--split", "seen", "--out", str(out),
                              "--record", "1"])
    assert res.exit_code == 0, res.output
    lines = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    episodes = {e.id: e for e in load_dataset(cfg).split("test-seen")}
    for line in lines:
        path = line["trajectory"]
        assert len(path) == line["steps"] + 1 and all(len(p) == 3 for p in path)
        start = episodes[line["episode_id"]].start
        assert math.dist(path[0], (start.x, start.y, start.z)) <= cfg.eval.start_jitter_m + 1e-3  # the jittered start
        goal = episodes[line["episode_id"]].goal
        assert abs(math.dist(path[-1], goal) - line["ne"]) < 0.01  # the last entry is where it ended
        assert sum(math.dist(a, b) for a, b in zip(path, path[1:])) == pytest.approx(line["path_length"], abs=0.05)
    (video,) = sorted((out / "videos").rglob("*.gif"))
    first = lines[0] if video.name.startswith(lines[0]["episode_id"]) else lines[1]
    assert video.name == f"{first['episode_id']}-seed1.gif" and f"recorded: {video}" in res.stdout
    frames = iio.imread(video, index=None)
    assert frames.shape[0] == first["steps"] + 1  # one frame per position: it flew as in the evaluation
    assert frames.shape[1:] == (256, 512, 3)


def test_record_format_errors_are_one_line(tiny_run, tmp_path):
    overrides, _ = tiny_run
    cases = [("avi", "allowed are gif, mp4")]
    if not any(importlib.util.find_spec(m) for m in ("imageio_ffmpeg", "av")):
        cases.append(("mp4", "imageio-ffmpeg"))
    for fmt, message in cases:
        res = runner.invoke(app, ["evaluate", "-c", "tiny", *sets(overrides), "--policy", "expert",
                                  "--out", str(tmp_path / fmt), "--record", "1", "--record-format", fmt])
        assert res.exit_code == 2 and message in res.stderr and len(res.stderr.strip().splitlines()) == 1
