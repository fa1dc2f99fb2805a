"""The paper's figures as PNGs (matplotlib Agg, no pyplot state), written atomically.

Inputs are the parsed run files: `stageN/log.jsonl` records, `stageN/replay_pool.json` and
`data/manifest.json`. Each `*_figure` function takes plain data and a path and returns the
path; the small `*_counts` helpers hold the data logic so it can be tested without images.
"""

from __future__ import annotations

from collections import Counter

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
          colours: Sequence[str] | None = None, rotate: bool = False, bar_labels: bool = True) -> Figure:
    fig = Figure(figsize=(max(4.0, 0.45 * len(labels) + 2.0), 3.4), layout="constrained")
    ax = fig.add_subplot()
    bars = ax.bar(range(len(labels)), values, color=colours or _COLOURS[0])
    if bar_labels:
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


def cold_start_failures(stage1_log: Sequence[Mapping[str, Any]], stage1_pool: Mapping[str, Any]) -> dict[str, int] | None:
    """Failure types of the replay-pool entries seeded before stage 1's first update.

    The cold start (the initial policy's failures on fresh tasks, `trainer._seed_pool`) writes
    no log record, so Figure 6 would leave those failures out although Figure 7's pool holds
    them. They are read back from what is recorded: pool entries keep insertion order, so the
    seeded ones come first; their number is the pool size after update 1 (the sum of its
    `replay` state counts) minus the fresh failures of update 1 (its failure events minus its
    failed replays: `replay_share` x `episodes` replays, `replay_success_rate` of them solved).
    That count is exact when update 1's fresh failures are all new tasks, as stage 1's
    empirical sampler repeats no task within a pass. The type counted is each entry's latest
    failure: a seeded entry that later failed a replay carries that replay's termination.
    None when the first update's record lacks those fields (then nothing is added).
    """
    first = [r for r in stage1_log if r.get("update") == 1]
    if not first or not all(k in first[0] for k in ("replay", "episodes", "replay_share", "replay_success_rate")):
        return None
    rec = first[0]
    replays = round(float(rec["replay_share"]) * int(rec["episodes"]))
    failed_replays = replays - round(float(rec["replay_success_rate"]) * replays)
    fresh_failures = sum(failure_event_counts([rec]).values()) - failed_replays
    seeded = max(0, sum(int(v) for v in rec["replay"].values()) - fresh_failures)
    return dict(Counter(str(e["failure"]) for e in list(stage1_pool.get("entries", []))[:seeded]))


def failure_events_figure(log_records: Iterable[Mapping[str, Any]], path: Path,
                          cold_start: Mapping[str, int] | None = None) -> Path:
    """Figure 6: failure events of the training rollouts, with the cold-start failures that
    seeded the pool (`cold_start_failures`) stacked on top as their own labelled segment."""
    counts = failure_event_counts(log_records)
    cold = {k: int(v) for k, v in (cold_start or {}).items() if v}
    for name in cold:
        counts.setdefault(name, 0)
    labels = list(counts)
    logged = [counts[k] for k in labels]
    seeded = [cold.get(k, 0) for k in labels]
    total = sum(logged) + sum(seeded)
    title = f"{total} closed-loop failure events during training"
    if not cold:
        return _save(_bars(labels, logged, title, "events", _COLOURS[: len(labels)]), path)
    fig = _bars(labels, logged, f"{title}\n(incl. {sum(seeded)} cold-start failures that seeded the pool)",
                "events", _COLOURS[0], bar_labels=False)  # per segment: its count inside, the total on top
    ax = fig.axes[0]
    bottom = ax.containers[0]
    bottom.set_label("training rollouts (stage logs)")
    top = ax.bar(range(len(labels)), seeded, bottom=logged, color=_COLOURS[1], label="cold start (from pool)")
    room = 0.08 * max(a + b for a, b in zip(logged, seeded))  # a segment too thin for its own label
    ax.bar_label(bottom, labels=[f"{v:g}" if v >= room and v else "" for v in logged], label_type="center", fontsize=7)
    ax.bar_label(top, labels=[f"{v:g}" if v >= room and v else "" for v in seeded], label_type="center", fontsize=7)
    ax.bar_label(top, labels=[f"{a + b:g}" for a, b in zip(logged, seeded)], fontsize=8)
    ax.legend(fontsize=8, frameon=False)
    return _save(fig, path)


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


def scene_rarity(manifest: Mapping[str, Any], rare_threshold: int | None) -> list[tuple[str, int, bool]]:
    """(scene, training episodes, rare) in decreasing count; rare as the stage-2 curriculum
    defines it, N_c < rare_threshold (none without a threshold)."""
    return [(s, c, rare_threshold is not None and c < rare_threshold) for s, c in train_scene_counts(manifest)]


def scene_distribution_figure(manifest: Mapping[str, Any], path: Path, rare_threshold: int | None = None) -> Path:
    """Training episodes per scene, long tail (Figure 9); with the curriculum's
    `rare_threshold`, rare scenes in a second colour, named in the legend and title."""
    rows = scene_rarity(manifest, rare_threshold)
    total = sum(c for _, c, _ in rows)
    rare = [c for _, c, r in rows if r]
    title = f"Training episodes per scene ({total} total)"
    if rare_threshold is not None:
        title += f"\n{len(rare)} rare scenes (< {rare_threshold} episodes): {sum(rare)} episodes, " \
                 f"{100 * sum(rare) / max(total, 1):.2f}%"
    colours = [_COLOURS[3] if r else _COLOURS[0] for _, _, r in rows]
    fig = _bars([s for s, _, _ in rows], [c for _, c, _ in rows], title, "episodes", colours, rotate=True)
    if rare_threshold is not None:
        from matplotlib.patches import Patch

        fig.axes[0].legend(handles=[Patch(color=_COLOURS[0], label=f"common (≥ {rare_threshold})"),
                                    Patch(color=_COLOURS[3], label=f"rare (< {rare_threshold})")],
                           fontsize=8, frameon=False)
    return _save(fig, path)
