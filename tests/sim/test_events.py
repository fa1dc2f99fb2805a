"""EventTracker rules (Appendix B.1), priorities and the terminate / truncation switches."""

from recoverfly.config.sim import EventsConfig
from recoverfly.sim.events import EventTracker


def _run(tracker, steps):
    return [tracker.update(*s) for s in steps]

def test_still_inside_is_success_outside_is_stuck():
    t = EventTracker(EventsConfig())
    t.reset(15.0)
    outs = _run(t, [(0.1, 15.0)] * 10)
    assert [o.event for o in outs[:9]] == [None] * 9
    assert outs[9].event == "success" and outs[9].terminated and t.succeeded
    t.reset(30.0)
    outs = _run(t, [(0.0, 30.0)] * 10)
    assert outs[9].event == "stuck" and outs[9].terminated and not t.succeeded

def test_a_real_move_resets_the_still_count():
    t = EventTracker(EventsConfig())
    t.reset(30.0)
    outs = _run(t, [(0.0, 30.0)] * 9 + [(0.2, 30.0)] + [(0.0, 30.0)] * 9)
    assert all(o.event is None for o in outs)

def test_away_needs_strict_consecutive_increases():
    t = EventTracker(EventsConfig())
    t.reset(50.0)
    outs = _run(t, [(1.0, 50.0 + k) for k in range(1, 10)] + [(1.0, 59.0)] + [(1.0, 60.0 + k) for k in range(10)])
    assert [o.event for o in outs[:19]] == [None] * 19
    assert outs[19].event == "away"

def test_land_and_collision_priority():
    t = EventTracker(EventsConfig())
    t.reset(25.0)
    assert t.update(0.0, 25.0, land=True).event == "early_stop"
    t.reset(20.0)
    assert t.update(0.0, 20.0, land=True).event == "success"  # radius is inclusive
    t.reset(5.0)
    assert t.update(0.0, 5.0, land=True, collided=True).event == "collision"

def test_timeout_termination_or_truncation():
    t = EventTracker(EventsConfig(max_steps=3))
    t.reset(100.0)
    outs = _run(t, [(1.0, 99.0), (1.0, 98.0), (1.0, 97.0)])
    assert outs[2].event == "timeout" and outs[2].terminated and not outs[2].truncated
    t = EventTracker(EventsConfig(max_steps=3, timeout_is_truncation=True))
    t.reset(100.0)
    outs = _run(t, [(1.0, 99.0), (1.0, 98.0), (1.0, 97.0)])
    assert outs[2].event == "timeout" and outs[2].truncated and not outs[2].terminated

def test_non_terminating_event_fires_again():
    cfg = EventsConfig(terminate={"success": True, "collision": True, "stuck": False, "away": True,
                                  "early_stop": True, "timeout": True})
    t = EventTracker(cfg)
    t.reset(30.0)
    outs = _run(t, [(0.0, 30.0)] * 20)
    assert [k for k, o in enumerate(outs) if o.event == "stuck"] == [9, 19]
    assert not any(o.terminated for o in outs)

def test_oracle_success_is_sticky():
    t = EventTracker(EventsConfig())
    t.reset(40.0)
    t.update(1.0, 19.0)
    t.update(1.0, 25.0)
    assert t.oracle_success and not t.succeeded
