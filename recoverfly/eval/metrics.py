"""TravelUAV metrics (NE, SR, OSR, SPL) on Full/Easy/Hard, and their mean/std over seeds.

Pure functions over per-episode result dicts (one line of `eval/<policy>/episodes.jsonl`):
`episode_id, split, scene, difficulty, seed, success, oracle_success, ne, path_length,
gt_length, steps, termination`.

Conventions (the paper's "Experimental Setup" metrics, computed as TravelUAV does):
- SR, OSR, SPL are percentages; NE is the mean final distance to the goal in metres.
- SPL term: S * max(L / max(L, P), 0) with L = gt_length - 20 (TravelUAV's `calculate_spl`:
  the reference length minus the success radius, not clipped). So a reference of 20 m or less
  scores 0, as in TravelUAV; its one undefined case, L = P = 0 (0/0, NaN there, which would
  make the whole mean NaN), scores 0 too.
- An empty subset (e.g. no hard episodes) has n = 0 and None for every metric, never NaN.
- Over seeds: mean and *population* std (ddof = 0) of the per-seed values; one seed gives
  std 0. A seed with no episodes in a subset is left out of that subset's mean.
- Per-seed keys in metrics.json are strings (JSON object keys); `n` of an aggregated subset
  is the total number of episode results over all seeds.
- `{metric}_ci` of an aggregated subset: the 95% bootstrap CI [low, high] of its mean over
  the tasks (a task's seeds kept together; eval/stats.py), None with fewer than 2 tasks.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from recoverfly.errors import DataError
from recoverfly.eval.episode_fields import (EVAL_SPLIT_NAMES, METRIC_KEYS, RESULT_KEYS, SUBSETS,  # noqa: F401
                                            TEST_SPLIT_NAMES, canonical_split, spl_term)
from recoverfly.io import make_output_dir, write_bytes

def summarize(results: Sequence[Mapping[str, Any]], success_radius: float = 20.0) -> dict[str, Any]:
    """NE (m), SR, OSR, SPL (%) and n over a list of episode results; None metrics if empty."""
    n = len(results)
    if n == 0:
        return {"NE": None, "SR": None, "OSR": None, "SPL": None, "n": 0}
    return {
        "NE": sum(float(r["ne"]) for r in results) / n,
        "SR": 100.0 * sum(bool(r["success"]) for r in results) / n,
        "OSR": 100.0 * sum(bool(r["oracle_success"]) for r in results) / n,
        "SPL": 100.0 * sum(
            spl_term(r["success"], r["gt_length"], r["path_length"], success_radius) for r in results
        ) / n,
        "n": n,
    }


def split_metrics(results: Sequence[Mapping[str, Any]], success_radius: float = 20.0) -> dict[str, dict]:
    """`{"full", "easy", "hard"}` summaries; easy/hard by each result's `difficulty`."""
    for r in results:
        if r["difficulty"] not in ("easy", "hard"):
            raise DataError(f"episode {r['episode_id']}: difficulty {r['difficulty']!r} is not easy|hard")
    return {
        "full": summarize(results, success_radius),
        "easy": summarize([r for r in results if r["difficulty"] == "easy"], success_radius),
        "hard": summarize([r for r in results if r["difficulty"] == "hard"], success_radius),
    }


def mean_std(values: Iterable[float | None]) -> tuple[float | None, float | None]:
    """Mean and population std (ddof=0) of the non-None values; (None, None) if there are none."""
    vals = [float(v) for v in values if v is not None]
    if not vals:
        return None, None
    mean = sum(vals) / len(vals)
    return mean, math.sqrt(sum((v - mean) ** 2 for v in vals) / len(vals))


def over_seeds(per_seed: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Each subset's mean and population std over the seeds that have episodes, and the total
    n: how metrics.json (and a report that leaves a seed out) averages over seeds."""
    out: dict[str, dict[str, Any]] = {}
    for subset in SUBSETS:
        blocks = [v.get(subset, {}) for v in per_seed.values()]
        block: dict[str, Any] = {}
        for key in METRIC_KEYS:
            block[key], block[f"{key}_std"] = mean_std(b.get(key) for b in blocks if (b.get("n") or 0) > 0)
        block["n"] = sum(int(b.get("n") or 0) for b in blocks)
        out[subset] = block
    return out


def aggregate(
    results: Sequence[Mapping[str, Any]],
    seeds: Sequence[int] | None = None,
    success_radius: float = 20.0,
) -> dict[str, dict]:
    """The metrics.json structure from episode results (all splits found in `results`).

    `seeds=None` uses every seed present; otherwise only the listed seeds are aggregated and a
    listed seed without results still appears in `per_seed` with n = 0, so it is visible.
    """
    check_results(results)
    # A fixed order (episode id, seed), not the file's: float sums then do not depend on the
    # order in which episodes finished, so metrics.json is byte-identical however the
    # evaluation was interrupted, resumed or spread over workers.
    results = sorted(results, key=lambda r: (str(r["episode_id"]), int(r["seed"])))
    seed_list = sorted({int(r["seed"]) for r in results}) if seeds is None else [int(s) for s in seeds]
    wanted = set(seed_list)
    by_split: dict[str, list[Mapping[str, Any]]] = {}
    for r in results:  # every split in the input appears, even if none of its seeds is wanted
        rows = by_split.setdefault(canonical_split(r["split"]), [])
        if int(r["seed"]) in wanted:
            rows.append(r)
    out: dict[str, dict] = {}
    for split in [s for s in EVAL_SPLIT_NAMES if s in by_split]:
        rows = by_split[split]
        per_seed = {
            str(seed): split_metrics([r for r in rows if int(r["seed"]) == seed], success_radius)
            for seed in seed_list
        }
        entry: dict[str, Any] = over_seeds(per_seed)
        _add_intervals(entry, rows, split, success_radius)
        entry["per_seed"] = per_seed
        terminations: dict[str, int] = {}
        for r in rows:
            terminations[str(r["termination"])] = terminations.get(str(r["termination"]), 0) + 1
        entry["terminations"] = dict(sorted(terminations.items()))
        out[split] = entry
    return out


def _add_intervals(entry: dict[str, Any], rows: Sequence[Mapping[str, Any]], split: str,
                   success_radius: float) -> None:
    """`{metric}_ci` per subset: the bootstrap interval over the split's tasks."""
    from recoverfly.eval.stats import estimate  # scipy loads only where intervals are computed

    for subset in SUBSETS:
        for key in METRIC_KEYS:
            est = estimate({"": rows}, split, subset, key, success_radius) if entry[subset]["n"] else None
            entry[subset][f"{key}_ci"] = list(est.ci) if est is not None and est.ci is not None else None


def check_results(results: Sequence[Mapping[str, Any]]) -> None:
    """Refuse results that lack a field or repeat an (episode_id, seed) pair."""
    seen: set[tuple[str, int]] = set()
    for i, r in enumerate(results):
        missing = [k for k in RESULT_KEYS if k not in r]
        if missing:
            raise DataError(f"episode result {i}: missing field(s) {', '.join(missing)}")
        if not isinstance(r["seed"], int):
            raise DataError(f"episode result {i}: seed {r['seed']!r} is not an integer")
        key = (str(r["episode_id"]), int(r["seed"]))
        if key in seen:
            raise DataError(f"episode {key[0]} seed {key[1]} appears twice")
        seen.add(key)


def read_jsonl(path: Path) -> list[dict]:
    """Read a JSON-lines file; DataError names the file and line of a bad record."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file is missing")
    out = []
    for lineno, line in enumerate(path.read_bytes().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line.decode("utf-8")))
        except UnicodeDecodeError:
            raise DataError(f"{path}: line {lineno}: not UTF-8 text") from None
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: line {lineno}: not valid JSON ({exc.msg})") from None
    return out


def read_episode_results(path: Path) -> list[dict]:
    """Read and check `eval/<policy>/episodes.jsonl`."""
    results = read_jsonl(path)
    try:
        check_results(results)
    except DataError as exc:
        raise DataError(f"{path}: {exc}") from None
    return results


def read_metrics(path: Path) -> dict:
    """Read `eval/<policy>/metrics.json`; DataError if it is not a JSON object."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file is missing")
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except ValueError as exc:  # JSON or UTF-8
        raise DataError(f"{path}: not valid JSON ({getattr(exc, 'msg', None) or exc.__class__.__name__})") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a JSON object of splits")
    return data


def metrics_bytes(metrics: Mapping[str, Any]) -> bytes:
    """metrics.json's exact content."""
    return (json.dumps(metrics, indent=2, sort_keys=False) + "\n").encode("utf-8")


def write_metrics(path: Path, metrics: Mapping[str, Any]) -> Path:
    """Write metrics.json atomically (temporary name, fsync, rename)."""
    path = Path(path)
    make_output_dir(path.parent)
    return write_bytes(path, metrics_bytes(metrics))
