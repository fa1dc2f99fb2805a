"""The evaluation runner's job order: a freed slot takes a queued job of its last scene when one
is close to the head of the queue (its world is reused, not rebuilt), and an episode's result
does not depend on which slot played it or what its world played before."""

from collections import deque

from recoverfly.config import load_config
from recoverfly.eval.runner import next_job


class _Ep:
    def __init__(self, name, scene):
        self.id, self.scene = name, scene


def _queue(*scenes):
    return deque((_Ep(f"e{i}", s), 1) for i, s in enumerate(scenes))


def _ids(queue):
    return [job[0].id for job in queue]


def test_a_freed_slot_takes_the_first_queued_job_of_its_scene_within_the_look_ahead():
    q = _queue("a", "b", "c", "b", "a")
    assert next_job(q, "b", lookahead=3)[0].id == "e1"
    assert _ids(q) == ["e0", "e2", "e3", "e4"]  # the others keep their order
    assert next_job(q, "a", lookahead=3)[0].id == "e0"
    assert next_job(q, "a", lookahead=2)[0].id == "e2"  # e4 lies beyond the look-ahead: the head
    assert _ids(q) == ["e3", "e4"]


def test_without_a_scene_or_a_match_the_head_and_an_empty_queue_gives_none():
    q = _queue("a", "b")
    assert next_job(q, None, lookahead=4)[0].id == "e0"
    assert next_job(q, "z", lookahead=4)[0].id == "e1"
    assert next_job(q, "a", lookahead=4) is None


def test_each_episode_has_the_same_result_whatever_the_slots_and_the_world_history(tiny_run):
    from recoverfly.data.prepare import load_dataset
    from recoverfly.eval.agents import PolicyAgent
    from recoverfly.eval.runner import run_jobs

    overrides, _ = tiny_run
    cfg = load_config("tiny", overrides)
    episodes = [ep for split in ("test-seen", "test-unseen-map") for ep in load_dataset(cfg).split(split)[:6]]
    assert len({ep.scene for ep in episodes}) > 1
    jobs = [(ep, 1) for ep in episodes]

    def play(num_envs, workers):
        lines = []
        run_jobs(cfg, PolicyAgent(cfg, cfg.run_dir / "init" / "policy"), jobs, lines.append, num_envs=num_envs,
                 num_workers=workers)
        return sorted(lines, key=lambda line: line["episode_id"])

    one_slot = play(1, 0)  # every job in turn on one world, rebuilt at each change of scene
    assert len(one_slot) == len(jobs)
    assert play(3, 0) == one_slot
    assert play(4, 2) == one_slot
