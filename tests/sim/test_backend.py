"""The simulator seam: the env and the vector env run on a backend other than PyBullet's World."""

import functools
import math

import numpy as np
import pytest

import recoverfly.sim.env as env_mod
from recoverfly.config import RecoverflyConfig
from recoverfly.sim.env import UavVlnEnv
from recoverfly.sim.reward import step_reward
from recoverfly.sim.testing import GeometryBackend, fixture_episode, fixture_object, fixture_scene
from recoverfly.sim.vector import VectorEnv

CFG = RecoverflyConfig().with_overrides({"sim.image_size": 32})
FORWARD = {"command": np.array([5.0, 0.0, 0.0], np.float32), "land": 0, "invalid": 0}
LAND = {"command": np.zeros(3, np.float32), "land": 1, "invalid": 0}


def fly(env, episode, actions):
    env.reset(options={"episode": episode})
    out = []
    for a in actions:
        _, r, te, tr, info = env.step(a)
        out.append((r, info["event"], info["position"], info["distance"]))
        if te or tr:
            break
    return out


def geometry_env(cfg=CFG):
    return UavVlnEnv(cfg, fixture_scene, fixture_object, backend_factory=GeometryBackend)


def test_env_flies_on_the_geometry_backend_without_pybullet(monkeypatch):
    def no_world(*args, **kwargs):
        raise AssertionError("the env built a PyBullet World although it was given another backend")

    monkeypatch.setattr(env_mod, "World", no_world)
    env = geometry_env()
    out = fly(env, fixture_episode(target=(20.0, 0.0, 0.0)), [FORWARD] * 3 + [LAND])
    assert isinstance(env.world, GeometryBackend)
    assert [o[2][0] for o in out] == [5.0, 10.0, 15.0, 15.0] and out[-1][1] == "success"
    prev = math.dist((0.0, 0.0, 10.0), (20.0, 0.0, 0.0))
    for r, event, _, distance in out:  # the env's reward is eq. 2 of its own events
        assert r == pytest.approx(step_reward(prev, distance, event, False, CFG.reward))
        prev = distance
    assert env.world.calls == {"place_objects": 1, "sweep": 3, "render": 5}  # LAND sweeps nothing
    env.close()


def test_both_backends_agree_on_a_wall_and_on_the_target_object():
    """The same commands give the same poses, events and rewards in PyBullet and in the analytic
    backend: the wall at x = 10 blocks the second step, and so does the target car flown into low."""
    wall = fixture_episode("fixture-wall", target=(40.0, 0.0, 0.0))
    low = fixture_episode(start=(0.0, 0.0, 1.5, 0.0), target=(12.0, 0.0, 0.0))
    pybullet_env, geo_env = UavVlnEnv(CFG, fixture_scene, fixture_object), geometry_env()
    for episode in (wall, low):
        a, b = fly(pybullet_env, episode, [FORWARD] * 4), fly(geo_env, episode, [FORWARD] * 4)
        assert a == b
        assert [o[1] for o in a] == [None, "collision"]  # and a collision ends the episode
        assert a[1][2] == a[0][2] == (5.0, 0.0, episode.start.z)  # the blocked step stays where it was
    pybullet_env.close()
    geo_env.close()


def test_vector_env_takes_an_env_factory_in_process_and_in_workers():
    factory = functools.partial(UavVlnEnv, CFG, fixture_scene, fixture_object, backend_factory=GeometryBackend)
    episodes = [fixture_episode(target=(10.0 * (k + 1), 0.0, 0.0), episode_id=f"e{k}") for k in range(3)]

    def summaries(num_workers):
        queue = iter(episodes)
        done, steps = [], [0, 0]
        with VectorEnv(CFG, num_envs=2, num_workers=num_workers, episode_source=lambda slot: next(queue, None),
                       env_factory=factory) as venv:
            obs = venv.reset()
            while any(o is not None for o in obs):
                actions = [None if o is None else LAND if steps[i] >= 2 else FORWARD for i, o in enumerate(obs)]
                obs, _, _, _, infos = venv.step(actions)
                for i, info in enumerate(infos):
                    steps[i] += 1
                    if "episode" in info:
                        done.append(info["episode"])
                        steps[i] = 0
        return done

    in_process = summaries(0)
    assert sorted(s["id"] for s in in_process) == ["e0", "e1", "e2"]
    assert summaries(2) == in_process
    with pytest.raises(ValueError, match="env_factory"):
        VectorEnv(CFG, num_envs=1, episode_source=lambda slot: None, env_factory=factory, scene_lookup=fixture_scene)
