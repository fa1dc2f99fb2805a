"""The training seeds of a run or variant directory, and the policy evaluations they hold.

`pipeline` and `study` write `train_seeds.json` ({"seeds": {seed: directory relative to the
run}}) into every run they train; a run without it (made before training seeds existed, or
by `train` alone) is its own single seed, labelled `run`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

from recoverfly.errors import DataError
from recoverfly.eval.metrics import METRIC_KEYS, SUBSETS, over_seeds, read_episode_results, read_metrics

TRAIN_SEEDS_FILE = "train_seeds.json"
ROOT_SEED = "run"


def seed_runs(run_dir: Path) -> dict[str, Path]:
    """Training seed label -> its run directory (the run itself when it has one seed)."""
    run_dir = Path(run_dir)
    path = run_dir / TRAIN_SEEDS_FILE
    if not path.is_file():
        return {ROOT_SEED: run_dir}
    try:
        seeds = json.loads(path.read_text())["seeds"]
        return {str(s): run_dir / str(rel) for s, rel in seeds.items()}
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError):
        raise DataError(f'{path}: expected {{"seeds": {{seed: directory}}}}') from None


def pooled_metrics(per_train_seed: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """One metrics.json-shaped dict over several training seeds' metrics.json: per split and
    evaluation seed, each metric averaged over the training seeds (equal weights) with `n` the
    fewest episodes any of them has there (so an incomplete training seed shows as an
    incomplete evaluation seed), then the usual mean and std over evaluation seeds."""
    if len(per_train_seed) == 1:
        return dict(next(iter(per_train_seed.values())))
    blocks = list(per_train_seed.values())
    out: dict[str, Any] = {}
    for split in [s for s in blocks[0] if all(s in b for b in blocks)]:
        eval_seeds = set.union(*(set(b[split].get("per_seed", {})) for b in blocks))
        per_seed = {}
        for e in eval_seeds:
            subsets = {}
            for subset in SUBSETS:
                parts = [b[split].get("per_seed", {}).get(e, {}).get(subset, {}) for b in blocks]
                block = {k: (sum(p[k] for p in parts) / len(parts) if all(p.get(k) is not None for p in parts)
                             else None) for k in METRIC_KEYS}
                block["n"] = min(int(p.get("n") or 0) for p in parts)
                subsets[subset] = block
            per_seed[e] = subsets
        terminations: dict[str, int] = {}
        for b in blocks:
            for k, v in b[split].get("terminations", {}).items():
                terminations[k] = terminations.get(k, 0) + int(v)
        out[split] = {**over_seeds(per_seed), "per_seed": per_seed, "terminations": dict(sorted(terminations.items()))}
    return out


def load_evaluations(eval_dirs: Mapping[str, Path]) -> tuple[dict | None, dict[str, list[dict]] | None, list[str]]:
    """(pooled metrics, training seed -> episode results, notes) of one policy's evaluations
    under each training seed. A seed without metrics.json is named and left out; episodes are
    given only when every seed used has its episodes.jsonl (else the CIs are left out, noted)."""
    metrics, episodes, notes = {}, {}, []
    for seed, d in eval_dirs.items():
        path = Path(d) / "metrics.json"
        if not path.is_file():
            if len(eval_dirs) > 1:
                notes.append(f"training seed {seed} missing ({path}): left out")
            continue
        metrics[seed] = read_metrics(path)
        if (Path(d) / "episodes.jsonl").is_file():
            episodes[seed] = read_episode_results(Path(d) / "episodes.jsonl")
    if not metrics:
        return None, None, notes
    if set(episodes) != set(metrics):
        notes.append("no confidence intervals: episodes.jsonl missing for training seed(s) "
                     + ", ".join(sorted(set(metrics) - set(episodes))))
        episodes = {}
    return pooled_metrics(metrics), (episodes or None), notes
