"""VectorEnv: same-step auto-reset, idle slots, in-process == worker results, a crash replayed away."""

import os

import numpy as np
import pytest

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.testing import fixture_episode, fixture_object, fixture_scene
from recoverfly.sim.vector import VectorEnv, WorkerCrashed

CFG = RecoverflyConfig().with_overrides({"sim.image_size": 64, "events.max_steps": 6})


def act(dx=0.0, dz=0.0, dpsi=0.0, land=0):
    return {"command": np.array([dx, dz, dpsi], np.float32), "land": land, "invalid": 0}


def queues(per_slot):
    """episode_source serving each slot its own list, then None (idle)."""
    qs = [list(q) for q in per_slot]
    return lambda slot: qs[slot].pop(0) if qs[slot] else None


EP_A = fixture_episode(target=(10.0, 0.0, 0.0), episode_id="a")  # LAND here is a success
EP_B = fixture_episode(start=(5.0, 5.0, 12.0, 1.0), episode_id="b")
EP_C = fixture_episode(scene="fixture-wall", start=(2.5, 0.0, 10.0, 0.0), target=(40.0, 0.0, 0.0), episode_id="c")


def test_same_step_auto_reset_and_idle_slots():
    with VectorEnv(CFG, 2, 0, queues([[EP_A, EP_B], [EP_C]]), fixture_scene, fixture_object) as vec:
        obs = vec.reset()
        assert obs[0]["pose"].tolist() == [0.0, 0.0, 10.0, 0.0]
        obs, rew, te, tr, infos = vec.step([act(land=1), act(5)])
        assert te.tolist() == [True, False] and rew[0] == pytest.approx(3.0)
        ep = infos[0]["episode"]
        assert ep == {"id": "a", "success": True, "oracle_success": True, "steps": 1, "path_length": 0.0,
                      "distance": pytest.approx(np.hypot(10, 10)), "termination": "success"}
        assert infos[0]["final_info"]["event"] == "success"
        assert infos[0]["final_observation"]["pose"].tolist() == [0.0, 0.0, 10.0, 0.0]
        assert obs[0]["pose"].tolist() == pytest.approx([5.0, 5.0, 12.0, 1.0])  # already episode b
        obs, rew, te, tr, infos = vec.step([act(1), act(5)])  # slot 1 hits the wall
        assert infos[1]["episode"]["termination"] == "collision" and obs[1] is None  # idle now
        assert rew.dtype == np.float32 and rew[1] == pytest.approx(-2.0)
        obs, rew, te, tr, infos = vec.step([act(1), None])
        assert obs[1] is None and infos[1] == {} and rew[1] == 0.0
        with pytest.raises(ValueError):
            vec.step([None, None])


IMAGES = ("front_rgb", "down_rgb", "front_depth")


def _images(obs):
    return None if obs is None else {k: obs[k].copy() for k in IMAGES}


def _script(vec, n_steps, kill_at=None):
    """Fixed actions; returns everything observable (rewards, flags, episodes, every image of
    every observation, including the final observation of a slot that reset in the same step).
    `kill_at`: before that step, worker 0 is killed (kill -9)."""
    trace = []
    obs = vec.reset()
    trace.append([_images(o) for o in obs])
    for k in range(n_steps):
        if k == kill_at:
            vec._backends[0].proc.kill()
            vec._backends[0].proc.join()
        actions = [act(1.0 + 0.5 * i, 0.2 * (k % 3 - 1), 0.1 * i) if obs[i] is not None else None
                   for i in range(vec.num_envs)]
        obs, rew, te, tr, infos = vec.step(actions)
        trace.append((rew.tolist(), te.tolist(), tr.tolist(), [i.get("episode") for i in infos],
                      [_images(o) for o in obs] + [_images(i.get("final_observation")) for i in infos]))
    return trace


def _assert_same(t1, t2):
    assert len(t1) == len(t2)
    for a, b in zip(t1[1:], t2[1:]):
        assert a[:4] == b[:4]
        for x, y in zip(a[4], b[4]):
            assert (x is None) == (y is None)
            if x is not None:
                for key in IMAGES:
                    assert x[key].dtype == y[key].dtype
                    np.testing.assert_array_equal(x[key], y[key])


def test_workers_match_in_process_and_a_killed_worker_is_restarted():
    eps = [[EP_B, EP_A], [EP_C, EP_B], [EP_A, EP_C]]
    with VectorEnv(CFG, 3, 0, queues(eps), fixture_scene, fixture_object) as vec:
        ref = _script(vec, 14)
    assert sum(1 for step in ref[1:] for e in step[3] if e) == 6  # every episode finished
    finals = [x for step in ref[1:] for x in step[4][3:] if x is not None]
    assert len(finals) == 6 and all(f["front_rgb"].any() for f in finals)  # real images, compared below
    with VectorEnv(CFG, 3, 2, queues(eps), fixture_scene, fixture_object) as vec:
        _assert_same(ref, _script(vec, 14))

    # Kill the worker holding slots 0 and 1 mid-episode, at several points: it is restarted, its
    # episodes replayed to where they were, and every result equals the run without the kill.
    for kill_at in (1, 4, 9):
        with VectorEnv(CFG, 3, 2, queues(eps), fixture_scene, fixture_object) as vec:
            _assert_same(ref, _script(vec, 14, kill_at=kill_at))
            assert vec.restarts == 1


def _crashing_builder(rec):
    """Kills its worker process for the target at x = 66.6 (an episode that always crashes)."""
    if rec.position[0] == 66.6:
        os._exit(3)
    return fixture_object(rec)


class _CrashingOnceBuilder:
    """Like `_crashing_builder`, but only the first build of that target kills its worker (a
    marker file tells the restarted worker that it already happened)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __call__(self, rec):
        if rec.position[0] == 66.6 and not os.path.exists(self.marker):
            open(self.marker, "w").close()
            os._exit(3)
        return fixture_object(rec)


def test_an_episode_that_always_kills_its_worker_raises_after_the_restart_limit():
    bad = fixture_episode(target=(66.6, 0.0, 0.0), episode_id="bad")
    with VectorEnv(CFG, 1, 1, queues([[EP_A, bad]]), fixture_scene, _crashing_builder, max_restarts=2) as vec:
        vec.reset()
        with pytest.raises(WorkerCrashed, match="2 times"):
            vec.step([act(land=1)])  # A ends, the reset into `bad` kills the worker every time
        assert vec.restarts == 2


def test_spin_is_one_lockstep_round_trip_of_fixed_cost():
    import time

    cfg = RecoverflyConfig().with_overrides({"sim.image_size": 32})
    with VectorEnv(cfg, num_envs=4, num_workers=2, episode_source=lambda _slot: None) as vec:
        vec.spin(0.0)
        t0 = time.perf_counter()
        vec.spin(0.02)  # two slots per worker, in parallel across the workers
        elapsed = time.perf_counter() - t0
    assert 0.04 <= elapsed < 0.5


def test_busy_seconds_count_the_time_inside_the_envs_only():
    cfg = RecoverflyConfig().with_overrides({"sim.image_size": 32})
    for workers in (0, 2):
        with VectorEnv(cfg, num_envs=4, num_workers=workers, episode_source=lambda _slot: None) as vec:
            vec.spin(0.0)
            vec.busy_seconds()  # from here on
            vec.spin(0.02)
            busy = vec.busy_seconds()
            assert len(busy) == (1 if workers == 0 else 2)
            per_backend = 0.08 if workers == 0 else 0.04  # 4 slots in one backend, or 2 in each
            assert all(per_backend <= b < per_backend + 0.1 for b in busy)
            assert vec.busy_seconds() == [0.0] * len(busy)  # the query resets the count


def test_auto_resets_ask_the_episode_source_in_slot_order():
    """Backends reset their finished slots as soon as their own step is in; the source is still
    asked in slot order, in-process and with workers alike (what makes rollouts deterministic)."""
    for workers in (0, 2):
        asked = []
        serve = queues([[EP_A, EP_B]] * 4)

        def source(slot, serve=serve):
            asked.append(slot)
            return serve(slot)

        with VectorEnv(CFG, 4, workers, source, fixture_scene, fixture_object) as vec:
            vec.reset()
            asked.clear()
            obs, _, te, _, infos = vec.step([act(land=1)] * 4)  # every slot's A ends at once
            assert te.all() and asked == [0, 1, 2, 3]
            assert [i["reset_info"]["step"] for i in infos] == [0, 0, 0, 0]
            assert all(o["pose"].tolist() == pytest.approx([5.0, 5.0, 12.0, 1.0]) for o in obs)


def test_a_worker_dying_in_its_auto_reset_replays_its_episodes_and_spares_the_other(tmp_path):
    bad = fixture_episode(target=(66.6, 0.0, 0.0), episode_id="bad")

    def source(slot, q=queues([[EP_A, bad], [EP_B, EP_B], [EP_A, EP_A], [EP_B]])):
        return q(slot)

    with VectorEnv(CFG, 4, 2, source, fixture_scene, _CrashingOnceBuilder(tmp_path / "crashed")) as vec:
        vec.reset()
        obs, _, te, _, infos = vec.step([act(land=1), act(1.0), act(land=1), act(1.0)])
        assert te.tolist() == [True, False, True, False]
        # worker 0 (slots 0, 1) died resetting slot 0 into `bad` and was restarted once: slot 0
        # starts `bad`, slot 1 is back where its step took it; worker 1 (slots 2, 3) is untouched
        assert vec.restarts == 1 and infos[0]["episode"]["id"] == "a"
        assert infos[1]["step"] == 1 and obs[1]["pose"].tolist() != pytest.approx([5.0, 5.0, 12.0, 1.0])
        assert obs[0]["pose"].tolist() == [0.0, 0.0, 10.0, 0.0] and infos[0]["reset_info"]["step"] == 0
        assert infos[2]["reset_info"]["step"] == 0 and infos[3]["step"] == 1
        moved = obs[1]["pose"].tolist()
    with VectorEnv(CFG, 4, 0, queues([[EP_A], [EP_B], [EP_A], [EP_B]]), fixture_scene, fixture_object) as vec:
        vec.reset()
        obs, *_ = vec.step([act(land=1), act(1.0), act(land=1), act(1.0)])
        assert obs[1]["pose"].tolist() == moved  # as if no worker had died


@pytest.mark.parametrize("workers", [0, 1])
def test_restore_replays_the_actions_into_the_same_state(workers):
    """`restore` (resume of a rollout cut mid-episode) gives the observation that stepping
    the same actions gave, pose and images alike; slots not named idle."""
    moves = [act(2.0, 0.5, 0.2), act(1.0, -0.5, -0.1), act(3.0, 0.0, 0.3)]
    with VectorEnv(CFG, 2, workers, queues([[EP_B], [EP_C]]), fixture_scene, fixture_object) as vec:
        vec.reset()
        for m in moves:
            obs, *_ = vec.step([m, act(0.5)])
        stepped = obs[0]
    with VectorEnv(CFG, 2, workers, queues([[], []]), fixture_scene, fixture_object) as vec:
        restored = vec.restore({0: (EP_B, moves)})
        assert restored[1] is None and vec.episodes == [EP_B, None]
        np.testing.assert_array_equal(restored[0]["pose"], stepped["pose"])
        for key in IMAGES:
            np.testing.assert_array_equal(restored[0][key], stepped[key])
        obs, _, te, tr, _ = vec.step([act(1.0), None])  # and the episode goes on from there
        assert obs[0]["pose"][0] > stepped["pose"][0]
        with pytest.raises(Exception, match="ended"):  # a replay that would end the episode is refused
            vec.restore({0: (EP_A, [act(land=1)])})
