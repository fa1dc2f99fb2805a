"""Integration: the expert's commands replayed in the PyBullet env reach the target without events."""

import numpy as np
import pytest

from recoverfly.config import load_config
from recoverfly.data.prepare import generate_split

env_mod = pytest.importorskip("recoverfly.sim.env")


def test_expert_commands_succeed_in_the_env():
    cfg = load_config("tiny", {"data.scale": 0.01, "data.city_size_m": 400.0, "data.route_max_m": 320.0})
    episodes = generate_split(cfg, "test-seen")[:6] + generate_split(cfg, "test-unseen-object")[:3]
    env = env_mod.UavVlnEnv(cfg, max_worlds=4)
    try:
        for ep in episodes:
            obs, _ = env.reset(options={"episode": ep})
            events = []
            for k, (dx, dz, dpsi, land) in enumerate(ep.expert_actions):
                if land:  # the expert lands facing the target, so its last prompt reads "straight ahead"
                    assert "straight ahead" in obs["prompt"], (ep.id, obs["prompt"])
                obs, _, term, trunc, info = env.step({"command": np.array([dx, dz, dpsi]), "land": land, "invalid": 0})
                events.append(info["event"])
                if term or trunc:
                    break
            assert k == len(ep.expert_actions) - 1, (ep.id, events)
            assert info["event"] == "success" and info["success"], (ep.id, events[-3:])
            assert info["path_length"] == pytest.approx(ep.reference_length, abs=0.05)
            assert np.allclose(info["position"], ep.reference_path[-1], atol=0.01)
    finally:
        env.close()
