"""What one episode result is: its fields, the split names, and its SPL term.

The metrics over many results (`eval/metrics.py`) and their bootstrap intervals
(`eval/stats.py`) both read episodes through these, so neither needs the other's module.
"""

from __future__ import annotations

from recoverfly.errors import DataError

TEST_SPLIT_NAMES: tuple[str, ...] = ("seen", "unseen-map", "unseen-object")  # the paper's tables, `--split all`
EVAL_SPLIT_NAMES: tuple[str, ...] = (*TEST_SPLIT_NAMES, "val")
SUBSETS: tuple[str, ...] = ("full", "easy", "hard")
METRIC_KEYS: tuple[str, ...] = ("NE", "SR", "OSR", "SPL")
RESULT_KEYS: tuple[str, ...] = (
    "episode_id", "split", "scene", "difficulty", "seed", "success", "oracle_success",
    "ne", "path_length", "gt_length", "steps", "termination",
)
_SPLIT_ALIASES = {f"test-{name}": name for name in TEST_SPLIT_NAMES}


def canonical_split(name: str) -> str:
    """Map a file split name ("test-seen") or a CLI name ("seen") to the metrics name."""
    split = _SPLIT_ALIASES.get(name, name)
    if split not in EVAL_SPLIT_NAMES:
        raise DataError(f"unknown evaluation split {name!r}; expected one of {', '.join(EVAL_SPLIT_NAMES)}")
    return split


def spl_term(success: bool, gt_length: float, path_length: float, success_radius: float = 20.0) -> float:
    """One episode's SPL contribution in [0, 1]: S * max(L / max(L, P), 0), L = gt_length - success_radius
    (TravelUAV's `calculate_spl`; L <= 0 scores 0, see eval/metrics.py)."""
    ref = float(gt_length) - success_radius
    if not success or ref <= 0.0:
        return 0.0
    return ref / max(ref, float(path_length))
