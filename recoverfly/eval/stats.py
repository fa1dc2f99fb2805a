"""How sure a metric is: bootstrap confidence intervals over test tasks and paired tests.

The unit of resampling is the test task (`episode_id`). An evaluation seed only jitters a
task's start by `eval.start_jitter_m`, and every training seed of a variant plays the same
tasks, so a task's episodes are not independent samples: they are averaged within the task
(first over evaluation seeds, then over training seeds, each training seed weighted equally)
and the tasks are resampled. Resampling the tasks jointly keeps that correlation; resampling
them independently per training seed would count one task as several independent draws and
understate the interval. The intervals are therefore conditional on the trained seeds: the
spread between training seeds is reported beside them (`seed_means`), not folded in.

Several splits (the Avg. column) are independent sets of tasks: each split is its own stratum,
resampled on its own, and the statistic is the unweighted mean of the splits' means.

Libraries, not hand-written resampling: `scipy.stats.bootstrap` (percentile intervals, as
rliable's) and `scipy.stats.permutation_test` with `permutation_type="samples"` (a paired
test: it swaps the two policies' values within each task). A fixed generator makes every
interval and p-value the same from run to run.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from scipy import stats

from recoverfly.eval.episode_fields import METRIC_KEYS, canonical_split, spl_term

METRICS = METRIC_KEYS
CONFIDENCE = 0.95
RESAMPLES = 9999
RNG_SEED = 20211  # any fixed value: intervals are reproducible, not tuned
_BATCH = 1000  # resamples held in memory at once

# training seed label -> that run's episode results (lines of eval/<policy>/episodes.jsonl)
Runs = Mapping[str, Sequence[Mapping[str, Any]]]
RESAMPLED = ("test tasks resampled with replacement (scipy.stats.bootstrap, percentile, "
             f"{RESAMPLES} resamples); a task's episodes over evaluation seeds and training seeds "
             "stay together, each training seed weighted equally; splits of Avg. resampled separately")


def episode_value(result: Mapping[str, Any], metric: str, success_radius: float = 20.0) -> float:
    """One episode's contribution to a metric, in the unit of metrics.json (% or metres)."""
    if metric == "SR":
        return 100.0 * bool(result["success"])
    if metric == "OSR":
        return 100.0 * bool(result["oracle_success"])
    if metric == "SPL":
        return 100.0 * spl_term(result["success"], result["gt_length"], result["path_length"], success_radius)
    if metric == "NE":
        return float(result["ne"])
    raise ValueError(f"unknown metric {metric!r}; expected one of {', '.join(METRICS)}")


def _selected(result: Mapping[str, Any], split: str, subset: str) -> bool:
    return canonical_split(result["split"]) == split and subset in ("full", result["difficulty"])


def per_task(results: Sequence[Mapping[str, Any]], split: str, subset: str, metric: str,
             success_radius: float = 20.0) -> dict[str, float]:
    """Task id -> the metric averaged over that task's episodes (its evaluation seeds)."""
    sums: dict[str, list[float]] = {}
    for r in results:
        if _selected(r, split, subset):
            sums.setdefault(str(r["episode_id"]), []).append(episode_value(r, metric, success_radius))
    return {t: float(np.mean(v)) for t, v in sums.items()}


def task_matrix(runs: Runs, split: str, subset: str, metric: str,
                success_radius: float = 20.0) -> tuple[list[str], list[str], np.ndarray]:
    """(training seeds, tasks every seed played, matrix [seed, task]) of per-task values."""
    seeds = list(runs)
    tables = [per_task(runs[s], split, subset, metric, success_radius) for s in seeds]
    common = sorted(set.intersection(*(set(t) for t in tables))) if tables else []
    matrix = np.array([[t[task] for task in common] for t in tables], dtype=float).reshape(len(seeds), len(common))
    return seeds, common, matrix


@dataclass(frozen=True)
class Estimate:
    """A mean with its 95% interval (None with fewer than 2 tasks), the tasks behind it and
    each training seed's own mean."""

    mean: float
    low: float | None
    high: float | None
    n_tasks: int
    seed_means: dict[str, float] = field(default_factory=dict)

    @property
    def ci(self) -> tuple[float, float] | None:
        return None if self.low is None or self.high is None else (self.low, self.high)

    def excludes_zero(self) -> int:
        """+1 if the interval lies above 0, -1 below, 0 if it covers 0 (or is missing)."""
        if self.ci is None:
            return 0
        return 1 if self.low > 0 else -1 if self.high < 0 else 0

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Difference(Estimate):
    """A paired difference (new minus baseline, on the same tasks) and its paired test."""

    p_value: float | None = None


def _mean_of_means(*strata: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean([np.mean(s, axis=axis) for s in strata], axis=0)


def interval(strata: Sequence[np.ndarray]) -> tuple[float | None, float | None]:
    """The 95% percentile bootstrap interval of the mean of the strata's means."""
    strata = [np.asarray(s, dtype=float) for s in strata]
    if any(s.size < 2 for s in strata):
        return None, None
    if all(np.all(s == s[0]) for s in strata):  # nothing varies: the interval is the point
        value = float(_mean_of_means(*strata))
        return value, value
    res = stats.bootstrap(tuple(strata), _mean_of_means, n_resamples=RESAMPLES, batch=_BATCH, vectorized=True,
                          paired=False, confidence_level=CONFIDENCE, method="percentile",
                          rng=np.random.default_rng(RNG_SEED))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def paired_p_value(new: Sequence[np.ndarray], base: Sequence[np.ndarray]) -> float | None:
    """Two-sided p-value of a paired permutation test (the two policies swapped within tasks)
    of the mean of the strata's mean differences; exact when 2^tasks <= the resamples."""
    new = [np.asarray(s, dtype=float) for s in new]
    base = [np.asarray(s, dtype=float) for s in base]
    if sum(s.size for s in new) < 2:
        return None
    if all(np.array_equal(a, b) for a, b in zip(new, base)):
        return 1.0
    bounds = np.cumsum([0] + [s.size for s in new])
    slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]

    def statistic(x, y, axis=-1):
        d = x - y
        return np.mean([np.mean(d[..., s], axis=-1) for s in slices], axis=0)

    res = stats.permutation_test((np.concatenate(new), np.concatenate(base)), statistic,
                                 permutation_type="samples", vectorized=True, n_resamples=RESAMPLES,
                                 batch=_BATCH, alternative="two-sided", rng=np.random.default_rng(RNG_SEED))
    return float(min(1.0, res.pvalue))


def _strata(runs: Runs, splits: Sequence[str], subset: str, metric: str, radius: float):
    """Per split: (seeds, tasks, matrix); None if a split has no task every seed played."""
    out = []
    for split in splits:
        seeds, tasks, matrix = task_matrix(runs, split, subset, metric, radius)
        if not tasks:
            return None
        out.append((seeds, tasks, matrix))
    return out


def estimate(runs: Runs, splits: str | Sequence[str], subset: str = "full", metric: str = "SR",
             success_radius: float = 20.0) -> Estimate | None:
    """Mean and 95% CI of a metric over the tasks of one split (or the unweighted mean over
    several splits); None when a split has no task that every training seed played."""
    splits = [splits] if isinstance(splits, str) else list(splits)
    strata = _strata(runs, splits, subset, metric, success_radius)
    if not strata or not runs:
        return None
    values = [m.mean(axis=0) for _, _, m in strata]  # per task: mean over training seeds
    low, high = interval(values)
    seeds = strata[0][0]
    seed_means = {s: float(np.mean([m[i].mean() for _, _, m in strata])) for i, s in enumerate(seeds)}
    return Estimate(float(_mean_of_means(*values)), low, high, sum(len(t) for _, t, _ in strata), seed_means)


def difference(new: Runs, base: Runs, splits: str | Sequence[str], subset: str = "full", metric: str = "SR",
               success_radius: float = 20.0) -> Difference | None:
    """New minus baseline on the tasks both played (per split), with its 95% paired-bootstrap
    CI and paired permutation test. The two sides may have different training seeds (the
    initial policy has one): each side is first averaged over its own seeds within a task.
    `seed_means` holds each of new's training seeds minus the baseline's seed mean."""
    splits = [splits] if isinstance(splits, str) else list(splits)
    a, b = (_strata(r, splits, subset, metric, success_radius) for r in (new, base))
    if not a or not b or not new or not base:
        return None
    new_vals, base_vals, new_seed_rows = [], [], []
    for (seeds_a, tasks_a, ma), (_, tasks_b, mb) in zip(a, b):
        common = sorted(set(tasks_a) & set(tasks_b))
        if not common:
            return None
        ia = [tasks_a.index(t) for t in common]
        ib = [tasks_b.index(t) for t in common]
        new_vals.append(ma[:, ia].mean(axis=0))
        base_vals.append(mb[:, ib].mean(axis=0))
        new_seed_rows.append(ma[:, ia])
    diffs = [x - y for x, y in zip(new_vals, base_vals)]
    low, high = interval(diffs)
    base_mean = float(_mean_of_means(*base_vals))
    seed_means = {s: float(np.mean([rows[i].mean() for rows in new_seed_rows])) - base_mean
                  for i, s in enumerate(a[0][0])}
    return Difference(float(_mean_of_means(*diffs)), low, high, sum(len(d) for d in diffs), seed_means,
                      p_value=paired_p_value(new_vals, base_vals))


def failure_share(results: Sequence[Mapping[str, Any]], event: str, splits: Sequence[str]) -> Estimate | None:
    """The share (%) of failed episodes that ended in `event`, with a 95% CI from resampling
    tasks (all of a task's episodes together; scipy's paired resampling of the per-task event
    and failure counts). None without failures."""
    counts: dict[str, list[int]] = {}
    for r in results:
        if canonical_split(r["split"]) in splits and not r["success"]:
            c = counts.setdefault(str(r["episode_id"]), [0, 0])
            c[0] += r["termination"] == event
            c[1] += 1
    if not counts:
        return None
    hits = np.array([c[0] for c in counts.values()], dtype=float)
    fails = np.array([c[1] for c in counts.values()], dtype=float)

    def share(h, f, axis=-1):
        return 100.0 * np.sum(h, axis=axis) / np.sum(f, axis=axis)

    value = float(share(hits, fails))
    if hits.size < 2 or np.all(hits / fails == hits[0] / fails[0]):
        low = high = value if hits.size >= 2 else None
    else:
        res = stats.bootstrap((hits, fails), share, n_resamples=RESAMPLES, batch=_BATCH, vectorized=True, paired=True,
                              confidence_level=CONFIDENCE, method="percentile", rng=np.random.default_rng(RNG_SEED))
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return Estimate(value, low, high, int(hits.size))
