"""RL stages with `ppo.rollout=steps`: exact epoch sizes, rollout-cut bootstraps, episodes that
run on across epochs, and resume mid-episode; plus resume of a stage its budget ended."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from recoverfly.rl import log_keys as K
from recoverfly.rl.trainer import train_stage
from test_trainer import _weights, cfg_with, log_lines, strip_timing

STEPS = ["ppo.rollout=steps", "ppo.num_envs=2", "ppo.rollout_batch=8", "ppo.global_batch=4", "ppo.micro_batch=4",
         "ppo.fresh_fraction=null"]


def _assert_same_run(a: Path, b: Path) -> None:
    assert strip_timing(log_lines(a)) == strip_timing(log_lines(b))
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert json.loads((a / "replay_pool.json").read_text()) == json.loads((b / "replay_pool.json").read_text())


def test_collector_cuts_epochs_exactly_and_episodes_run_on(tiny_run):
    """4 steps per slot per epoch: each epoch holds exactly 8 transitions; a cut episode's last
    step bootstraps from V(the state it reached), and the next epoch starts from that state."""
    from recoverfly.data.prepare import load_dataset
    from recoverfly.policy.checkpoint import load_policy
    from recoverfly.policy.decode import act
    from recoverfly.policy.inputs import build_inputs
    from recoverfly.rl.rollout import Collector
    from recoverfly.sim.vector import VectorEnv

    cfg = cfg_with(tiny_run, *STEPS)
    train = load_dataset(cfg).split("train")
    tasks = iter(train * 10)
    policy = load_policy(cfg.run_dir / "init" / "policy", cfg)
    factory = lambda num_envs, episode_source: VectorEnv(cfg, num_envs=num_envs, episode_source=episode_source)
    collector = Collector(policy, factory, 2, 0.6, torch.Generator().manual_seed(0))
    draw = lambda: (next(tasks), False)
    try:
        first = collector.collect_epoch(draw, 8, "steps", 0.995, 0.97)
        buf = first.buffer
        assert len(first) == 8 and buf.advantages.shape == (8,)
        cut = [i for i in range(len(buf)) if buf.cut[i]]
        # one cut per running episode that took a step (a slot may have just reset into its next)
        running = {s: f for s, f in collector.state_dict()["flights"].items() if f["actions"]}
        assert len(cut) == len(running) > 0
        for i in range(len(buf)):
            assert buf.task_ids[i] and not (buf.cut[i] and (buf.terminated[i] or buf.truncated[i]))
        obs_next = [collector._obs[s] for s in sorted(running)]
        from recoverfly.rl.rollout import policy_obs

        values = act(policy, build_inputs(policy, [policy_obs(o) for o in obs_next]), greedy=True).values
        assert buf.next_values[cut].tolist() == pytest.approx(values.tolist(), abs=1e-6)
        second = collector.collect_epoch(draw, 8, "steps", 0.995, 0.97)
        assert len(second) == 8
        for slot in sorted(running):  # the episode went on from the state reached
            cont = second.buffer.task_ids.index(running[slot]["task_id"])
            np.testing.assert_array_equal(second.buffer.obs(cont)["front_rgb"],
                                          policy_obs(obs_next[sorted(running).index(slot)])["front_rgb"])
        outcomes = first.outcomes + second.outcomes
        assert all(o.steps >= 1 for o in outcomes)
    finally:
        collector.close()


def test_steps_resume_mid_episode_equals_uninterrupted_run(tiny_run, tmp_path):
    cfg = cfg_with(tiny_run, *STEPS, "ppo.rollout_epochs=3", "ppo.policy_lr=0.01", "run.num_workers=1")
    full = train_stage(cfg, 1, out=tmp_path / "full", progress=False)
    lines = log_lines(full)
    assert [r[K.ENV_STEPS] for r in lines] == [8, 8, 8]  # exactly rollout_batch per epoch
    cut = train_stage(cfg, 1, out=tmp_path / "cut", progress=False, stop_after=1)
    state = torch.load(cut / "train_state.pt", weights_only=False)
    running = state["extra"]["ranks"][0]["collector"]
    assert running["flights"]  # the cut fell inside episodes
    _assert_checkpoint_holds_the_state(cut, state, cfg)
    train_stage(cfg, 1, out=cut, progress=False, resume=True)
    _assert_same_run(full, cut)
    assert not (cut / "checkpoint").exists()  # the finished stage's policy/ supersedes it


def _assert_checkpoint_holds_the_state(stage_dir: Path, state: dict, cfg) -> None:
    """The interrupted stage's `checkpoint/` is a policy checkpoint of the saved epoch's weights."""
    from recoverfly.policy.checkpoint import load_policy

    policy = load_policy(stage_dir / "checkpoint", cfg)
    params = dict(policy.named_parameters())
    assert state["weights"] and all(torch.equal(params[k], v) for k, v in state["weights"].items())


def test_resume_after_the_budget_ended_the_stage(tiny_run, tmp_path):
    """A kill after the last epoch's checkpoint but before the final save: --resume finishes."""
    cfg = cfg_with(tiny_run, "ppo.fresh_fraction=0.05", "ppo.rollout_epochs=5", "replay.enabled=false")
    full = train_stage(cfg, 1, out=tmp_path / "full", progress=False)
    n = len(log_lines(full))
    assert n < 5  # the budget ended the stage
    cut = train_stage(cfg, 1, out=tmp_path / "cut", progress=False, stop_after=n)
    assert not (cut / "policy").exists()
    assert torch.load(cut / "train_state.pt", weights_only=False)["extra"]["epoch"] == n  # the last epoch saved
    train_stage(cfg, 1, out=cut, progress=False, resume=True)
    _assert_same_run(full, cut)


def test_time_limit_as_truncation_bootstraps_from_the_final_observation(tiny_run):
    """events.timeout_is_truncation: the last step of a timed-out episode is truncated (not
    terminated) and its next_value is V(final observation), as GAE needs."""
    from recoverfly.data.prepare import load_dataset
    from recoverfly.policy.checkpoint import load_policy
    from recoverfly.policy.decode import act
    from recoverfly.policy.inputs import build_inputs
    from recoverfly.rl.rollout import Collector, policy_obs
    from recoverfly.sim.vector import VectorEnv

    train = load_dataset(cfg_with(tiny_run)).split("train")
    cfg = cfg_with(tiny_run, "events.max_steps=3", "events.timeout_is_truncation=true")
    policy = load_policy(cfg.run_dir / "init" / "policy", cfg)
    finals = {}

    class Recording(VectorEnv):
        def step_wait(self):
            out = super().step_wait()
            for i, info in enumerate(out[4]):
                if info.get("episode") and out[3][i]:
                    finals[info["episode"]["id"]] = policy_obs(info["final_observation"])
            return out

    factory = lambda num_envs, episode_source: Recording(cfg, num_envs=num_envs, episode_source=episode_source)
    collector = Collector(policy, factory, 2, 0.6, torch.Generator().manual_seed(0))
    tasks = iter(train[:4])
    try:
        rollout = collector.collect(lambda: next((t, False) for t in tasks), 1, 0.995, 0.97)
    finally:
        collector.close()
    buf = rollout.buffer
    timed_out = [i for i in range(len(buf)) if buf.truncated[i]]
    assert timed_out and not buf.terminated[timed_out].any()
    values = act(policy, build_inputs(policy, [finals[buf.task_ids[i]] for i in timed_out]), greedy=True).values
    assert buf.next_values[timed_out].tolist() == pytest.approx(values.tolist(), abs=1e-6)
