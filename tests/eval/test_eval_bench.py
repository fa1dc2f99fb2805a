"""`bench evaluate`: the policy's turn and the replayed turn play the same episodes through the
same states (the replay hands back the policy's own actions), so their rate ratio is the
policy's cost alone; a replay that strays is refused, not reported."""

import re

import pytest
from typer.testing import CliRunner

from recoverfly.cli import app
from recoverfly.config import load_config


def _jobs(cfg, n):
    from recoverfly.data.prepare import load_dataset

    return [(ep, 1) for ep in load_dataset(cfg).split("test-seen")[:n]]


def test_the_replay_reproduces_every_episode_of_the_policy(tiny_run):
    from recoverfly.eval.agents import PolicyAgent
    from recoverfly.eval.bench import RecordingAgent, ReplayAgent
    from recoverfly.eval.runner import run_jobs

    overrides, _ = tiny_run
    cfg = load_config("tiny", overrides)
    jobs = _jobs(cfg, 3)
    recorder = RecordingAgent(PolicyAgent(cfg, cfg.run_dir / "init" / "policy"))
    played, replayed = [], []
    run_jobs(cfg, recorder, jobs, played.append)
    assert sorted(recorder.actions) == sorted((ep.id, 1) for ep, _ in jobs)
    assert [len(recorder.actions[(line["episode_id"], 1)]) for line in played] == [line["steps"] for line in played]
    run_jobs(cfg, ReplayAgent(recorder.actions), jobs, replayed.append, num_envs=1, num_workers=2)
    key = lambda line: line["episode_id"]
    assert sorted(replayed, key=key) == sorted(played, key=key)
    assert recorder.seconds > 0


def test_bench_evaluate_refuses_a_replay_that_strays(tiny_run, monkeypatch):
    from recoverfly.eval import bench
    from recoverfly.eval.agents import FixedAgent

    overrides, _ = tiny_run
    cfg = load_config("tiny", overrides)
    original = bench.ReplayAgent.act

    def strays(self, slots, observations):  # LAND at once: other episode ends than the policy's
        acts = original(self, slots, observations)
        return [{**a, "land": 1} for a in acts]

    monkeypatch.setattr(bench.ReplayAgent, "act", strays)
    with pytest.raises(RuntimeError, match="differ"):
        bench.bench_evaluate(cfg, FixedAgent(cfg), _jobs(cfg, 2), turns=1)


def test_bench_evaluate_prints_both_rates_and_their_ratio(tiny_run):
    overrides, cfg = tiny_run
    res = CliRunner().invoke(app, ["bench", "evaluate", "-c", "tiny", "--policy", str(cfg.run_dir / "init"),
                                   "--episodes", "2", "--turns", "2", *[a for o in overrides for a in ("--set", o)]])
    assert res.exit_code == 0, res.output
    out = res.stdout
    policy = float(re.search(r"^policy in loop\s+(\d+) env steps/s \(2 episodes of seen", out, re.M).group(1))
    replay = float(re.search(r"^replayed\s+(\d+) env steps/s", out, re.M).group(1))
    ratio = float(re.search(r"^policy/replay\s+([\d.]+)x \(pairs: [\d.]+, [\d.]+;", out, re.M).group(1))
    assert policy > 0 and replay > 0 and ratio > 0
    assert re.search(r"^policy acting\s+\d+% of the wall time, [\d.]+ ms of CPU per env step", out, re.M)
    bound = float(re.search(r"^overlap bound\s+(\d+) env steps/s", out, re.M).group(1))
    assert bound >= policy * 0.9  # no schedule beats packing the measured work onto the cores


def test_bench_evaluate_without_a_dataset_is_one_line_exit_2(tmp_path):
    res = CliRunner().invoke(app, ["bench", "evaluate", "-c", "tiny", "--policy", "fixed",
                                   "--set", f"run.dir={tmp_path}"])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and len(res.stderr.strip().splitlines()) == 1
