"""The one place the report reads `stageN/log.jsonl` fields by name.

The trainer's log keys may move into namespaces (`rollout/success_rate`, `train/kl_ref`, ...);
each field lists the names it is found under, newest first, so adapting to a rename is one
edit here.
"""

from __future__ import annotations

from typing import Any, Mapping

LOG_FIELDS: dict[str, tuple[str, ...]] = {
    "update": ("update",),
    "success_rate": ("rollout/success_rate", "success_rate"),
    "mean_return": ("rollout/mean_return", "mean_return"),
    "kl_ref": ("train/kl_ref", "kl_ref"),
    "entropy": ("train/entropy", "entropy"),
    "clip_frac": ("train/clip_frac", "clip_frac"),
    "budget_share": ("curriculum/budget_share", "budget_share"),
}
CURVES: dict[str, str] = {  # learning-curve panels: field -> axis label
    "success_rate": "training success rate",
    "mean_return": "average return",
    "kl_ref": "KL to the reference",
    "entropy": "entropy (valid tokens)",
    "clip_frac": "clip fraction",
}


def log_value(record: Mapping[str, Any], field: str) -> float | None:
    """A log record's value of `field` under any of its names; None when it has none."""
    for name in LOG_FIELDS[field]:
        if name in record and record[name] is not None:
            return float(record[name])
    return None
