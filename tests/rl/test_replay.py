"""Failure pool life cycle, sampling, persistence and the replay/fresh mixer."""

from __future__ import annotations

import json

import numpy as np
import pytest

from recoverfly.errors import CheckpointError
from recoverfly.rl.replay import EpisodeMixer, FailurePool


def _pool():
    pool = FailurePool(max_attempts=2)
    pool.record_fresh("t1", "s0", False, "collision")
    pool.record_fresh("t2", "s1", True, None)
    pool.record_fresh("t3", "s1", False, "stuck")
    pool.record_fresh("t4", "s2", False, "timeout")
    return pool


def test_fresh_failures_are_added_active_successes_are_not():
    pool = _pool()
    assert "t2" not in pool and len(pool) == 3
    assert pool.counts() == {"active": 3, "solved": 0, "dropped": 0}
    e = pool.entry("t1")
    assert (e.scene, e.failure, e.state, e.attempts) == ("s0", "collision", "active", 0)


def test_replay_transitions_and_drop_after_n_max():
    pool = _pool()
    assert pool.record_replay("t1", True, None) == "solved"
    assert pool.record_replay("t3", False, "away") == "active"
    assert pool.entry("t3").attempts == 1 and pool.entry("t3").failure == "away"
    assert pool.record_replay("t3", False, "collision") == "dropped"
    assert pool.entry("t3").attempts == 2
    assert pool.counts() == {"active": 1, "solved": 1, "dropped": 1}
    assert pool.active_ids() == ["t4"]
    # A late failure report for an entry that is no longer active changes nothing.
    assert pool.record_replay("t3", False, "stuck") == "dropped" and pool.entry("t3").attempts == 2
    with pytest.raises(KeyError):
        pool.record_replay("nope", True, None)


def test_fresh_failure_reactivates_solved_or_dropped_entry():
    pool = _pool()
    pool.record_replay("t1", True, None)
    pool.record_replay("t3", False, "x")
    pool.record_replay("t3", False, "x")
    pool.record_fresh("t1", "s0", False, "early_stop")
    pool.record_fresh("t3", "s1", False, "away")
    for tid, failure in (("t1", "early_stop"), ("t3", "away")):
        e = pool.entry(tid)
        assert (e.state, e.attempts, e.failure) == ("active", 0, failure)
    # A reactivated entry half-way through its attempts is reset to 0 too.
    pool.record_replay("t4", False, "x")
    pool.record_fresh("t4", "s2", False, "timeout")
    assert pool.entry("t4").attempts == 0
    assert len(pool) == 3


def test_max_attempts_one_drops_after_first_failed_replay():
    pool = FailurePool(max_attempts=1)
    pool.record_fresh("a", "s", False, "collision")
    assert pool.record_replay("a", False, "collision") == "dropped"


def test_sampling_is_uniform_deterministic_and_without_replacement():
    pool = FailurePool()
    for i in range(10):
        pool.record_fresh(f"t{i}", "s", False, "collision")
    pool.record_replay("t0", True, None)
    a = pool.sample(5, np.random.default_rng(7))
    assert a == pool.sample(5, np.random.default_rng(7))
    assert len(set(a)) == 5 and "t0" not in a
    big = pool.sample(20, np.random.default_rng(1))
    assert len(big) == 20 and set(big[:9]) == set(pool.active_ids())  # every active once first
    assert FailurePool().sample(3, np.random.default_rng(0)) == []
    rng = np.random.default_rng(0)
    counts = np.zeros(10)
    for _ in range(4500):
        for tid in pool.sample(1, rng):
            counts[int(tid[1:])] += 1
    assert counts[0] == 0
    assert np.allclose(counts[1:] / 4500, 1 / 9, atol=0.02)


def test_json_round_trip_is_exact(tmp_path):
    pool = _pool()
    pool.record_replay("t3", False, "away")
    pool.record_replay("t1", True, None)
    path = tmp_path / "stage1" / "replay_pool.json"
    pool.save(path)
    raw = json.loads(path.read_text())
    assert raw["entries"][1] == {"task_id": "t3", "scene": "s1", "failure": "away", "state": "active", "attempts": 1}
    back = FailurePool.load(path)
    assert back.to_json() == pool.to_json()
    assert back.sample(2, np.random.default_rng(3)) == pool.sample(2, np.random.default_rng(3))
    # The restored pool continues identically: one more failed replay drops t3.
    assert back.record_replay("t3", False, "away") == "dropped"
    assert list(tmp_path.joinpath("stage1").iterdir()) == [path]  # no temp files left


@pytest.mark.parametrize(
    "doc",
    [
        {"items": []},
        {"entries": [{"task_id": "a", "scene": "s", "failure": None, "state": "lost", "attempts": 0}]},
        {"entries": [{"task_id": "a", "scene": "s", "failure": None, "state": "active", "attempts": -1}]},
        {"entries": [{"task_id": "a", "scene": "s", "failure": None, "state": "active"}]},
        {"entries": [{"task_id": "a", "scene": "s", "failure": None, "state": "active", "attempts": 0}] * 2},
    ],
)
def test_malformed_pool_file_is_a_checkpoint_error(doc, tmp_path):
    with pytest.raises(CheckpointError):
        FailurePool.from_json(doc)
    p = tmp_path / "pool.json"
    p.write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        FailurePool.load(p)
    with pytest.raises(CheckpointError, match="missing"):
        FailurePool.load(tmp_path / "absent.json")


def test_mixer_exact_share_and_fallback_to_fresh():
    mixer = EpisodeMixer(0.2)
    decisions = [mixer.next(True) for _ in range(1000)]
    assert decisions.count("replay") == 200
    assert decisions[:5] == ["fresh"] * 4 + ["replay"]
    # Over a long run with an intermittently empty pool the share never exceeds eta,
    # and replay slots that find no active entry become fresh (no catch-up burst).
    mixer = EpisodeMixer(0.2)
    out = [mixer.next(i >= 50) for i in range(100)]
    assert out[:50].count("replay") == 0 and out[50:].count("replay") == 10
    assert EpisodeMixer(0.0).next(True) == "fresh"
    thirds = EpisodeMixer(1 / 3)
    assert [thirds.next(True) for _ in range(3000)].count("replay") == 1000


def test_mixer_resume_continues_identically():
    a = EpisodeMixer(0.2)
    for _ in range(7):
        a.next(True)
    b = EpisodeMixer(0.2)
    b.load_state_dict(json.loads(json.dumps(a.state_dict())))
    assert [a.next(True) for _ in range(20)] == [b.next(True) for _ in range(20)]
    with pytest.raises(CheckpointError):
        EpisodeMixer(0.3).load_state_dict(a.state_dict())
