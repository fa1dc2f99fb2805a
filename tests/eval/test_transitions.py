"""Paired outcome transitions against the paper's own Table 6."""

import pytest

from recoverfly.errors import DataError
from recoverfly.eval.transitions import paired_transitions, transitions_by_split, transitions_from_counts

# split: (SS, SF, FS, FF) -> (net, recovery %, regression %, delta SR pp, N)
TABLE6 = {
    "seen": ((493, 190, 304, 431), (114, 41.36, 27.82, 8.04, 1418)),
    "unseen-map": ((185, 226, 114, 433), (-112, 20.84, 54.99, -11.69, 958)),
    "unseen-object": ((268, 87, 108, 166), (21, 39.42, 24.51, 3.34, 629)),
    "all": ((946, 503, 526, 1030), (23, 33.80, 34.71, 0.77, 3005)),
}


@pytest.mark.parametrize("split", list(TABLE6))
def test_counts_reproduce_table6(split):
    counts, (net, rec, reg, dsr, n) = TABLE6[split]
    t = transitions_from_counts(*counts)
    assert t["net"] == net and t["n"] == n
    assert round(t["recovery_pct"], 2) == pytest.approx(rec)
    assert round(t["regression_pct"], 2) == pytest.approx(reg)
    assert round(t["delta_sr_pp"], 2) == pytest.approx(dsr)


def test_all_splits_is_the_sum_of_the_splits():
    sums = [sum(TABLE6[s][0][i] for s in ("seen", "unseen-map", "unseen-object")) for i in range(4)]
    assert tuple(sums) == TABLE6["all"][0]


def test_zero_denominators_are_none():
    t = transitions_from_counts(5, 0, 0, 0)
    assert t["recovery_pct"] is None and t["regression_pct"] == 0.0 and t["delta_sr_pp"] == 0.0
    assert transitions_from_counts(0, 0, 0, 0)["delta_sr_pp"] is None


def _results(split, counts, seed=1, prefix=""):
    """Episode results for baseline and new that realise the four transition counts."""
    base, new = [], []
    i = 0
    for kind, count in zip(("SS", "SF", "FS", "FF"), counts):
        for _ in range(count):
            common = {"episode_id": f"{prefix}{split}-{i}", "split": f"test-{split}", "scene": "s",
                      "difficulty": "easy", "seed": seed, "oracle_success": False, "ne": 1.0,
                      "path_length": 1.0, "gt_length": 1.0, "steps": 1, "termination": "x"}
            base.append({**common, "success": kind[0] == "S"})
            new.append({**common, "success": kind[1] == "S"})
            i += 1
    return base, new


def test_paired_from_results_per_split_and_all():
    base, new = [], []
    for split in ("seen", "unseen-map", "unseen-object"):
        b, a = _results(split, TABLE6[split][0])
        base += b
        new += a
    out = transitions_by_split(base, new)
    for split, (counts, (net, _, _, dsr, n)) in TABLE6.items():
        assert (out[split]["SS"], out[split]["SF"], out[split]["FS"], out[split]["FF"]) == counts
        assert out[split]["n"] == n and out[split]["net"] == net
        assert round(out[split]["delta_sr_pp"], 2) == pytest.approx(dsr)


def test_unmatched_pairs_are_counted_not_paired():
    base, new = _results("seen", (2, 1, 1, 0))
    extra_base, _ = _results("seen", (3, 0, 0, 0), prefix="only-base-")
    _, other_seed = _results("seen", (0, 0, 0, 2), seed=42)   # same ids, other seed: unmatched
    t = paired_transitions(base + extra_base, new + other_seed)
    assert (t["SS"], t["SF"], t["FS"], t["FF"], t["n"]) == (2, 1, 1, 0, 4)
    assert t["unmatched_baseline"] == 3 and t["unmatched_new"] == 2


def test_duplicates_rejected():
    base, new = _results("seen", (1, 0, 0, 0))
    with pytest.raises(DataError, match="twice"):
        paired_transitions(base + base, new)
