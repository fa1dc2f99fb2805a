"""A worker killed in the middle of a rollout or an evaluation is invisible in the results: the
restarted worker replays its episodes' actions, so weights, logs and metrics equal the run
without the kill."""

from __future__ import annotations

import json

import pytest
import torch

from recoverfly.config import load_config
from recoverfly.rl.trainer import train_stage
from recoverfly.sim.vector import VectorEnv

from test_trainer import log_lines, strip_timing, _weights


class KillingVectorEnv(VectorEnv):
    """A VectorEnv whose first worker is killed (kill -9) before the given step sends."""

    def __init__(self, *args, kill_at=(), **kwargs):
        super().__init__(*args, **kwargs)
        self.kill_at, self.calls = set(kill_at), 0

    def step_async(self, actions, group=None):
        self.calls += 1
        if self.calls in self.kill_at:
            self._backends[0].proc.kill()
            self._backends[0].proc.join()
        return super().step_async(actions, group)


@pytest.mark.parametrize("stages, workers", [(1, 1), (2, 2)])
def test_a_worker_killed_mid_rollout_leaves_weights_and_logs_unchanged(tiny_run, tmp_path, stages, workers):
    overrides, _ = tiny_run
    run = [*overrides, "ppo.policy_lr=0.01", f"ppo.pipeline_stages={stages}"]
    cfg = load_config("tiny", [*run, f"run.num_workers={workers}"])
    plain = train_stage(load_config("tiny", run), 1, out=tmp_path / "plain", progress=False)
    venvs = []

    def factory(num_envs, episode_source):
        venvs.append(KillingVectorEnv(cfg, num_envs=num_envs, num_workers=workers, episode_source=episode_source,
                                      groups=stages, kill_at=(3, 11)))
        return venvs[-1]

    killed = train_stage(cfg, 1, out=tmp_path / "killed", progress=False, venv_factory=factory)
    assert sum(v.restarts for v in venvs) == 2  # both kills happened, mid-episode
    assert strip_timing(log_lines(plain)) == strip_timing(log_lines(killed))
    a, b = _weights(plain), _weights(killed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((plain / "replay_pool.json").read_text()) == json.loads((killed / "replay_pool.json").read_text())


@pytest.mark.parametrize("layout", [["run.num_workers=1", "eval.pipeline_stages=1"],
                                    ["run.num_workers=2", "eval.pipeline_stages=2", "eval.pipeline_workers=shared"]])
def test_a_worker_killed_mid_evaluation_leaves_metrics_json_byte_identical(tiny_run, tmp_path, monkeypatch, layout):
    from recoverfly.eval import evaluate as ev
    from recoverfly.eval import runner

    overrides, cfg = tiny_run
    over = [*overrides, "eval.split=seen", "eval.seeds=[1,42]", "eval.max_episodes=2"]
    policy = str(cfg.run_dir / "init")
    plain = ev.evaluate(load_config("tiny", over), policy=policy, out=tmp_path / "plain", progress=False)
    real = runner.run_jobs
    venvs = []

    def killing(cfg, agent, jobs, on_result, **kw):
        def factory(*args, **kwargs):
            venvs.append(KillingVectorEnv(*args, kill_at=(2, 9), **kwargs))
            return venvs[-1]
        return real(cfg, agent, jobs, on_result, env_factory=factory, **kw)

    monkeypatch.setattr(ev, "run_jobs", killing)
    killed = ev.evaluate(load_config("tiny", [*over, *layout]), policy=policy, out=tmp_path / "killed",
                         progress=False)
    assert sum(v.restarts for v in venvs) == 2
    assert (plain.out_dir / "metrics.json").read_bytes() == (killed.out_dir / "metrics.json").read_bytes()
    rows = lambda d: sorted((d / "episodes.jsonl").read_text().splitlines())
    assert rows(plain.out_dir) == rows(killed.out_dir)
