"""The paper's figures as PNGs (matplotlib Agg, no pyplot state), written atomically.

Inputs are the parsed run files: `stageN/log.jsonl` records, `stageN/replay_pool.json` and
`data/manifest.json`. Each `*_figure` function takes plain data and a path and returns the
path; the small `*_counts` helpers hold the data logic so it can be tested without images.
"""

from __future__ import annotations

from collections import Counter

from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from recoverfly.io import atomic_path, make_output_dir
from recoverfly.report.log_fields import CURVES, log_value
from recoverfly.rl import log_keys as K

FAILURE_EVENTS = ("collision", "away", "timeout", "early_stop", "stuck")
NOT_FAILURES = ("success", "invalid")  # invalid is a per-step flag, not a navigation event
POOL_STATES = ("active", "solved", "dropped")
_COLOURS = ("#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B3", "#937860", "#DA8BC3")


def _save(fig: Figure, path: Path) -> Path:
    """Render under a temporary name and rename, so a reader never sees a half-written PNG."""
    path = Path(path)
    make_output_dir(path.parent)
    FigureCanvasAgg(fig)
    with atomic_path(path, keep_suffix=True) as tmp:
        fig.savefig(tmp, format="png", dpi=120, metadata={"Software": None})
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
    """Summed `rollout/events` over update records, success and invalid excluded (Figure 6)."""
    counts = {e: 0 for e in FAILURE_EVENTS}
    for rec in log_records:
        for name, count in (rec.get(K.EVENTS) or {}).items():
            if name not in NOT_FAILURES:
                counts[name] = counts.get(name, 0) + int(count)
    return counts


def cold_start_failures(stage1_log: Sequence[Mapping[str, Any]], stage1_pool: Mapping[str, Any]) -> dict[str, int] | None:
    """Failure types of the replay-pool entries seeded before stage 1's first update.

    The cold start (the initial policy's failures on fresh tasks, `trainer._seed_pool`) writes
    no log record, so Figure 6 would leave those failures out although Figure 7's pool holds
    them. They are read back from what is recorded: pool entries keep insertion order, so the
    seeded ones come first; their number is the pool size after update 1 (the sum of its
    `pool/` state counts) minus the fresh failures of update 1 (its failure events minus its
    failed replays: `replay_share` x `episodes` replays, `replay_success_rate` of them solved).
    That count is exact when update 1's fresh failures are all new tasks, as stage 1's
    empirical sampler repeats no task within a pass. The type counted is each entry's latest
    failure: a seeded entry that later failed a replay carries that replay's termination.
    None when the first update's record lacks those fields (then nothing is added).
    """
    first = [r for r in stage1_log if r.get(K.UPDATE) == 1]
    needed = (*K.POOL_STATES.values(), K.EPISODES, K.REPLAY_SHARE, K.REPLAY_SUCCESS_RATE)
    if not first or not all(k in first[0] for k in needed):
        return None
    rec = first[0]
    replays = round(float(rec[K.REPLAY_SHARE]) * int(rec[K.EPISODES]))
    failed_replays = replays - round(float(rec[K.REPLAY_SUCCESS_RATE]) * replays)
    fresh_failures = sum(failure_event_counts([rec]).values()) - failed_replays
    seeded = max(0, sum(K.pool_counts(rec).values()) - fresh_failures)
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
    return curve_series(stage_logs, "mean_return")


def curve_series(stage_logs: Sequence[Sequence[Mapping[str, Any]]], field: str) -> list[float]:
    """One log field per update, stage 1 then stage 2 concatenated (each in update order);
    NaN where a record lacks it, so the updates keep their places."""
    out: list[float] = []
    for records in stage_logs:
        for r in sorted(records, key=lambda r: log_value(r, "update") or 0):
            v = log_value(r, field)
            out.append(float("nan") if v is None else v)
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
        fig.axes[0].legend(handles=[Patch(color=_COLOURS[0], label=f"common (≥ {rare_threshold})"),
                                    Patch(color=_COLOURS[3], label=f"rare (< {rare_threshold})")],
                           fontsize=8, frameon=False)
    return _save(fig, path)


def learning_curves_figure(runs: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]], path: Path) -> Path:
    """Learning curves per PPO update (success rate, return, KL to the reference, entropy, clip
    fraction), one line per training seed, the stages concatenated with a dotted line where
    stage 2 begins. `runs`: training seed -> its stage logs (stage 1 first)."""
    fig = Figure(figsize=(11.0, 2.6), layout="constrained")
    axes = fig.subplots(1, len(CURVES))
    for i, (seed, logs) in enumerate(runs.items()):
        boundary = len(logs[0]) if len(logs) > 1 else None
        for ax, (field, label) in zip(axes, CURVES.items()):
            values = curve_series(logs, field)
            ax.plot(range(1, len(values) + 1), values, color=_COLOURS[i % len(_COLOURS)], marker="o",
                    markersize=2.5, label=f"seed {seed}" if len(runs) > 1 else None)
            if boundary is not None and i == 0:
                ax.axvline(boundary + 0.5, color="0.6", linestyle=":", linewidth=1)
            ax.set_title(label, fontsize=9)
            ax.set_xlabel("PPO update", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    if len(runs) > 1:
        axes[0].legend(fontsize=7, frameon=False)
    fig.suptitle("Learning curves (dotted: stage 2 starts)", fontsize=10)
    return _save(fig, path)


Interval = tuple[float, float | None, float | None]  # mean, low, high


def split_sr_figure(rows: Mapping[str, Mapping[str, Interval]], path: Path, split_labels: Mapping[str, str]) -> Path:
    """Full-split SR per split, one bar per policy, with its 95% CI as error bars (none drawn
    where a policy has no interval). `rows`: policy label -> split -> (mean, low, high)."""
    splits = [s for s in split_labels if any(s in v for v in rows.values())]
    fig = Figure(figsize=(max(5.0, 1.6 * len(splits) + 2.0), 3.4), layout="constrained")
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(rows))
    for i, (label, by_split) in enumerate(rows.items()):
        xs = [j + (i - (len(rows) - 1) / 2) * width for j, s in enumerate(splits) if s in by_split]
        vals = [by_split[s] for s in splits if s in by_split]
        means = [m for m, _, _ in vals]
        err = [[m - lo if lo is not None else 0 for m, lo, _ in vals],
               [hi - m if hi is not None else 0 for m, _, hi in vals]]
        ax.bar(xs, means, width, yerr=err, capsize=3, label=label, color=_COLOURS[i % len(_COLOURS)])
    ax.set_xticks(range(len(splits)), [split_labels[s] for s in splits], fontsize=8)
    ax.set_ylabel("SR (%)")
    ax.set_title("Full-split success rate with 95% CIs", fontsize=10)
    ax.legend(fontsize=7, frameon=False)
    ax.spines[["top", "right"]].set_visible(False)
    return _save(fig, path)


def forest_figure(items: Sequence[tuple[str, float, float | None, float | None]], path: Path, title: str,
                  xlabel: str = "difference (percentage points)") -> Path:
    """A forest plot: one row per (label, difference, CI low, CI high), a line at 0; a row
    whose interval excludes 0 is drawn solid, one that covers 0 hollow."""
    fig = Figure(figsize=(6.4, 0.32 * len(items) + 1.2), layout="constrained")
    ax = fig.add_subplot()
    ys = list(range(len(items)))[::-1]
    for y, (label, mean, low, high) in zip(ys, items):
        decided = low is not None and (low > 0 or high < 0)
        if low is not None:
            ax.hlines(y, low, high, color=_COLOURS[0], linewidth=1.5)
        ax.plot([mean], [y], "o", color=_COLOURS[0], markerfacecolor=_COLOURS[0] if decided else "white")
    ax.axvline(0, color="0.4", linewidth=0.8)
    ax.set_yticks(ys, [label for label, *_ in items], fontsize=7)
    ax.set_xlabel(xlabel, fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, path)


def trajectories_figure(cases: Sequence[Mapping[str, Any]], path: Path, labels: tuple[str, str]) -> Path:
    """The paper's qualitative trajectories: per task, the top-down paths of two policies from
    the same start. Each case: {"title", "paths": (xyz list, xyz list), "target": (x, y) | None,
    "radius": metres, "outcomes": (str, str)}."""
    fig = Figure(figsize=(3.2 * len(cases), 3.4), layout="constrained")
    axes = fig.subplots(1, len(cases), squeeze=False)[0]
    for ax, case in zip(axes, cases):
        for k, (points, colour) in enumerate(zip(case["paths"], (_COLOURS[3], _COLOURS[2]))):
            xs, ys = [p[0] for p in points], [p[1] for p in points]
            ax.plot(xs, ys, color=colour, linewidth=1.4, label=f"{labels[k]}: {case['outcomes'][k]}")
            ax.plot(xs[-1:], ys[-1:], "x", color=colour)
        start = case["paths"][0][0]
        ax.plot([start[0]], [start[1]], "o", color="black", markersize=4, label="start")
        if case.get("target") is not None:
            from matplotlib.patches import Circle

            tx, ty = case["target"]
            ax.add_patch(Circle((tx, ty), case.get("radius", 20.0), fill=False, linestyle="--", color="0.3"))
            ax.plot([tx], [ty], "*", color="black", markersize=8, label="target")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(case["title"], fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6, frameon=False, loc="best")
    fig.suptitle("Trajectories on the same tasks (top view, metres)", fontsize=10)
    return _save(fig, path)
