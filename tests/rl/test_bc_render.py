"""Demonstrations rendered in env workers are those of one env replaying the episodes in order."""

from __future__ import annotations

import math

import numpy as np
import pytest

from recoverfly.config import load_config


def _sequential(cfg, episodes, grammar, pad_id, rng):
    """The renderer before the workers: one env replays the expert, a second renders the
    perturbed starts, `rng` drawn state by state (the published init was made this way)."""
    from recoverfly.sim.records import Pose
    from recoverfly.rl.bc import _recovery_command
    from recoverfly.rl.rollout import policy_obs
    from recoverfly.sim.env import UavVlnEnv

    env, aug_env, samples = UavVlnEnv(cfg), None, []
    for ep in episodes:
        obs, _ = env.reset(options={"episode": ep})
        for k, (dx, dz, dpsi, land) in enumerate(ep.expert_actions):
            samples.append((policy_obs(obs), *grammar.encode_padded((dx, dz, dpsi), bool(land), pad_id)))
            if cfg.bc.augment and not land and rng.random() < cfg.bc.augment_fraction:
                pose = tuple(float(v) for v in obs["pose"])
                offset = rng.uniform(-2.0, 2.0, size=2)
                yaw = pose[3] + rng.choice([-1, 1]) * rng.uniform(math.radians(15), math.radians(45))
                start = Pose(x=pose[0] + offset[0], y=pose[1] + offset[1], z=pose[2], yaw=yaw)
                aug_env = aug_env or UavVlnEnv(cfg)
                aug_obs, _ = aug_env.reset(options={"episode": ep.model_copy(update={"start": start})})
                cmd = _recovery_command(ep, k, (start.x, start.y, start.z, start.yaw), cfg)
                samples.append((policy_obs(aug_obs), *grammar.encode_padded(cmd, False, pad_id)))
            if land:
                break
            obs, _, te, tr, _ = env.step({"command": np.array([dx, dz, dpsi], np.float32), "land": 0, "invalid": 0})
            if te or tr:
                break
    env.close()
    if aug_env is not None:
        aug_env.close()
    return samples


def _same(a, b) -> bool:
    return len(a) == len(b) and all(
        oa["prompt"] == ob["prompt"] and all(np.array_equal(oa[k], ob[k]) for k in ("front_rgb", "down_rgb"))
        and ta == tb and ma == mb for (oa, ta, ma), (ob, tb, mb) in zip(a, b))


@pytest.mark.parametrize("workers", [0, 2])
def test_demonstrations_in_workers_equal_the_sequential_render(tiny_run, workers):
    from recoverfly.data.prepare import load_dataset
    from recoverfly.rl.bc import build_initial_policy, render_demonstrations

    overrides, _ = tiny_run
    cfg = load_config("tiny", [*overrides, "bc.augment=true", "bc.augment_fraction=0.5", f"run.num_workers={workers}"])
    episodes = load_dataset(cfg).split("train")[:3]
    policy = build_initial_policy(cfg, episodes)
    grammar, pad = policy.grammar, policy.tokenizer.pad_token_id
    done = []
    ours = render_demonstrations(cfg, episodes, grammar, pad, np.random.default_rng(7), progress=done.append)
    want = _sequential(cfg, episodes, grammar, pad, np.random.default_rng(7))
    plain = _sequential(cfg.with_overrides({"bc.augment": False}), episodes, grammar, pad, np.random.default_rng(7))
    assert sum(done) == len(episodes)
    assert len(want) > len(plain) > len(episodes)  # perturbed states were added to several states per episode
    assert _same(ours, want)
