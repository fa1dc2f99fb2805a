"""Bootstrap CIs and paired tests on synthetic episode records whose true effect is known."""

from __future__ import annotations

import numpy as np
import pytest

from recoverfly.eval import stats


def episodes(success, split="test-seen", seeds=(1,), difficulty="easy", prefix="t"):
    """One record per task and evaluation seed; success[i] is task i's outcome (all seeds)."""
    out = []
    for i, s in enumerate(success):
        for seed in seeds:
            out.append({"episode_id": f"{prefix}{i}", "split": split, "scene": "s0", "difficulty": difficulty,
                        "seed": seed, "success": bool(s), "oracle_success": bool(s), "ne": 5.0 if s else 80.0,
                        "path_length": 100.0, "gt_length": 100.0, "steps": 10,
                        "termination": "success" if s else "collision"})
    return out


def bernoulli(p, n, seed):
    return np.random.default_rng(seed).random(n) < p


def test_large_effect_gives_an_interval_above_zero_and_a_small_p():
    base = {"0": episodes(bernoulli(0.3, 200, 1))}
    new = {s: episodes(bernoulli(0.8, 200, 10 + i)) for i, s in enumerate(("0", "1", "2"))}
    d = stats.difference(new, base, "seen")
    assert d.low > 0 and d.excludes_zero() == 1
    assert 35 < d.mean < 65 and d.p_value < 0.001
    assert set(d.seed_means) == {"0", "1", "2"}


def test_no_effect_gives_an_interval_covering_zero():
    outcomes = bernoulli(0.4, 150, 3)
    flipped = outcomes.copy()  # the same SR, different tasks solved: no effect on the mean
    idx_s, idx_f = np.flatnonzero(outcomes)[:20], np.flatnonzero(~outcomes)[:20]
    flipped[idx_s], flipped[idx_f] = False, True
    d = stats.difference({"0": episodes(flipped)}, {"0": episodes(outcomes)}, "seen")
    assert d.mean == pytest.approx(0.0)
    assert d.low < 0 < d.high and d.excludes_zero() == 0
    assert d.p_value > 0.5


def test_interval_shrinks_with_more_tasks_and_brackets_the_mean():
    small = stats.estimate({"0": episodes(bernoulli(0.5, 40, 4))}, "seen")
    large = stats.estimate({"0": episodes(bernoulli(0.5, 400, 4))}, "seen")
    for e in (small, large):
        assert e.low <= e.mean <= e.high
    assert (large.high - large.low) < 0.5 * (small.high - small.low)
    # binomial SE at n = 400, p = 0.5: 2.5 pp; a 95% interval is about +-4.9 pp
    assert 7 < large.high - large.low < 12


def test_evaluation_seeds_of_a_task_are_not_counted_as_independent_samples():
    outcomes = bernoulli(0.5, 50, 5)
    one = stats.estimate({"0": episodes(outcomes, seeds=(1,))}, "seen")
    three = stats.estimate({"0": episodes(outcomes, seeds=(1, 42, 12345))}, "seen")
    assert one.n_tasks == three.n_tasks == 50
    assert (three.low, three.high) == (one.low, one.high)


def test_training_seeds_weighted_equally_and_reported_one_by_one():
    runs = {"0": episodes([1] * 10 + [0] * 10), "1": episodes([0] * 20)}
    e = stats.estimate(runs, "seen")
    assert e.mean == pytest.approx(25.0)
    assert e.seed_means == {"0": pytest.approx(50.0), "1": pytest.approx(0.0)}


def test_avg_over_splits_is_the_unweighted_mean_of_split_means():
    runs = {"0": episodes([1] * 10, "test-seen") + episodes([0] * 30, "test-unseen-map", prefix="m")}
    e = stats.estimate(runs, ["seen", "unseen-map"])
    assert e.mean == pytest.approx(50.0)
    assert e.n_tasks == 40 and e.low == e.high == 50.0  # nothing varies within a split


def test_subsets_metrics_and_degenerate_inputs():
    rs = episodes([1, 0, 1, 0], difficulty="easy") + episodes([0, 0], difficulty="hard", prefix="h")
    assert stats.estimate({"0": rs}, "seen", "easy").mean == pytest.approx(50.0)
    assert stats.estimate({"0": rs}, "seen", "hard", "NE").mean == pytest.approx(80.0)
    assert stats.estimate({"0": rs}, "unseen-map") is None  # no tasks there
    assert stats.estimate({"0": episodes([1])}, "seen").ci is None  # one task: no interval
    same = {"0": episodes([1, 0, 1])}
    assert stats.difference(same, same, "seen").p_value == 1.0


def test_difference_uses_only_the_tasks_both_sides_played():
    base = {"0": episodes([0] * 10)}
    new = {"0": episodes([1] * 5)}  # tasks t0..t4 only
    d = stats.difference(new, base, "seen")
    assert d.n_tasks == 5 and d.mean == pytest.approx(100.0)


def test_failure_share_of_collisions():
    rs = episodes([0] * 8 + [1] * 2)
    for r in rs[:2]:
        r["termination"] = "away"
    share = stats.failure_share(rs, "collision", ["seen"])
    assert share.mean == pytest.approx(75.0) and share.low < 75.0 < share.high
    assert stats.failure_share(episodes([1, 1]), "collision", ["seen"]) is None


def test_results_are_deterministic():
    runs = {"0": episodes(bernoulli(0.5, 60, 6))}
    assert stats.estimate(runs, "seen") == stats.estimate(runs, "seen")
