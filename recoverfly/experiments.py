"""One experiment, trained once per run directory.

A study variant and the pipeline's RecoverFly run are experiments: their key (`variant_key`)
is every setting but where and how they run, plus their training seeds. When a run directory
already holds a finished experiment with the same key (the ablations' ID 1 is the ppo study's
token-level PPO; their ID 4 is the sampling study's curriculum and the pipeline's RecoverFly),
a second one trains nothing: its `train_seeds.json` lists the first one's seed directories
(relative paths), which the report reads as its own. `variant.json` holds each one's key and,
for a shared one, where it points.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from recoverfly.config import RecoverflyConfig
from recoverfly.io import write_json
from recoverfly.report.runs import TRAIN_SEEDS_FILE, seed_runs

VARIANT_FILE = "variant.json"
EVAL_LAYOUT_KEYS = ("num_envs", "pipeline_stages", "pipeline_workers", "threads")  # how an evaluation steps, not what
STUDIES = "studies"


def variant_key(cfg: RecoverflyConfig) -> str:
    """Every setting but where and how it runs (`section_hash`; the evaluation's slots, pipeline
    stages, their workers and threads too: each episode's result does not depend on them), and
    the training seeds."""
    sections = sorted(name for name, value in cfg.to_dict().items() if isinstance(value, dict))
    digest = cfg.section_hash(*sections, without={"eval": EVAL_LAYOUT_KEYS})
    return f"{digest}-seeds-{'.'.join(map(str, cfg.run.training_seeds))}"


@dataclass(frozen=True)
class Experiment:
    """A variant's identity, computed once: its key and its training seeds."""

    key: str
    seeds: tuple[int, ...]


def experiment(cfg: RecoverflyConfig) -> Experiment:
    return Experiment(variant_key(cfg), tuple(cfg.run.training_seeds))


def _read(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def _finished_here(cand: Path, exp: Experiment) -> bool:
    """`cand` trained this experiment itself (not shared) and every training seed is done:
    `train_seeds.json` is written once all are trained and evaluated."""
    meta = _read(cand / VARIANT_FILE)
    listing = _read(cand / TRAIN_SEEDS_FILE).get("seeds", {})
    return meta.get("key") == exp.key and meta.get("same_as") is None and \
        sorted(listing) == sorted(map(str, exp.seeds))


def same_experiment(exp: Experiment, run_dir: Path, root: Path) -> Path | None:
    """The finished experiment `exp` elsewhere in the run directory `root` (the pipeline's
    run, or a variant of any study), else None."""
    if _finished_here(Path(run_dir), exp):
        return None  # it holds its own
    candidates = [root, *sorted(p for p in (root / STUDIES).glob("*/*") if p.is_dir())]
    for cand in candidates:
        if cand.resolve() != Path(run_dir).resolve() and _finished_here(cand, exp):
            return cand
    return None


def mark_experiment(exp: Experiment, run_dir: Path, same_as: Path | None) -> None:
    """Write `variant.json`: the key, and the experiment this one shares (None: its own)."""
    meta = {"key": exp.key, "same_as": None if same_as is None else os.path.relpath(same_as, run_dir)}
    before = _read(Path(run_dir) / VARIANT_FILE)
    if before == meta:
        return
    if before.get("same_as") is not None:  # it trains its own now: the listing of the other's goes
        (Path(run_dir) / TRAIN_SEEDS_FILE).unlink(missing_ok=True)
    write_json(Path(run_dir) / VARIANT_FILE, meta)


def write_seed_listing(run_dir: Path, seeds: dict[str, Path]) -> None:
    """`train_seeds.json`: seed -> its directory relative to `run_dir` (an up-to-date one is
    left untouched)."""
    listing = {"seeds": {s: Path(os.path.relpath(d, run_dir)).as_posix() for s, d in seeds.items()}}
    path = Path(run_dir) / TRAIN_SEEDS_FILE
    if _read(path) != listing:
        write_json(path, listing)


def share(exp: Experiment, run_dir: Path, source: Path) -> None:
    """Make `run_dir` read `source`'s training seeds as its own, training nothing."""
    mark_experiment(exp, run_dir, source)
    theirs = seed_runs(source)
    write_seed_listing(run_dir, {str(s): theirs[str(s)] for s in exp.seeds})
