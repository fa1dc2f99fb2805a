"""Fixture builders for report tests: metrics.json structures and run/study directories."""

import json
from pathlib import Path

import pytest

SEEDS = ("1", "42", "12345")
SPLITS = ("seen", "unseen-map", "unseen-object")


def block(ne, sr, osr, spl, std=0.0, n=10):
    return {"NE": ne, "SR": sr, "OSR": osr, "SPL": spl, "NE_std": std, "SR_std": std,
            "OSR_std": std, "SPL_std": std, "n": n}


def split_metrics(full, easy=None, hard=None, seeds=SEEDS, std=0.0):
    """One split of metrics.json; `full` etc. are (NE, SR, OSR, SPL) tuples."""
    easy, hard = easy or full, hard or full
    per_seed = {s: {k: {"NE": v[0], "SR": v[1], "OSR": v[2], "SPL": v[3], "n": 5}
                    for k, v in (("full", full), ("easy", easy), ("hard", hard))} for s in seeds}
    return {"full": block(*full, std=std), "easy": block(*easy, std=std), "hard": block(*hard, std=std),
            "per_seed": per_seed, "terminations": {"success": 3, "collision": 2}}


def sr_metrics(srs, seeds=SEEDS):
    """metrics.json with only full-split SR mattering: {split: SR}."""
    return {s: split_metrics((50.0, sr, sr, sr), seeds=seeds) for s, sr in srs.items()}


def write_json(path: Path, data) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


@pytest.fixture
def helpers():
    class H:
        pass
    h = H()
    h.block, h.split_metrics, h.sr_metrics, h.write_json = block, split_metrics, sr_metrics, write_json
    h.SEEDS, h.SPLITS = SEEDS, SPLITS
    return h
