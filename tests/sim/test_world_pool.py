"""The world pool: a slot that moves to a scene another slot of its process left takes that
world instead of building one, and the episode it plays is the one a fresh world gives."""

import functools

import numpy as np

from recoverfly.sim.env import UavVlnEnv
from recoverfly.sim.testing import fixture_episode, fixture_object, fixture_scene
from recoverfly.sim.vector import VectorEnv, _Server
from recoverfly.sim.world import World
from recoverfly.sim.world_pool import WorldPool
from recoverfly.config import RecoverflyConfig

CFG = RecoverflyConfig().with_overrides({"sim.image_size": 16})
FORWARD = {"command": np.array([3.0, 0.0, 0.2], np.float32), "land": 0, "invalid": 0}


class _Fake:
    def __init__(self, name):
        self.name, self.closed = name, False

    def close(self):
        self.closed = True


def test_the_pool_hands_back_the_latest_world_of_a_scene_and_closes_the_oldest_beyond_its_capacity():
    pool = WorldPool(2)
    a1, b, a2 = _Fake("a1"), _Fake("b"), _Fake("a2")
    pool.give("a", a1)
    pool.give("b", b)
    pool.give("a", a2)  # over capacity: a1, the least recently left, is closed
    assert a1.closed and not b.closed and not a2.closed and len(pool) == 2
    assert pool.take("a") is a2 and pool.take("a") is None and pool.take("c") is None
    pool.close()
    assert b.closed and len(pool) == 0
    none_kept = WorldPool(0)
    w = _Fake("w")
    none_kept.give("a", w)
    assert w.closed and none_kept.take("a") is None


class _Counting:
    """The PyBullet world, counting the worlds built."""

    built = 0

    def __new__(cls, scene, sim_cfg):
        cls.built += 1
        return World(scene, sim_cfg)


def _episode(scene, k):
    target = (10.0, 0.0, 0.0) if scene == "fixture-wall" else (30.0, 5.0, 0.0)
    return fixture_episode(scene=scene, target=target, distractors=((0.0, 20.0, 0.0),), episode_id=f"{scene}-{k}")


def _play(env, episode, steps=3):
    obs, _ = env.reset(options={"episode": episode})
    frames = [obs["front_rgb"].copy(), obs["down_rgb"].copy(), obs["front_depth"].copy()]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(FORWARD)
        frames += [obs["front_rgb"].copy(), obs["down_rgb"].copy(), obs["front_depth"].copy(), reward, info["event"]]
        if terminated or truncated:
            break
    return frames


def _same(a, b):
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_a_slot_takes_the_world_another_slot_left_and_plays_what_a_fresh_world_plays():
    make = functools.partial(UavVlnEnv, CFG, fixture_scene, fixture_object, backend_factory=_Counting)
    pool = WorldPool(4)
    first, second = make(), make()
    first.share_worlds(pool)
    second.share_worlds(pool)
    _Counting.built = 0
    _play(first, _episode("fixture-wall", 0))
    _play(first, _episode("fixture-city", 1))  # the wall's world goes to the pool
    assert _Counting.built == 2 and len(pool) == 1
    shared = _play(second, _episode("fixture-wall", 2))  # ... and the second slot takes it
    assert _Counting.built == 2 and len(pool) == 0
    fresh_env = make()
    fresh = _play(fresh_env, _episode("fixture-wall", 2))
    assert _Counting.built == 3
    assert _same(shared, fresh)
    for env in (first, second, fresh_env):
        env.close()
    pool.close()


def test_the_slots_of_a_backend_share_one_pool_of_run_idle_worlds():
    make = functools.partial(UavVlnEnv, CFG.with_overrides({"run.idle_worlds": 3}), fixture_scene, fixture_object)
    server = _Server(make, [0, 1, 2])
    try:
        pools = {id(env.pool) for env in server.envs.values()}
        assert pools == {id(server.pool)} and server.pool.capacity == 3
    finally:
        server.close()


def test_episodes_do_not_depend_on_the_pool_in_process_or_in_workers():
    episodes = [_episode(scene, k) for k, scene in enumerate(["fixture-wall", "fixture-city"] * 3)]

    def finished(idle_worlds, num_workers):
        cfg = CFG.with_overrides({"run.idle_worlds": idle_worlds})
        factory = functools.partial(UavVlnEnv, cfg, fixture_scene, fixture_object, backend_factory=_Counting)
        queue = iter(episodes)
        done, steps = [], [0, 0]
        _Counting.built = 0
        with VectorEnv(cfg, num_envs=2, num_workers=num_workers, episode_source=lambda slot: next(queue, None),
                       env_factory=factory) as venv:
            obs = venv.reset()
            while any(o is not None for o in obs):
                actions = [None if o is None else {**FORWARD, "land": int(steps[i] >= 3)} for i, o in enumerate(obs)]
                obs, rewards, _, _, infos = venv.step(actions)
                for i, info in enumerate(infos):
                    steps[i] += 1
                    if "episode" in info:
                        done.append((info["episode"], rewards[i], info["final_observation"]["front_rgb"].tobytes()))
                        steps[i] = 0
        return sorted(done, key=lambda d: d[0]["id"])

    without = finished(0, 0)
    built_without = _Counting.built
    assert len(without) == len(episodes)
    assert finished(4, 0) == without
    assert _Counting.built < built_without  # the pool did hand worlds over
    assert finished(4, 1) == without
