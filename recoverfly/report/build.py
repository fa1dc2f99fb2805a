"""The `recoverfly report` commands: read run/study directories, build tables and figures.

Layouts read (see docs/ARCHITECTURE.md):
- run dir: `eval/<policy>/{metrics.json,episodes.jsonl}`, `stageN/{log.jsonl,replay_pool.json}`,
  `data/manifest.json`, and optionally `studies/<study>/` study dirs.
- study dir: `study.json` = {"study": name, "kind"?: ablations|sampling|ppo|sweep,
  "replay_pair"?: [baseline, new], "variants": [{"name", "label", "components": {...}}]},
  `<variant>/eval/final/...`, `<variant>/stage*/...`, `init/eval/init/metrics.json`.
- replay report: a study dir, or any two of: an evaluation dir (`RUN/eval/<policy>/`, holding
  episodes.jsonl) or a run/variant dir (its eval/final, else its eval/init).
- training seeds: a run or variant dir with `train_seeds.json` holds one run per training seed
  (see report/runs.py); a policy's row pools their evaluations, its intervals come from their
  episodes.jsonl (eval/stats.py).
Anything missing is named in the table notes (or raises MissingPrerequisite when nothing at all
is there), never skipped silently.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import yaml
from rich.text import Text

from recoverfly.config.data import DataConfig
from recoverfly.errors import DataError, MissingPrerequisite, UserError
from recoverfly.io import make_output_dir, write_text
from recoverfly.eval.metrics import EVAL_SPLIT_NAMES, TEST_SPLIT_NAMES, read_episode_results, read_jsonl
from recoverfly.eval.transitions import transitions_over_pairs
from recoverfly.report import claims, figures
from recoverfly.rl import log_keys
from recoverfly.report.render import FORMATS, to_markdown, to_rich, write_table
from recoverfly.report.runs import ROOT_SEED, TRAIN_SEEDS_FILE, load_evaluations, seed_runs
from recoverfly.report.tables import (
    SPLIT_LABELS, Comparison, Entry, Table, ablation_table, comparison_table, main_table, ppo_table, replay_table,
    sampling_table, sweep_table,
)

REPORT_KINDS = ("main", "ablations", "sampling", "replay", "ppo", "sweep", "all")
STUDY_KINDS = ("ablations", "sampling", "ppo", "sweep")
POLICY_ORDER = ("expert", "random", "fixed", "init", "final")
POLICY_LABELS = {
    "expert": "Expert (privileged)",
    "random": "Random Action",
    "fixed": "Fixed Action",
    "init": "BC init (AerialVLA analogue)",
    "final": "RecoverFly",
}
STAGES = ("stage1", "stage2")
Seeds = Sequence[int | str] | None  # the evaluation seeds a complete row must cover


@dataclass
class Section:
    """What one builder produced: tables, figure paths and notes for report.md."""

    heading: str
    tables: list[Table] = field(default_factory=list)
    intro: list[str] = field(default_factory=list)  # lines right under the heading
    figures: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    evidence: dict[str, Any] = field(default_factory=dict)  # what the claims table reads (report/claims.py)


# -- loading ------------------------------------------------------------------------------
def load_policy(eval_dirs: dict[str, Path], label: str, name: str = "", **kwargs: Any) -> Entry:
    """An Entry pooling one policy's evaluations under each training seed (seed -> eval dir):
    metrics None when none exists; episode results (for the intervals) when all have them."""
    metrics, episodes, notes = load_evaluations(eval_dirs)
    first = Path(next(iter(eval_dirs.values()))) / "metrics.json"
    source = str(first) if metrics is None or len(eval_dirs) == 1 else f"{first} (+{len(eval_dirs) - 1} seeds)"
    return Entry(label, metrics, source, episodes=episodes, name=name, load_note="; ".join(notes) or None, **kwargs)


def seed_evals(run_dir: Path, policy: str = "final") -> dict[str, Path]:
    """Training seed -> `eval/<policy>` of each of a run's training seeds."""
    return {seed: d / "eval" / policy for seed, d in seed_runs(run_dir).items()}


def load_study(study_dir: Path) -> dict[str, Any]:
    """Read and check `study.json`."""
    path = Path(study_dir) / "study.json"
    if not path.is_file():
        raise MissingPrerequisite(f"{path}: no study.json — is {study_dir} a study directory?")
    study = _read_json(path)
    if not isinstance(study, dict) or not isinstance(study.get("variants"), list) or "study" not in study:
        raise DataError(f'{path}: expected {{"study": name, "variants": [...]}}')
    for i, v in enumerate(study["variants"]):
        if not isinstance(v, dict) or "name" not in v:
            raise DataError(f"{path}: variants[{i}] has no name")
    return study


def _named(table: Table, study: dict[str, Any]) -> Table:
    """Prefix the table's file name with the study name unless they coincide."""
    name = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in str(study["study"]))
    if name != table.name:
        table.name = f"{name}_{table.name}"
    return table


def study_kind(study: dict[str, Any], study_dir: Path) -> str:
    kind = study.get("kind", study["study"])
    if kind not in STUDY_KINDS:
        raise DataError(f"{Path(study_dir) / 'study.json'}: study kind {kind!r} is not one of "
                        f"{', '.join(STUDY_KINDS)} (set \"kind\")")
    return kind


def variant_entries(study_dir: Path, study: dict[str, Any]) -> list[Entry]:
    study_dir = Path(study_dir)
    return [load_policy(seed_evals(study_dir / v["name"]), v.get("label", v["name"]), v["name"],
                        components=v.get("components", {}))
            for v in study["variants"]]


def init_entry(study_dir: Path, study: dict[str, Any]) -> Entry:
    return load_policy({ROOT_SEED: Path(study_dir) / "init" / "eval" / "init"},
                       study.get("init_label", POLICY_LABELS["init"]), "init")


def study_comparisons(kind: str, init: Entry, variants: Sequence[Entry]) -> list[Comparison]:
    """The differences the paper reads in each study: the ablation's steps (each ID minus the
    one before, ID 1 minus the initial policy) and the full method minus the initial policy;
    every sampling strategy minus the initial policy and the last (the curriculum) minus each
    other; every PPO level minus the first (token minus sequence); every setting of a sweep
    minus the initial policy."""
    def diff(new: Entry, base: Entry) -> Comparison:
        return Comparison(f"{new.label} − {base.label}", new, base)

    if kind == "ablations":
        steps = [diff(v, prev) for prev, v in zip([init, *variants[:-1]], variants)]
        return steps + ([diff(variants[-1], init)] if len(variants) > 1 else [])
    if kind == "sampling":
        last = variants[-1:]
        return [diff(v, init) for v in variants] + [diff(last[0], v) for v in variants[:-1]] if last else []
    if kind == "sweep":
        return [diff(v, init) for v in variants]
    return [diff(v, variants[0]) for v in variants[1:]]


def differences(section: Section, name: str, title: str, comparisons: Sequence[Comparison],
                fig_dir: Path | None, metrics: Sequence[str] = ("SR",), seeds: Seeds = None,
                splits: Sequence[str] = TEST_SPLIT_NAMES) -> Table:
    """The comparison table of a section (+ its forest plot under `fig_dir`), its estimates
    kept as claims evidence."""
    table = comparison_table(name, title, comparisons, metrics, seeds, with_avg=tuple(splits) == TEST_SPLIT_NAMES,
                             splits=splits)
    section.tables.append(table)
    section.evidence[table.name] = table.estimates
    items = [(f"{r.label} · {c.label}", cell.value, *cell.ci) for r in table.rows
             for cell, c in zip(r.cells[1:], table.columns[1:]) if cell.value is not None and cell.ci]
    if fig_dir is not None and items:
        section.figures.append(figures.forest_figure(items, Path(fig_dir) / f"{table.name}_forest.png",
                                                     f"{title}: paired differences, 95% CI"))
    return table


def stage_logs(run_dir: Path) -> tuple[list[list[dict]], list[Path]]:
    """Per-stage log records (stage 1 first; keys as `rl/log_keys.py` names them, also for
    logs written before the namespaces) and the stage log paths that are missing.

    A single-stage run has no stage2 log, so callers name missing logs only when none exist.
    """
    logs, missing = [], []
    for stage in STAGES:
        path = Path(run_dir) / stage / "log.jsonl"
        if path.is_file():
            logs.append([log_keys.upgrade(r) for r in read_jsonl(path)])
        else:
            missing.append(path)
    return logs, missing


# -- builders -----------------------------------------------------------------------------
def main_section(run_dir: Path, prefix: str = "", seeds: Seeds = None, fig_dir: Path | None = None) -> Section:
    """Tables 1-3 for one run dir (one table per evaluation split present; the final policy
    pooled over the run's training seeds), RecoverFly minus the initial policy with paired CIs,
    and with `fig_dir` the per-split SR chart and the forest plot."""
    run_dir = Path(run_dir)
    eval_dir = run_dir / "eval"
    extra = sorted(p.name for p in eval_dir.iterdir() if p.is_dir() and p.name not in POLICY_ORDER) \
        if eval_dir.is_dir() else []
    entries = [
        load_policy(seed_evals(run_dir) if name == "final" else {ROOT_SEED: eval_dir / name},
                    POLICY_LABELS.get(name, name), name, reference=name == "expert",
                    rule_before=name in ("random", "final"))
        for name in (*POLICY_ORDER, *extra)
    ]
    present = [e for e in entries if e.metrics is not None]
    if not present:
        raise MissingPrerequisite(f"{eval_dir}: no evaluation results (metrics.json) — run `recoverfly evaluate` first")
    section = Section(f"Main results ({run_dir})")
    scale = run_scale(run_dir)
    if scale:
        section.intro.append(scale)
    for split in EVAL_SPLIT_NAMES:
        if any(split in e.metrics for e in present):
            table = main_table(split, entries, seeds)
            if prefix:
                table.name, table.title = f"{prefix}_{table.name}", f"{table.title} ({prefix})"
            section.tables.append(table)
        elif split in TEST_SPLIT_NAMES:  # val only where it was evaluated
            section.notes.append(f"no {split} results in {eval_dir}")
    by_name = {e.name: e for e in entries}
    section.evidence["init_episodes"] = by_name["init"].episodes
    name = f"{prefix}_differences" if prefix else "main_differences"
    if by_name["init"].metrics is not None and by_name["final"].metrics is not None:
        differences(section, name, f"RecoverFly − initial policy{f' ({prefix})' if prefix else ''}",
                    [Comparison("RecoverFly − BC init", by_name["final"], by_name["init"])], fig_dir,
                    metrics=("SR", "OSR", "SPL", "NE"), seeds=seeds)
    if fig_dir is not None:
        bars = {e.label: {split: (est["mean"], est["low"], est["high"]) for t in section.tables
                          for key, est in t.estimates.items()
                          for split in [key.split("/")[1]] if key == f"{e.name}/{split}/full/SR"}
                for e in entries if not e.reference and e.name in ("init", "final")}
        bars = {k: v for k, v in bars.items() if v}
        if bars:
            section.figures.append(figures.split_sr_figure(bars, Path(fig_dir) / "split_sr.png", SPLIT_LABELS))
    return section


def _study_differences(section: Section, study: dict[str, Any], kind: str, init: Entry | None,
                       variants: list[Entry], fig_dir: Path | None, seeds: Seeds, title: str | None = None,
                       splits: list[str] | None = None) -> None:
    """The study's paired comparisons (`study_comparisons`) as a differences table, on `splits`
    (default: the test splits)."""
    comparisons = study_comparisons(kind, init, variants) if variants else []
    if comparisons:
        differences(section, _named(Table("differences", "", []), study).name,
                    title or f"{str(study['study']).capitalize()}: paired differences", comparisons, fig_dir,
                    seeds=seeds, splits=splits or TEST_SPLIT_NAMES)


def ablations_section(study_dir: Path, seeds: Seeds = None, fig_dir: Path | None = None) -> Section:
    study = load_study(study_dir)
    variants = variant_entries(study_dir, study)
    components: list[str] = []
    for v in variants:
        components += [k for k in v.components if k not in components]
    init = init_entry(study_dir, study)
    table = ablation_table(init, variants, components, seeds)
    section = Section(f"Ablations ({study_dir})", [_named(table, study)])
    _study_differences(section, study, "ablations", init, variants, fig_dir, seeds)
    return section


def sampling_section(study_dir: Path, seeds: Seeds = None, fig_dir: Path | None = None) -> Section:
    study = load_study(study_dir)
    init, variants = init_entry(study_dir, study), variant_entries(study_dir, study)
    table = sampling_table(variants, seeds, init=init)
    section = Section(f"Scene sampling ({study_dir})", [_named(table, study)])
    _study_differences(section, study, "sampling", init, variants, fig_dir, seeds)
    return section


def sweep_section(study_dir: Path, seeds: Seeds = None, fig_dir: Path | None = None) -> Section:
    """A settings sweep: SR per setting with its change against the initial policy, the paired
    differences, and each setting's critic fit (explained variance of its training rollouts)."""
    study = load_study(study_dir)
    init, variants = init_entry(study_dir, study), variant_entries(study_dir, study)
    section = Section(f"Settings sweep ({study_dir})", [_named(sweep_table(variants, seeds, init=init), study)])
    # The differences on the splits the sweep was evaluated on (val, where settings are chosen)
    evaluated = [s for s in EVAL_SPLIT_NAMES if init.metrics and s in init.metrics] or list(TEST_SPLIT_NAMES)
    _study_differences(section, study, "sweep", init, variants, fig_dir, seeds, "Settings sweep: paired differences",
                       evaluated)
    for v in study["variants"]:
        for seed, sdir in seed_runs(Path(study_dir) / v["name"]).items():
            logs, _ = stage_logs(sdir)
            fits = [r[log_keys.EXPLAINED_VARIANCE] for log in logs for r in log if log_keys.EXPLAINED_VARIANCE in r]
            if fits:
                label = v.get("label", v["name"]) + ("" if seed == ROOT_SEED else f" (seed {seed})")
                section.tables[0].notes.append(f"{label}: critic explained variance per update "
                                     f"{', '.join(f'{x:.2f}' for x in fits)} (training rollouts, before each update)")
    return section


def ppo_section(study_dir: Path, fig_dir: Path | None = None, seeds: Seeds = None) -> Section:
    """Table 7, token minus sequence with its CI and, with `fig_dir`, Figure 8 (average return
    per step of each variant, each training seed)."""
    study = load_study(study_dir)
    variants = variant_entries(study_dir, study)
    section = Section(f"Token- vs sequence-level PPO ({study_dir})", [_named(ppo_table(variants, seeds), study)])
    _study_differences(section, study, "ppo", None, variants, fig_dir, seeds)
    if fig_dir is not None:
        series = {}
        for v in study["variants"]:
            for seed, sdir in seed_runs(Path(study_dir) / v["name"]).items():
                logs, missing = stage_logs(sdir)
                label = v.get("label", v["name"]) + ("" if seed == ROOT_SEED else f" (seed {seed})")
                if not logs:
                    section.notes += [f"{label} — missing: {p}" for p in missing]
                else:
                    series[label] = figures.return_series(logs)
        if series:
            section.figures.append(figures.returns_figure(series, Path(fig_dir) / "ppo_returns.png"))
    return section


def _episodes_or_note(path: Path, notes: list[str]) -> list[dict] | None:
    if path.is_file():
        return read_episode_results(path)
    notes.append(f"missing: {path}")
    return None


NOT_TRAINED = POLICY_ORDER[:-1]  # evaluations with no training run behind them (all but "final")


@dataclass(frozen=True)
class Evaluated:
    """One side of a paired comparison: its episode results, its name in the table, and the
    run directory whose training produced it (None for an untrained policy)."""

    episodes: Path
    label: str
    train_dir: Path | None


def evaluated_policy(path: Path, label: str | None = None) -> Evaluated:
    """A replay argument, read as an evaluation directory (it holds episodes.jsonl, e.g.
    RUN/eval/init) or a run/variant directory: its final policy's evaluation, or its initial
    one when it has only eval/init (a study's init/). The label says which one was used."""
    path = Path(path)
    if (path / "episodes.jsonl").is_file() or path.parent.name == "eval":
        run = path.parent.parent if path.parent.name == "eval" else None
        name = f"{run.name}/eval/{path.name}" if run is not None else path.name
        return Evaluated(path / "episodes.jsonl", label or name, run if path.name not in NOT_TRAINED else None)
    final, init = (path / "eval" / n / "episodes.jsonl" for n in ("final", "init"))
    if not final.is_file() and init.is_file():
        return Evaluated(init, f"{label or path.name} (initial policy)", None)
    return Evaluated(final, label or f"{path.name} (final policy)", path)


def _replay_pair(run_dirs: Sequence[Path]) -> tuple[Evaluated, Evaluated, str]:
    """The two evaluations to pair and the table's name prefix: a study's `replay_pair` (else
    its first two variants), or two evaluation / run directories (baseline, new)."""
    if len(run_dirs) == 1 and (run_dirs[0] / "study.json").is_file():
        study = load_study(run_dirs[0])
        names = study.get("replay_pair") or [v["name"] for v in study["variants"][:2]]
        if len(names) != 2:
            raise DataError(f"{run_dirs[0] / 'study.json'}: need two variants for paired transitions")
        labels = {v["name"]: v.get("label", v["name"]) for v in study["variants"]}
        base, new = (evaluated_policy(run_dirs[0] / n, labels.get(n, n)) for n in names)
        return base, new, study["study"]
    if len(run_dirs) == 2:
        return evaluated_policy(run_dirs[0]), evaluated_policy(run_dirs[1]), "replay"
    raise UserError("replay report needs one study directory or exactly two evaluation or run directories "
                    "(baseline, new)")


def _seed_episodes(ev: Evaluated, notes: list[str]) -> dict[str, list[dict]] | None:
    """Training seed -> the episode results of `ev`'s evaluation in that seed's directory
    (one entry, `ROOT_SEED`, for an untrained policy or a single-seed run); None if any is missing."""
    if ev.train_dir is None or not (Path(ev.train_dir) / TRAIN_SEEDS_FILE).is_file():
        eps = _episodes_or_note(ev.episodes, notes)
        return None if eps is None else {ROOT_SEED: eps}
    evals = seed_evals(ev.train_dir, ev.episodes.parent.name)
    out = {s: _episodes_or_note(d / ev.episodes.name, notes) for s, d in evals.items()}
    return None if any(v is None for v in out.values()) else out


def _seed_pairs(base: dict[str, list], new: dict[str, list], notes: list[str]) -> list[tuple[list, list]]:
    """(baseline, new) per training seed; a single policy on one side pairs with each seed of
    the other. Seeds that one side lacks are named and left out."""
    if len(base) == 1 or len(new) == 1:
        return [(b, a) for b in base.values() for a in new.values()]
    lacking = sorted(set(base) ^ set(new))
    if lacking:
        notes.append(f"training seed {', '.join(lacking)} on one side only: left out")
    return [(base[s], new[s]) for s in base if s in new]


def replay_section(run_dirs: Sequence[Path], fig_dir: Path | None = None) -> Section:
    """Table 6 between any two evaluated policies on the same tasks (see `_replay_pair`); with
    `fig_dir`, also Figures 6 and 7 of the new policy's training, when it was trained."""
    base, new, name = _replay_pair([Path(p) for p in run_dirs])
    notes: list[str] = []
    base_eps, new_eps = _seed_episodes(base, notes), _seed_episodes(new, notes)
    pairs = _seed_pairs(base_eps, new_eps, notes) if base_eps is not None and new_eps is not None else None
    if pairs:
        by_split: dict[str, Any] = transitions_over_pairs(pairs)
        notes.append(f"Baseline episodes: {base.episodes}; new episodes: {new.episodes}")
        seeds = sorted({s for eps in (base_eps, new_eps) for s in eps if s != ROOT_SEED})
        if seeds:
            notes.append(f"Pooled over training seeds {', '.join(seeds)}: each seed's policy paired with the other "
                         "side's of the same seed (or with its single policy) on the same tasks; counts summed")
    else:
        by_split = {s: None for s in (*TEST_SPLIT_NAMES, "all")}
    title = f"Paired outcome transitions: {base.label} → {new.label}"
    table = _named(replay_table(by_split, title, notes), {"study": name})
    section = Section(f"Failure replay ({base.episodes.parent} → {new.episodes.parent})", [table])
    if fig_dir is not None:
        if new.train_dir is None:
            section.notes.append(f"no training figures: {new.label} is not a trained policy")
        else:
            _replay_figures(seed_runs(new.train_dir), Path(fig_dir), section)
    return section


def _cold_start(run_dir: Path, stage1_log: list[dict] | None, section: Section) -> dict[str, int] | None:
    """The failures that seeded stage 1's replay pool (see figures.cold_start_failures), from
    stage 1's log records (already read) and its pool file."""
    log, pool = run_dir / "stage1" / "log.jsonl", run_dir / "stage1" / "replay_pool.json"
    if stage1_log is None or not pool.is_file():
        return None
    cold = figures.cold_start_failures(stage1_log, _read_json(pool))
    if cold is None:
        section.notes.append(f"cold-start failures not shown: {log} lacks the first update's pool counts")
    return cold


def _replay_figures(seed_dirs: Mapping[str, Path], fig_dir: Path, section: Section) -> None:
    """Figure 6 (failure events during training, cold start included) and Figure 7 (final pool
    states) of a run, summed over its training seeds (`seed_dirs`: seed -> directory)."""
    records: list[dict] | None = []
    entries: list[dict] | None = []
    cold: dict[str, int] = {}
    for run_dir in seed_dirs.values():
        logs, missing = stage_logs(run_dir)
        if not logs:
            section.notes += [f"missing: {p}" for p in missing]
            records = None
        elif records is not None:
            records += [r for stage in logs for r in stage]
            stage1 = None if run_dir / STAGES[0] / "log.jsonl" in missing else logs[0]
            for name, n in (_cold_start(run_dir, stage1, section) or {}).items():
                cold[name] = cold.get(name, 0) + int(n)
        pools = [run_dir / s / "replay_pool.json" for s in reversed(STAGES) if (run_dir / s / "replay_pool.json").is_file()]
        if not pools:
            section.notes.append(f"missing: {run_dir}/stage*/replay_pool.json")
            entries = None
        elif entries is not None:
            entries += _read_json(pools[0]).get("entries", [])
    if records is not None:
        section.figures.append(figures.failure_events_figure(records, fig_dir / "failure_events.png", cold or None))
    if entries is not None:
        section.figures.append(figures.replay_states_figure({"entries": entries}, fig_dir / "replay_pool.png"))
    seeds = [s for s in seed_dirs if s != ROOT_SEED]
    if len(seeds) > 1:
        section.notes.append(f"Figures 6 and 7 (failure events, final replay pools): summed over training seeds "
                             f"{', '.join(seeds)}")


def learning_curves(run_dir: Path, fig_dir: Path, section: Section) -> None:
    """Learning curves of every training seed of a run, from their stage logs."""
    runs = {}
    for seed, sdir in seed_runs(run_dir).items():
        logs, missing = stage_logs(sdir)
        if logs:
            runs["" if seed == ROOT_SEED else seed] = logs
        else:
            section.notes += [f"learning curves: missing {p}" for p in missing]
    if runs:
        section.figures.append(figures.learning_curves_figure(runs, fig_dir / "learning_curves.png"))
        section.evidence["stage_logs"] = runs


def _targets(run_dir: Path) -> dict[str, tuple[float, float]]:
    """Episode id -> target (x, y) from the run's test split files, where present."""
    from recoverfly.sim.records import EVAL_SPLITS
    from recoverfly.data.episodes import read_episodes

    out = {}
    for split_file in EVAL_SPLITS.values():
        path = _dataset_dir(Path(run_dir)) / f"{split_file}.jsonl"
        if path.is_file():
            out.update({e.id: (e.target.position[0], e.target.position[1]) for e in read_episodes(path)})
    return out


def trajectory_cases(base: Sequence[dict], new: Sequence[dict], targets: dict[str, tuple[float, float]],
                     count: int = 4) -> list[dict]:
    """Up to `count` distinct tasks both policies played with recorded trajectories (the same
    evaluation seed), one per split first, preferring those the new policy solved and the
    baseline did not (as the paper's figure shows), then any other."""
    index = {(str(r["episode_id"]), int(r["seed"])): r for r in base if r.get("trajectory")}
    pairs = [(index[k], r) for r in new if r.get("trajectory")
             for k in [(str(r["episode_id"]), int(r["seed"]))] if k in index]
    pairs.sort(key=lambda p: (not (p[1]["success"] and not p[0]["success"]), p[0]["split"], str(p[0]["episode_id"])))
    chosen, splits_used = [], []
    for b, n in pairs:  # one task per split first, then the rest in order
        if b["split"] not in splits_used:
            chosen.append((b, n))
            splits_used.append(b["split"])
    ids = {b["episode_id"] for b, _ in chosen}
    for b, n in pairs:  # then other tasks, each once
        if b["episode_id"] not in ids:
            chosen.append((b, n))
            ids.add(b["episode_id"])
    outcome = {True: "success"}
    return [{"title": f"{b['split']} {b['episode_id']} (seed {b['seed']})", "paths": (b["trajectory"], n["trajectory"]),
             "target": targets.get(str(b["episode_id"])),
             "outcomes": (outcome.get(bool(b["success"]), b["termination"]), outcome.get(bool(n["success"]), n["termination"]))}
            for b, n in chosen[:count]]


def trajectory_figure(run_dir: Path, fig_dir: Path, section: Section) -> None:
    """The paper's qualitative trajectories: the initial and the final policy (its first
    training seed) on the same tasks, from the `trajectory` field of their episodes.jsonl."""
    base_path = Path(run_dir) / "eval" / "init" / "episodes.jsonl"
    new_path = next(iter(seed_evals(run_dir).values())) / "episodes.jsonl"
    if not base_path.is_file() or not new_path.is_file():
        section.notes.append(f"no trajectory figure: needs {base_path} and {new_path}")
        return
    cases = trajectory_cases(read_jsonl(base_path), read_jsonl(new_path), _targets(run_dir))
    if not cases:
        section.notes.append("no trajectory figure: the episodes hold no `trajectory` field "
                             "(evaluate with --set eval.save_trajectories=true)")
        return
    section.figures.append(figures.trajectories_figure(cases, fig_dir / "trajectories.png",
                                                       (POLICY_LABELS["init"], POLICY_LABELS["final"])))


def _dataset_dir(run_dir: Path) -> Path:
    """The run's dataset: `data.dir` of the config.yaml the run saved (the run directory's, else
    its init's or a stage's), else RUN/data."""
    for d in (run_dir, *(run_dir / s for s in ("init", *STAGES))):
        if (d / "config.yaml").is_file():
            data_dir = ((yaml.safe_load((d / "config.yaml").read_text()) or {}).get("data") or {}).get("dir")
            return Path(data_dir) if data_dir else run_dir / "data"
    return run_dir / "data"


def run_scale(run_dir: Path) -> str | None:
    """What a run was: its preset and episode counts next to the paper's, so that a small run
    reads as one; None when the run saved no config.yaml or no dataset manifest."""
    config_path, manifest_path = Path(run_dir) / "config.yaml", _dataset_dir(Path(run_dir)) / "manifest.json"
    if not (config_path.is_file() and manifest_path.is_file()):
        return None
    config = yaml.safe_load(config_path.read_text()) or {}
    try:
        counts = {split: int(v["count"]) for split, v in _read_json(manifest_path)["splits"].items()}
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DataError(f"{manifest_path}: no per-split episode counts ({exc})") from None
    paper = DataConfig()  # the code defaults are the paper's counts
    paper_train = sum(paper.common_counts) + sum(paper.rare_counts)
    seen, umap, uobj = (counts.get(f"test-{s}", 0) for s in TEST_SPLIT_NAMES)
    seeds = (config.get("eval") or {}).get("seeds") or []
    share = counts.get("train", 0) / paper_train
    small = share < 1 or (seen, umap, uobj) < (paper.test_seen, paper.test_unseen_map, paper.test_unseen_object)
    kind = "A small-scale run" if small else "A run at the paper's scale"
    return (f"{kind}: preset `{config.get('preset', '?')}`, {counts.get('train', 0)} training episodes "
            f"({share:.0%} of the paper's {paper_train}), test episodes per evaluation seed {seen} / {umap} / {uobj} "
            f"(seen / unseen map / unseen object; the paper's {paper.test_seen} / {paper.test_unseen_map} / "
            f"{paper.test_unseen_object}), {len(seeds)} evaluation seed{'s' if len(seeds) != 1 else ''}.")


def training_figures(run_dir: Path, fig_dir: Path, rare_threshold: int | None = None) -> Section:
    """Learning curves, Figures 6, 7 and 9 from a run dir's stage logs (Figures 6 and 7 summed
    over its training seeds), replay pools and dataset manifest, and the trajectory figure; the
    curriculum's `rare_threshold` marks Figure 9's rare scenes (a note says when it is not given)."""
    run_dir, fig_dir = Path(run_dir), Path(fig_dir)
    section = Section(f"Training ({run_dir})")
    learning_curves(run_dir, fig_dir, section)
    _replay_figures(seed_runs(run_dir), fig_dir, section)
    trajectory_figure(run_dir, fig_dir, section)
    manifest = _dataset_dir(run_dir) / "manifest.json"
    if manifest.is_file():
        try:
            section.figures.append(figures.scene_distribution_figure(
                _read_json(manifest), fig_dir / "scene_distribution.png", rare_threshold))
        except (KeyError, TypeError, AttributeError) as exc:
            raise DataError(f"{manifest}: no per-scene training counts ({exc})") from None
        if rare_threshold is None:
            section.notes.append("scene distribution: rare scenes not marked (no curriculum.rare_threshold given)")
    else:
        section.notes.append(f"missing: {manifest}")
    return section


def _read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc.msg})") from None


def study_sections(study_dir: Path, fig_dir: Path, seeds: Seeds = None) -> list[Section]:
    kind = study_kind(load_study(study_dir), study_dir)
    if kind == "ablations":
        return [ablations_section(study_dir, seeds, fig_dir), replay_section([study_dir], fig_dir / "replay")]
    if kind == "sampling":
        return [sampling_section(study_dir, seeds, fig_dir)]
    if kind == "sweep":
        return [sweep_section(study_dir, seeds, fig_dir)]
    return [ppo_section(study_dir, fig_dir, seeds)]


def all_sections(run_dirs: Sequence[Path], fig_dir: Path, seeds: Seeds = None,
                 rare_threshold: int | None = None) -> list[Section]:
    """Everything: per run dir its main tables and training figures, per study its tables."""
    sections: list[Section] = []
    prefix_runs = len([d for d in run_dirs if not (Path(d) / "study.json").is_file()]) > 1
    for d in map(Path, run_dirs):
        if (d / "study.json").is_file():
            sections += study_sections(d, fig_dir / d.name, seeds)
            continue
        run_figs = fig_dir / d.name if prefix_runs else fig_dir
        sections.append(main_section(d, d.name if prefix_runs else "", seeds, run_figs))
        sections.append(training_figures(d, run_figs, rare_threshold))
        studies = d / "studies"
        for sd in sorted(studies.iterdir()) if studies.is_dir() else []:
            if (sd / "study.json").is_file():
                sections += study_sections(sd, fig_dir / sd.name, seeds)
    sections.append(claims_section(sections))
    return sections


def claims_section(sections: Sequence[Section]) -> Section:
    """The claims table from every section's evidence (the first run's where several are
    reported: the first section to offer a piece of evidence wins)."""
    evidence: dict[str, Any] = {}
    for s in sections:
        for k, v in s.evidence.items():
            evidence.setdefault(k, v)
    return Section("Claims", [claims.claims_table(evidence)])


# -- entry point --------------------------------------------------------------------------
def report_markdown(sections: Iterable[Section], out_dir: Path) -> str:
    """report.md: every table in Markdown and every figure by its path relative to out_dir."""
    lines = ["# RecoverFly report", ""]
    for s in sections:
        lines += [f"## {s.heading}", ""]
        if s.intro:
            lines += [*s.intro, ""]
        for t in s.tables:
            lines += [to_markdown(t), ""]
        for f in s.figures:
            lines += [f"![{f.stem}]({f.relative_to(out_dir).as_posix()})", ""]
        lines += [f"- {n}" for n in s.notes]
        if s.notes:
            lines.append("")
    return "\n".join(lines)


def build_sections(kind: str, run_dirs: Sequence[Path], out_dir: Path, seeds: Seeds = None,
                   rare_threshold: int | None = None) -> list[Section]:
    """The tables, figures (written under `out_dir/figures`) and notes of one report kind."""
    if kind not in REPORT_KINDS:
        raise UserError(f"unknown report {kind!r}; choose one of {', '.join(REPORT_KINDS)}")
    run_dirs = [Path(p) for p in run_dirs]
    if not run_dirs:
        raise UserError("report needs at least one run or study directory")
    for d in run_dirs:
        if not d.is_dir():
            raise MissingPrerequisite(f"{d}: directory not found")
    fig_dir = Path(out_dir) / "figures"
    if kind == "main":
        return [main_section(d, d.name if len(run_dirs) > 1 else "", seeds, fig_dir) for d in run_dirs]
    if kind == "ablations":
        return [ablations_section(d, seeds, fig_dir) for d in run_dirs]
    if kind == "sampling":
        return [sampling_section(d, seeds, fig_dir) for d in run_dirs]
    if kind == "ppo":
        return [ppo_section(d, fig_dir, seeds) for d in run_dirs]
    if kind == "sweep":
        return [sweep_section(d, seeds, fig_dir) for d in run_dirs]
    if kind == "replay":
        return [replay_section(run_dirs, fig_dir)]
    return all_sections(run_dirs, fig_dir, seeds, rare_threshold)


def report(kind: str, run_dirs: Sequence[Path], out_dir: Path, formats: Sequence[str] = FORMATS,
           console: Any | None = None, seeds: Seeds = None, rare_threshold: int | None = None) -> list[Path]:
    """Build one kind of report into `out_dir`; returns every file written.

    `formats` picks the table files (md, tex, csv); `console` (a rich Console) also gets each
    table printed; `seeds` (e.g. cfg.eval.seeds) are the seeds every row must cover, default
    every seed any row has; `rare_threshold` (cfg.curriculum.rare_threshold) marks the rare
    scenes of Figure 9. `all` additionally writes `report.md` embedding tables and figures.
    """
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise UserError(f"unknown table format(s) {', '.join(bad)}; choose from {', '.join(FORMATS)}")
    out_dir = Path(out_dir)
    sections = build_sections(kind, run_dirs, out_dir, seeds, rare_threshold)
    written: list[Path] = []
    for s in sections:
        for t in s.tables:
            written += write_table(t, out_dir, formats)
            if console is not None:
                console.print(to_rich(t))
        written += s.figures
        if console is not None:
            for n in s.notes:
                console.print(Text(f"note: {n}", style="yellow"))
    estimates = {t.name: t.estimates for s in sections for t in s.tables if t.estimates}
    if estimates:
        written.append(write_estimates(out_dir / "metrics.json", estimates))
    if kind == "all":
        written.append(write_text(make_output_dir(out_dir) / "report.md", report_markdown(sections, out_dir)))
    return written


def write_estimates(path: Path, estimates: dict[str, dict]) -> Path:
    """The report's metrics.json: per table, every estimate behind its cells (mean, 95% CI
    bounds `low`/`high`, tasks, per-training-seed means, and `p_value` for differences),
    merged into what earlier report kinds wrote there."""
    old: dict[str, Any] = {}
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError:
            old = {}
    merged = {**(old if isinstance(old, dict) else {}), **estimates}
    make_output_dir(path.parent)
    return write_text(path, json.dumps(merged, indent=2, sort_keys=True) + "\n")
