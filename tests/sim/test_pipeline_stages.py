"""Pipeline stages: slot groups stepped in alternation (`VectorEnv.groups`, `step_async` /
`step_wait`), in the VectorEnv, the rollout collector and the evaluation runner. The order of
work depends only on the groups: in-process == workers, bit for bit; one group is the lockstep."""

import numpy as np
import pytest
import torch

from recoverfly.config import load_config
from recoverfly.sim.testing import fixture_object, fixture_scene
from recoverfly.sim.vector import VectorEnv
from test_vector import CFG, EP_A, EP_B, EP_C, _assert_same, _images, act, queues


def _slots(vec):
    return [be.slots for be in vec._backends]


def test_backends_never_span_two_groups():
    src = lambda slot: None
    with VectorEnv(CFG, 4, 0, src, groups=2) as vec:
        assert vec.groups == [[0, 1], [2, 3]] and _slots(vec) == [[0, 1], [2, 3]]  # one in-process backend each
    with VectorEnv(CFG, 5, 2, src, groups=2) as vec:
        assert vec.groups == [[0, 1, 2], [3, 4]] and _slots(vec) == [[0, 1, 2], [3, 4]]
    with VectorEnv(CFG, 4, 1, src, groups=2) as vec:  # the second group has no worker: it steps in-process
        assert _slots(vec) == [[0, 1], [2, 3]] and type(vec._backends[1]).__name__ == "_InProcess"
        assert type(vec._backends[0]).__name__ == "_Process"
    with VectorEnv(CFG, 4, 4, src, groups=2) as vec:
        assert _slots(vec) == [[0], [1], [2], [3]]
    with VectorEnv(CFG, 1, 0, src, groups=3) as vec:  # never more groups than slots
        assert vec.groups == [[0]]
    with VectorEnv(CFG, 4, 2, src) as vec:  # one group: the workers' shares as before
        assert vec.groups == [[0, 1, 2, 3]] and _slots(vec) == [[0, 1], [2, 3]]


def _script_groups(vec, n_steps):
    """`_script`'s fixed actions, each step sent group by group through step_async (the second
    group is sent before the first is waited for) and taken in with step_wait."""
    obs = vec.reset()
    trace = [[_images(o) for o in obs]]
    for k in range(n_steps):
        actions = [act(1.0 + 0.5 * i, 0.2 * (k % 3 - 1), 0.1 * i) if obs[i] is not None else None
                   for i in range(vec.num_envs)]
        for group in vec.groups:
            vec.step_async({i: actions[i] for i in group if obs[i] is not None})
        rew, te, tr = np.zeros(vec.num_envs, np.float32), np.zeros(vec.num_envs, bool), np.zeros(vec.num_envs, bool)
        infos = [{} for _ in range(vec.num_envs)]
        new_obs = [None] * vec.num_envs
        for group in vec.groups:
            o, r, t1, t2, inf = vec.step_wait()
            for i in group:
                new_obs[i], rew[i], te[i], tr[i], infos[i] = o[i], r[i], t1[i], t2[i], inf[i]
        obs = new_obs
        trace.append((rew.tolist(), te.tolist(), tr.tolist(), [i.get("episode") for i in infos],
                      [_images(o) for o in obs] + [_images(i.get("final_observation")) for i in infos]))
    return trace


@pytest.mark.parametrize("workers", [0, 1, 2])
def test_groups_stepped_asynchronously_equal_the_lockstep(workers):
    from test_vector import _script

    eps = [[EP_B, EP_A], [EP_C, EP_B], [EP_A, EP_C], [EP_B]]
    with VectorEnv(CFG, 4, 0, queues(eps), fixture_scene, fixture_object) as vec:
        ref = _script(vec, 12)
    with VectorEnv(CFG, 4, workers, queues(eps), fixture_scene, fixture_object, groups=2) as vec:
        _assert_same(ref, _script_groups(vec, 12))


def test_a_busy_backend_refuses_a_second_step_and_in_flight_steps_block_resets():
    with VectorEnv(CFG, 2, 0, queues([[EP_A], [EP_B]]), fixture_scene, fixture_object, groups=2) as vec:
        vec.reset()
        vec.step_async({0: act(1)})
        with pytest.raises(ValueError, match="in flight"):
            vec.step_async({0: act(1)})
        with pytest.raises(RuntimeError, match="in flight"):
            vec.reset()
        vec.step_async({1: act(1)})  # the other group's backend is free
        first, second = vec.step_wait(), vec.step_wait()  # oldest first
        assert first[0][0] is not None and first[0][1] is None  # only slot 0's results
        assert second[0][1] is not None and second[0][0] is None
        with pytest.raises(RuntimeError, match="without a step"):
            vec.step_wait()


def cfg_with(tiny_run, *extra):
    return load_config("tiny", [*tiny_run[0], *extra])


def _collect(cfg, policy, train, workers, stages, unit, epochs=2):
    from recoverfly.rl.rollout import Collector

    tasks = iter(train * 20)
    factory = lambda num_envs, episode_source: VectorEnv(cfg, num_envs=num_envs, num_workers=workers,
                                                        episode_source=episode_source, groups=stages)
    collector = Collector(policy, factory, 4, 0.6, torch.Generator().manual_seed(0))
    draw = lambda: (next(tasks), False)
    try:
        rollouts = [collector.collect_epoch(draw, 16, unit, 0.995, 0.97) for _ in range(epochs)]
    finally:
        collector.close()
    return [(r.buffer.task_ids, r.buffer.tokens.tolist(), r.buffer.logprobs.tolist(), r.buffer.rewards.tolist(),
             r.buffer.advantages.tolist(), [(o.task_id, o.success, o.termination, o.steps) for o in r.outcomes])
            for r in rollouts]


@pytest.mark.parametrize("unit", ["steps", "episodes"])
def test_collector_stages_in_process_equal_workers_and_each_slot_takes_its_steps(tiny_run, unit):
    from recoverfly.data.prepare import load_dataset
    from recoverfly.policy.checkpoint import load_policy

    cfg = cfg_with(tiny_run)
    train = load_dataset(cfg).split("train")
    policy = load_policy(cfg.run_dir / "init" / "policy", cfg)
    two = _collect(cfg, policy, train, 0, 2, unit)
    assert _collect(cfg, policy, train, 2, 2, unit) == two  # the pipeline's order does not depend on workers
    one = _collect(cfg, policy, train, 0, 1, unit)
    if unit == "steps":  # 4 steps per slot in both orders, so the epochs hold exactly 16
        assert [len(r[0]) for r in two] == [len(r[0]) for r in one] == [16, 16]
    assert two != one  # another order of the same work: other draws from the one generator


def test_evaluation_stages_give_each_episode_the_lockstep_result(tiny_run):
    from recoverfly.data.prepare import load_dataset
    from recoverfly.eval.agents import PolicyAgent
    from recoverfly.eval.runner import run_jobs

    cfg = cfg_with(tiny_run, "eval.num_envs=4")
    jobs = [(ep, seed) for ep in load_dataset(cfg).split("test-seen")[:6] for seed in (1, 42)]

    class Threads(PolicyAgent):  # the torch threads the policy acted on
        seen: set[int] = set()

        def act(self, slots, observations):
            self.seen.add(torch.get_num_threads())
            return super().act(slots, observations)

    def play(stages, workers, layout="own"):
        lines = []
        c = cfg.with_overrides({"eval.pipeline_stages": stages, "eval.pipeline_workers": layout})
        Threads.seen = set()
        run_jobs(c, Threads(c, cfg.run_dir / "init" / "policy"), jobs, lines.append, num_workers=workers)
        return sorted(lines, key=lambda line: (line["episode_id"], line["seed"]))

    torch.set_num_threads(2)
    lockstep = play(1, 0)
    assert len(lockstep) == 12 and Threads.seen == {2}
    assert play(2, 0) == lockstep
    assert play(2, 2) == lockstep
    assert play(2, 2, "shared") == lockstep and Threads.seen == {1}  # the workers fill the other core
    assert torch.get_num_threads() == 2  # put back after the evaluation
    assert play(2, 0, "shared") == lockstep and Threads.seen == {2}  # no workers to share: the lockstep


def test_play_layout():
    from recoverfly.eval.runner import PlayLayout, play_layout

    cfg = load_config("tiny", ["run.threads=2"])
    layout = lambda workers, **o: play_layout(cfg.with_overrides({f"eval.{k}": v for k, v in o.items()}), workers)
    assert layout(2, pipeline_stages=1, pipeline_workers="own") == PlayLayout(1, False, 2)
    assert layout(2, pipeline_stages=2, pipeline_workers="own") == PlayLayout(2, False, 2)  # stages in workers of their own
    assert layout(2, pipeline_stages=2, pipeline_workers="shared") == PlayLayout(2, True, 1)
    assert layout(2, pipeline_stages=2, pipeline_workers="shared", threads=2) == PlayLayout(2, True, 2)
    assert layout(0, pipeline_stages=2, pipeline_workers="shared") == PlayLayout(1, False, 2)
    assert layout(2, pipeline_stages=1, pipeline_workers="shared") == PlayLayout(1, False, 2)
