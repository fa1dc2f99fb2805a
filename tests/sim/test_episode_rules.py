"""TravelUAV's closed-loop evaluation rules (EpisodeRules) against hand-built trajectories and
against a line-by-line transcription of TravelUAV's `closeloop_util.py`."""

import numpy as np
import pytest

from recoverfly.config.sim import EventsConfig
from recoverfly.sim.events import EpisodeRules, EventTracker

TRAVELUAV = EpisodeRules(far_stop="continue", away_rule="traveluav")


def _tracker(rules=TRAVELUAV, **cfg):
    return EventTracker(EventsConfig(**cfg), rules)


def test_ten_distances_never_closer_is_a_collision_hovering_too():
    t = _tracker()
    t.reset(50.0)
    hover = [t.update(0.0, 50.0) for _ in range(9)]  # 10 distances with the start's
    assert [o.event for o in hover[:8]] == [None] * 8
    assert hover[8].event == "collision" and hover[8].terminated
    paper = _tracker(EpisodeRules())
    paper.reset(50.0)
    outs = [paper.update(0.0, 50.0) for _ in range(10)]  # the paper: 10 still steps = stuck, never away
    assert [o.event for o in outs] == [None] * 9 + ["stuck"]


def test_one_closer_step_restarts_the_window():
    t = _tracker()
    t.reset(50.0)
    d = [51.0, 52.0, 53.0, 52.5] + [52.5 + k for k in range(1, 10)]
    outs = [t.update(1.0, x) for x in d]
    assert [o.event for o in outs[:12]] == [None] * 12  # the window restarts at 52.5 ...
    assert outs[12].event == "collision"  # ... and fills with 9 more distances
    paper = _tracker(EpisodeRules())
    paper.reset(50.0)
    outs = [paper.update(1.0, 50.0 + k) for k in range(1, 11)]
    assert [o.event for o in outs] == [None] * 9 + ["away"]  # the paper: 10 increases


def test_far_stop_goes_on_and_rules_out_a_later_success():
    t = _tracker()
    t.reset(60.0)
    first = t.update(0.0, 60.0, land=True)
    assert first.event == "early_stop" and not first.terminated and t.early_end
    t.update(5.0, 40.0)
    t.update(5.0, 15.0)  # oracle success; no stop: the flight goes on
    assert t.oracle_success
    flying = t.update(1.0, 14.0)
    assert flying.event is None and not flying.terminated
    last = t.update(0.0, 14.0, land=True)  # a stop inside after the early end: no success
    assert last.event == "early_stop" and last.terminated and not t.succeeded
    paper = _tracker(EpisodeRules())
    paper.reset(60.0)
    assert paper.update(0.0, 60.0, land=True).terminated


def test_far_stop_after_oracle_success_ends_the_episode():
    t = _tracker()
    t.reset(40.0)
    t.update(5.0, 18.0)  # passes within the radius
    t.update(5.0, 25.0)
    out = t.update(0.0, 25.0, land=True)
    assert out.event == "early_stop" and out.terminated and not t.succeeded


def test_far_stop_without_oracle_success_runs_to_the_step_limit():
    t = _tracker(max_steps=4)
    t.reset(60.0)
    outs = [t.update(0.0, 60.0, land=True), t.update(3.0, 57.0), t.update(3.0, 54.0), t.update(3.0, 51.0)]
    assert not any(o.terminated for o in outs[:3])
    assert outs[3].event == "timeout" and outs[3].terminated


def test_still_stop_outside_is_a_far_stop_and_inside_a_success():
    t = _tracker()
    t.reset(30.0)
    outs = [t.update(0.1, 30.0 - 0.1 * k) for k in range(1, 11)]  # creeping closer: not hovering
    assert outs[9].event == "stuck" and not outs[9].terminated and t.early_end
    t.reset(15.0)
    outs = [t.update(0.1, 15.0 - 0.1 * k) for k in range(1, 11)]
    assert outs[9].event == "success" and outs[9].terminated and t.succeeded


def test_the_distance_rule_comes_before_a_stop_of_the_same_step():
    t = _tracker()
    t.reset(18.0)
    outs = [t.update(0.5, 18.0 + 0.1 * k) for k in range(1, 9)]
    assert all(o.event is None for o in outs)
    out = t.update(0.0, 18.8, land=True)  # inside, but the 10th distance never closer
    assert out.event == "collision" and not t.succeeded


@pytest.mark.parametrize("oracle, expected", [("achieved", False), ("commanded", True)])
def test_oracle_success_by_commanded_end_point(oracle, expected):
    t = _tracker(EpisodeRules(oracle=oracle))
    t.reset(40.0)
    t.update(0.0, 25.0, commanded_distance=19.0)  # a move blocked short of the radius
    assert t.oracle_success is expected


# -- TravelUAV's closeloop_util.py, transcribed ------------------------------------------------

def _increasing_for_10frames(lst):
    if len(lst) < 10:
        return False
    sub = lst[-10:]
    return all(not sub[i] < sub[i - 1] for i in range(1, len(sub)))


def _traveluav(d0, steps, max_steps):
    """EvalBatchState for one env: update_from_env_output, predict_done, update_metric,
    check_batch_termination. Returns (steps played, success, early_end, collision)."""
    dists, early_end, success, oracle = [d0], False, False, d0 <= 20
    for t, (d, stop, collided) in enumerate(steps, start=1):
        oracle = oracle or d <= 20  # env_uav: set in makeActions, before the metric update
        done, collision = collided, collided
        dists.append(d)
        if _increasing_for_10frames(dists):
            done = collision = True
        if not done and stop:
            if d <= 20 and not early_end:
                success = True
            elif d > 20:
                early_end = True
            if oracle and early_end:
                done = True
            elif success:
                done = True
        if done or t == max_steps:
            return t, success, early_end, collision
    raise AssertionError("the trajectory is shorter than the episode")


def test_tracker_plays_random_trajectories_as_traveluav_does():
    rng = np.random.default_rng(0)
    max_steps = 60
    for _ in range(400):
        d0 = float(rng.uniform(15, 60))
        steps, d = [], d0
        for _ in range(max_steps):
            d = max(0.0, d + float(rng.choice([-3.0, -1.0, 0.0, 0.0, 1.0, 2.0])))
            steps.append((d, bool(rng.random() < 0.15), bool(rng.random() < 0.01)))
        t = _tracker(max_steps=max_steps)
        t.reset(d0)
        for k, (d, stop, collided) in enumerate(steps, start=1):
            # every step moves (no still-rule stop: TravelUAV has none); a stop is a LAND
            out = t.update(1.0, d, land=stop, collided=collided)
            if out.terminated or out.truncated:
                break
        n, success, early_end, collision = _traveluav(d0, steps, max_steps)
        assert (k, t.succeeded, t.early_end) == (n, success, early_end)
        assert (out.event == "collision") == collision
