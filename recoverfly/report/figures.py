"""The paper's figures as PNGs (matplotlib Agg, no pyplot state), written atomically.

Inputs are the parsed run files: `stageN/log.jsonl` records, `stageN/replay_pool.json` and
`data/manifest.json`. Each `*_figure` function takes plain data and a path and returns the
path; the small `*_counts` helpers hold the data logic so it can be tested without images.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

FAILURE_EVENTS = ("collision", "away", "timeout", "early_stop", "stuck")
NOT_FAILURES = ("success", "invalid")  # invalid is a per-step flag, not a navigation event
POOL_STATES = ("active", "solved", "dropped")
_COLOURS = ("#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B3", "#937860", "#DA8BC3")


def _save(fig: Figure, path: Path) -> Path:
    """Render to `<path>.tmp.png` and rename, so a reader never sees a half-written PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, format="png", dpi=120, metadata={"Software": None})
    os.replace(tmp, path)
    return path


def _bars(labels: Sequence[str], values: Sequence[float], title: str, ylabel: str,
          colours: Sequence[str] | None = None, rotate: bool = False) -> Figure:
    fig = Figure(figsize=(max(4.0, 0.45 * len(labels) + 2.0), 3.4), layout="constrained")
    ax = fig.add_subplot()
    bars = ax.bar(range(len(labels)), values, color=colours or _COLOURS[0])
    ax.bar_label(bars, labels=[f"{v:g}" for v in values], fontsize=8)
    ax.set_xticks(range(len(labels)), labels, rotation=60 if rotate else 0,
                  ha="right" if rotate else "center", fontsize=8)
    ax.set_title(title, fontsize=10)
    ax.set_ylabel(ylabel)
    ax.spines[["top", "right"]].set_visible(False)
    return fig


def failure_event_counts(log_records: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    """Summed `events` over update records, success and invalid excluded (Figure 6)."""
    counts = {e: 0 for e in FAILURE_EVENTS}
    for rec in log_records:
        for name, count in (rec.get("events") or {}).items():
            if name not in NOT_FAILURES:
                counts[name] = counts.get(name, 0) + int(count)
    return counts


def failure_events_figure(log_records: Iterable[Mapping[str, Any]], path: Path) -> Path:
    counts = failure_event_counts(log_records)
    total = sum(counts.values())
    return _save(_bars(list(counts), list(counts.values()),
                       f"{total} closed-loop failure events during training", "events",
                       _COLOURS[: len(counts)]), path)


def pool_state_counts(pool: Mapping[str, Any]) -> dict[str, int]:
    """Entries per replay-pool state (Figure 7)."""
    counts = {s: 0 for s in POOL_STATES}
    for entry in pool.get("entries", []):
        counts[entry["state"]] = counts.get(entry["state"], 0) + 1
    return counts


def replay_states_figure(pool: Mapping[str, Any], path: Path) -> Path:
    counts = pool_state_counts(pool)
    return _save(_bars(list(counts), list(counts.values()),
                       f"Final failure-replay pool ({sum(counts.values())} entries)", "entries",
                       ("#DD8452", "#55A868", "#C44E52", *_COLOURS)[: len(counts)]), path)


def return_series(stage_logs: Sequence[Sequence[Mapping[str, Any]]]) -> list[float]:
    """`mean_return` per update, stage 1 then stage 2 concatenated (each in update order)."""
    out: list[float] = []
    for records in stage_logs:
        out += [float(r["mean_return"]) for r in sorted(records, key=lambda r: r.get("update", 0))]
    return out


def returns_figure(series: Mapping[str, Sequence[float]], path: Path) -> Path:
    """Average return per training step, one line per label (Figure 8)."""
    fig = Figure(figsize=(5.0, 3.2), layout="constrained")
    ax = fig.add_subplot()
    for i, (label, values) in enumerate(series.items()):
        ax.plot(range(1, len(values) + 1), list(values), label=label, color=_COLOURS[i % len(_COLOURS)],
                marker="o" if len(values) < 30 else None, markersize=3)
    ax.set_xlabel("training step (PPO update)")
    ax.set_ylabel("average return")
    ax.set_title("Average return per training step", fontsize=10)
    ax.grid(alpha=0.3)
    if series:
        ax.legend(fontsize=8)
    return _save(fig, path)


def train_scene_counts(manifest: Mapping[str, Any]) -> list[tuple[str, int]]:
    """(scene_id, training episodes) in decreasing count. The ONE place that knows the keys."""
    counts = manifest["splits"]["train"]["per_scene"]
    return sorted(((str(s), int(c)) for s, c in counts.items()), key=lambda sc: (-sc[1], sc[0]))


def scene_distribution_figure(manifest: Mapping[str, Any], path: Path, rare_threshold: int | None = None) -> Path:
    """Training episodes per scene, long tail (Figure 9); rare scenes in a second colour."""
    pairs = train_scene_counts(manifest)
    colours = [_COLOURS[3] if rare_threshold is not None and c < rare_threshold else _COLOURS[0]
               for _, c in pairs]
    return _save(_bars([s for s, _ in pairs], [c for _, c in pairs],
                       f"Training episodes per scene ({sum(c for _, c in pairs)} total)",
                       "episodes", colours, rotate=True), path)
