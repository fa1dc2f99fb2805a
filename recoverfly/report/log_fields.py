"""The one place the report reads `stageN/log.jsonl` fields by name.

The names come from `recoverfly/rl/log_keys.py`, the trainer's one home of them; each field
lists the names it is found under, newest first (the namespaced key, then the flat name of
logs written before the namespaces), so adapting to a rename is one edit there.
"""

from __future__ import annotations

from typing import Any, Mapping

from recoverfly.rl import log_keys as K

LOG_FIELDS: dict[str, tuple[str, ...]] = {
    "update": (K.UPDATE,),
    "success_rate": (K.SUCCESS_RATE, "success_rate"),
    "mean_return": (K.MEAN_RETURN, "mean_return"),
    "kl_ref": (K.KL_REF, "kl_ref"),
    "entropy": (K.ENTROPY, "entropy"),
    "clip_frac": (K.CLIP_FRAC, "clip_frac"),
    "budget_share": (K.BUDGET_SHARE, "budget_share"),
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
