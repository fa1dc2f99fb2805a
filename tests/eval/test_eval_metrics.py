"""Hand-computed checks of the TravelUAV metrics and their aggregation over seeds."""

import json
import math

import numpy as np
import pytest

from recoverfly.errors import DataError
from recoverfly.eval.metrics import (
    aggregate, canonical_split, mean_std, read_episode_results, spl_term, split_metrics, summarize,
    write_metrics, read_metrics,
)


def ep(eid, difficulty="easy", success=False, osr=False, ne=0.0, path=0.0, gt=0.0, seed=1,
       split="test-seen", termination=None):
    return {
        "episode_id": eid, "split": split, "scene": "s0", "difficulty": difficulty, "seed": seed,
        "success": success, "oracle_success": osr, "ne": ne, "path_length": path, "gt_length": gt,
        "steps": 10, "termination": termination or ("success" if success else "collision"),
    }


FOUR = [
    ep("e1", "easy", True, True, ne=5, path=150, gt=120),    # L=100, P=150 -> 2/3
    ep("e2", "easy", False, True, ne=40, path=80, gt=100),   # failure -> 0
    ep("e3", "hard", True, True, ne=10, path=250, gt=300),   # L=280 > P -> 1
    ep("e4", "hard", False, False, ne=200, path=100, gt=400, termination="timeout"),
]


def test_spl_term_cases():
    assert spl_term(True, 120, 150) == pytest.approx(100 / 150)
    assert spl_term(True, 300, 250) == 1.0           # shorter than the reference: capped at 1
    assert spl_term(False, 300, 250) == 0.0
    assert spl_term(True, 50, 40, success_radius=10) == 1.0


def _traveluav_spl(gt_length, pred_length):
    """utils/metric.py `calculate_spl` for one successful episode, numpy floats as there."""
    path_length = np.float64(gt_length) - 20
    with np.errstate(divide="ignore", invalid="ignore"):
        spl = path_length / max(path_length, np.float64(pred_length))
    return max(spl, 0)


@pytest.mark.parametrize("gt, path", [(120, 150), (300, 250), (21, 0), (21, 0.5), (20, 3), (15, 3), (15, 0),
                                      (0, 0), (0, 7), (19.99, 40), (40, 20)])
def test_spl_term_is_traveluavs_formula_reference_of_20_m_or_less_included(gt, path):
    assert spl_term(True, gt, path) == pytest.approx(float(_traveluav_spl(gt, path)))


def test_spl_term_where_traveluav_divides_zero_by_zero():
    assert np.isnan(_traveluav_spl(20, 0))  # TravelUAV's mean would be NaN; ours counts it 0
    assert spl_term(True, 20, 0) == 0.0


def test_summarize_hand_computed():
    m = summarize(FOUR)
    assert m["n"] == 4
    assert m["NE"] == pytest.approx((5 + 40 + 10 + 200) / 4)
    assert m["SR"] == pytest.approx(50.0)
    assert m["OSR"] == pytest.approx(75.0)
    assert m["SPL"] == pytest.approx(100 * (2 / 3 + 1) / 4)


def test_split_metrics_easy_hard():
    m = split_metrics(FOUR)
    assert m["easy"]["n"] == 2 and m["hard"]["n"] == 2
    assert m["easy"]["NE"] == pytest.approx(22.5)
    assert m["easy"]["OSR"] == pytest.approx(100.0)
    assert m["easy"]["SPL"] == pytest.approx(100 / 3)
    assert m["hard"]["NE"] == pytest.approx(105.0)
    assert m["hard"]["OSR"] == pytest.approx(50.0)
    assert m["hard"]["SPL"] == pytest.approx(50.0)
    assert m["full"]["SR"] == pytest.approx(50.0)


def test_empty_subset_is_none_not_nan():
    m = split_metrics([ep("a", "easy", True, True, ne=1, path=10, gt=30)])
    assert m["hard"] == {"NE": None, "SR": None, "OSR": None, "SPL": None, "n": 0}
    assert m["easy"]["SR"] == 100.0


def test_bad_difficulty_rejected():
    with pytest.raises(DataError, match="difficulty"):
        split_metrics([ep("a", "medium")])


def test_mean_std_population():
    mean, std = mean_std([50, 75, 100])
    assert mean == pytest.approx(75.0)
    assert std == pytest.approx(math.sqrt(1250 / 3))
    assert mean_std([3.0]) == (3.0, 0.0)
    assert mean_std([None]) == (None, None)


def three_seed_results():
    out = []
    for seed, wins, ne in ((1, 2, 10.0), (42, 3, 20.0), (12345, 4, 30.0)):
        for i in range(4):
            out.append(ep(f"e{i}", "easy" if i < 2 else "hard", success=i < wins, osr=True,
                          ne=ne, path=100, gt=120, seed=seed))
    return out


def test_aggregate_mean_std_over_three_seeds():
    m = aggregate(three_seed_results())
    seen = m["seen"]
    assert set(m) == {"seen"}
    assert seen["full"]["SR"] == pytest.approx(75.0)
    assert seen["full"]["SR_std"] == pytest.approx(math.sqrt(1250 / 3))
    assert seen["full"]["NE"] == pytest.approx(20.0)
    assert seen["full"]["NE_std"] == pytest.approx(math.sqrt(200 / 3))
    assert seen["full"]["OSR_std"] == 0.0
    assert seen["full"]["n"] == 12
    # easy: seeds succeed on 2, 2, 2 of the 2 easy episodes; hard: 0, 1, 2 of 2
    assert seen["easy"]["SR"] == pytest.approx(100.0) and seen["easy"]["SR_std"] == 0.0
    assert seen["hard"]["SR"] == pytest.approx(50.0)
    assert seen["hard"]["SR_std"] == pytest.approx(math.sqrt(((50) ** 2 + 0 + 50 ** 2) / 3))
    # SPL: L = 100, P = 100 -> 1 per success, so SPL equals SR per seed
    assert seen["full"]["SPL"] == pytest.approx(seen["full"]["SR"])
    assert list(seen["per_seed"]) == ["1", "42", "12345"]
    assert seen["per_seed"]["42"]["full"]["SR"] == pytest.approx(75.0)
    assert seen["terminations"] == {"collision": 3, "success": 9}


def test_aggregate_one_seed_std_zero_and_requested_seed_missing():
    results = [r for r in three_seed_results() if r["seed"] == 1]
    m = aggregate(results, seeds=[1, 42])
    assert m["seen"]["full"]["SR"] == pytest.approx(50.0)
    assert m["seen"]["full"]["SR_std"] == 0.0
    assert m["seen"]["per_seed"]["42"]["full"]["n"] == 0      # visible, not averaged in
    assert m["seen"]["per_seed"]["42"]["full"]["SR"] is None


def test_aggregate_filters_to_requested_seeds_and_splits():
    results = three_seed_results() + [ep("u1", split="test-unseen-map", success=True, gt=50, path=10)]
    m = aggregate(results, seeds=[42])
    assert set(m) == {"seen", "unseen-map"}
    assert m["seen"]["full"]["SR"] == pytest.approx(75.0) and m["seen"]["full"]["n"] == 4
    assert m["unseen-map"]["per_seed"]["42"]["full"]["n"] == 0
    assert m["unseen-map"]["full"]["SR"] is None


def test_split_names():
    assert canonical_split("test-unseen-object") == "unseen-object"
    assert canonical_split("seen") == "seen"
    with pytest.raises(DataError, match="unknown evaluation split"):
        canonical_split("train")


def test_duplicate_and_incomplete_results_rejected():
    with pytest.raises(DataError, match="appears twice"):
        aggregate([ep("a"), ep("a")])
    bad = ep("a")
    del bad["ne"]
    with pytest.raises(DataError, match="missing field"):
        aggregate([bad])


def test_metrics_and_episodes_io(tmp_path):
    path = tmp_path / "episodes.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in FOUR))
    assert read_episode_results(path) == FOUR
    m = aggregate(FOUR)
    out = write_metrics(tmp_path / "eval" / "metrics.json", m)
    assert read_metrics(out) == json.loads(json.dumps(m))
    assert not list(out.parent.glob("*.tmp"))
    path.write_text(json.dumps(FOUR[0]) + "\n{oops\n")
    with pytest.raises(DataError, match="line 2"):
        read_episode_results(path)
