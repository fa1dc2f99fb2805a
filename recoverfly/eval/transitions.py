"""Paired task-level outcome transitions between two policies (the paper's Table 6).

Episodes are matched on (episode_id, seed); only pairs present in both evaluations count, and
the unmatched ones are reported so a partial evaluation is never mistaken for a full one.
S->S, S->F, F->S, F->F count baseline -> new outcomes; recovery = F->S over baseline failures,
regression = S->F over baseline successes, delta SR = 100 (F->S - S->F) / N.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

from recoverfly.eval.metrics import EVAL_SPLIT_NAMES, TEST_SPLIT_NAMES, canonical_split, check_results


def transitions_from_counts(ss: int, sf: int, fs: int, ff: int) -> dict[str, Any]:
    """The derived transition statistics from the four counts (None where a ratio is 0/0)."""
    n = ss + sf + fs + ff
    return {
        "SS": ss, "SF": sf, "FS": fs, "FF": ff,
        "net": fs - sf,
        "recovery_pct": 100.0 * fs / (fs + ff) if fs + ff else None,
        "regression_pct": 100.0 * sf / (ss + sf) if ss + sf else None,
        "delta_sr_pp": 100.0 * (fs - sf) / n if n else None,
        "n": n,
    }


def _index(results: Sequence[Mapping[str, Any]]) -> dict[tuple[str, int], Mapping[str, Any]]:
    check_results(results)
    return {(str(r["episode_id"]), int(r["seed"])): r for r in results}


def paired_transitions(
    baseline_results: Sequence[Mapping[str, Any]], new_results: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """Transition statistics over matched pairs, plus `unmatched_baseline` / `unmatched_new`."""
    base, new = _index(baseline_results), _index(new_results)
    counts = {"SS": 0, "SF": 0, "FS": 0, "FF": 0}
    for key in base.keys() & new.keys():
        b = "S" if base[key]["success"] else "F"
        a = "S" if new[key]["success"] else "F"
        counts[b + a] += 1
    out = transitions_from_counts(counts["SS"], counts["SF"], counts["FS"], counts["FF"])
    out["unmatched_baseline"] = len(base.keys() - new.keys())
    out["unmatched_new"] = len(new.keys() - base.keys())
    return out


def transitions_by_split(
    baseline_results: Sequence[Mapping[str, Any]], new_results: Sequence[Mapping[str, Any]]
) -> dict[str, dict[str, Any]]:
    """Per evaluation split (present in either input) plus "all" over the three test splits
    (val, when there, is its own row and not part of "all")."""
    out: dict[str, dict[str, Any]] = {}
    for split in EVAL_SPLIT_NAMES:
        b = [r for r in baseline_results if canonical_split(r["split"]) == split]
        a = [r for r in new_results if canonical_split(r["split"]) == split]
        if b or a:
            out[split] = paired_transitions(b, a)
    tests = lambda rs: [r for r in rs if canonical_split(r["split"]) in TEST_SPLIT_NAMES]
    out["all"] = paired_transitions(tests(baseline_results), tests(new_results))
    return out


def transitions_over_pairs(
    pairs: Sequence[tuple[Sequence[Mapping[str, Any]], Sequence[Mapping[str, Any]]]]
) -> dict[str, dict[str, Any]]:
    """`transitions_by_split` over several (baseline, new) pairs of evaluations, one per
    training seed: the counts (and unmatched results) summed, the ratios from the sums."""
    per = [transitions_by_split(b, a) for b, a in pairs]
    out: dict[str, dict[str, Any]] = {}
    for split in dict.fromkeys(s for p in per for s in p):
        parts = [p[split] for p in per if split in p]
        total = {k: sum(x[k] for x in parts) for k in ("SS", "SF", "FS", "FF", "unmatched_baseline", "unmatched_new")}
        out[split] = {**transitions_from_counts(total["SS"], total["SF"], total["FS"], total["FF"]),
                      "unmatched_baseline": total["unmatched_baseline"], "unmatched_new": total["unmatched_new"]}
    return out
