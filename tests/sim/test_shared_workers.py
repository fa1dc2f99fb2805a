"""Shared workers (`VectorEnv(shared_workers=True)`, `eval.pipeline_workers: shared`): every
worker holds a share of every pipeline stage, so a worker has a step of each group queued and
the reset after an episode's end rides on the slot's next command. Each episode's result is
the lockstep one, bit for bit, also when a worker is killed with two steps in flight."""

import hashlib

import numpy as np
import pytest

from recoverfly.sim.testing import fixture_object, fixture_scene
from recoverfly.sim.vector import VectorEnv
from test_vector import CFG, EP_A, EP_B, EP_C, act

EPISODES = [EP_A, EP_B, EP_C, EP_B.model_copy(update={"id": "b2"}), EP_C.model_copy(update={"id": "c2"}),
            EP_A.model_copy(update={"id": "a2"}), EP_B.model_copy(update={"id": "b3"})]


def _digest(obs) -> str:
    h = hashlib.sha256()
    for key in ("front_rgb", "down_rgb", "front_depth", "pose"):
        h.update(np.ascontiguousarray(obs[key]).tobytes())
    return h.hexdigest()


def _play(workers: int, groups: int, shared: bool, kill_at: int | None = None):
    """Every episode's observations and end, under actions that depend only on the episode and
    its own step count (so no result depends on which slot or turn an episode got), stepped
    group after group by `run_groups`. `kill_at`: worker 0 is killed (kill -9) in that act
    call, while the other group's step is in flight. Returns (per-episode record, the number of
    first observations that came on a later command than the end of the slot's last episode)."""
    queue = list(EPISODES)
    running: dict[int, str] = {}
    record: dict[str, list] = {}
    calls = [0]
    late_resets = [0]

    def source(slot):
        if not queue:
            return None
        ep = queue.pop(0)
        running[slot], record[ep.id] = ep.id, []
        return ep

    def action(slot):
        k = len(record[running[slot]]) - 1
        name = running[slot]
        land = int(name.startswith("a") and k == 2)
        return act(1.0 + 0.5 * (k % 3), 0.2 * (k % 2), 0.0 if name.startswith("c") else 0.1 * k, land=land)

    with VectorEnv(CFG, 4, workers, source, fixture_scene, fixture_object, groups=groups,
                   shared_workers=shared) as vec:
        observations = vec.reset()
        for slot, obs in enumerate(observations):
            record[running[slot]].append(_digest(obs))

        def act_group(g, members):
            calls[0] += 1
            if calls[0] == kill_at:
                vec._backends[0].proc.kill()
                vec._backends[0].proc.join()
            slots = [s for s in members if observations[s] is not None]
            return ({s: action(s) for s in slots}, slots) if slots else None

        def take(slots, result):
            obs, rewards, term, trunc, infos = result
            for slot in range(vec.num_envs):
                info = infos[slot]
                if "episode" in info:
                    ep = info["episode"]
                    record[ep["id"]].append((_digest(info["final_observation"]), float(rewards[slot]), ep))
                elif slot in (slots or ()):
                    record[running[slot]].append((_digest(obs[slot]), float(rewards[slot])))
                if obs[slot] is not None and ("episode" in info or slot not in (slots or ())):
                    late_resets[0] += slot not in (slots or ())
                    record[running[slot]].append(_digest(obs[slot]))
                if slot in (slots or ()) or obs[slot] is not None:
                    observations[slot] = obs[slot]

        vec.run_groups(act_group, take)
        restarts = vec.restarts
    return record, late_resets[0], restarts


def test_workers_hold_a_share_of_every_group():
    src = lambda slot: None
    with VectorEnv(CFG, 4, 2, src, groups=2, shared_workers=True) as vec:
        assert vec.groups == [[0, 1], [2, 3]] and [be.slots for be in vec._backends] == [[0, 2], [1, 3]]
    with VectorEnv(CFG, 5, 2, src, groups=2, shared_workers=True) as vec:
        assert [be.slots for be in vec._backends] == [[0, 1, 3], [2, 4]]
    with VectorEnv(CFG, 4, 0, src, groups=2, shared_workers=True) as vec:  # no workers: nothing to share
        assert not vec.shared_workers and [be.slots for be in vec._backends] == [[0, 1], [2, 3]]
    with VectorEnv(CFG, 4, 2, src, groups=1, shared_workers=True) as vec:  # one group: the lockstep
        assert not vec.shared_workers


def test_each_episode_is_the_lockstep_one_and_resets_ride_on_the_next_command():
    lockstep, late, _ = _play(0, 1, False)
    assert len(lockstep) == len(EPISODES) and late == 0
    assert all(isinstance(rec[-1], tuple) and "termination" in rec[-1][-1] for rec in lockstep.values())
    assert {rec[-1][-1]["termination"] for rec in lockstep.values()} >= {"success", "collision", "timeout"}
    shared, late, _ = _play(2, 2, True)
    assert late > 0  # some episodes began on a later command than the one that ended the last
    assert shared == lockstep


@pytest.mark.parametrize("kill_at", [2, 3, 6])
def test_a_worker_killed_with_two_steps_in_flight_changes_no_episode(kill_at):
    lockstep, _, _ = _play(0, 1, False)
    shared, _, restarts = _play(2, 2, True, kill_at=kill_at)
    assert restarts >= 1
    assert shared == lockstep
