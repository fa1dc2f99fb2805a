"""Table models and the builders of the paper's tables from loaded metrics.

A `Table` is plain data (columns with optional grouped headers, rows of `Cell`s carrying a
value, std or 95% CI, change, p-value and bold/underline flags); `report/render.py` turns it
into rich, Markdown, LaTeX or CSV. Builders never drop a missing or incomplete input: the row stays, its cells show
"–" and the row's note names what is missing, so nothing is silently averaged.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Literal, Mapping, Sequence

from recoverfly.eval import stats
from recoverfly.eval.metrics import TEST_SPLIT_NAMES, over_seeds

Better = Literal["higher", "lower"]
SPLIT_LABELS = {"seen": "Seen", "unseen-map": "Unseen Map", "unseen-object": "Unseen Object", "val": "Val"}

SUBSET_LABELS = {"full": "Full", "easy": "Easy", "hard": "Hard"}
METRIC_BETTER: dict[str, Better] = {"NE": "lower", "SR": "higher", "OSR": "higher", "SPL": "higher"}
ARROWS = {"lower": "↓", "higher": "↑"}


@dataclass(frozen=True)
class Column:
    key: str
    label: str
    group: str = ""
    better: Better | None = None
    decimals: int = 2
    signed: bool = False
    align: Literal["left", "center", "right"] = "right"


@dataclass
class Cell:
    value: float | int | str | bool | None = None
    std: float | None = None
    delta: float | None = None
    ci: tuple[float, float] | None = None  # 95% interval; shown instead of the std
    p: float | None = None  # paired test of a difference
    bold: bool = False
    underline: bool = False


@dataclass
class Row:
    cells: list[Cell]
    rule_before: bool = False
    ranked: bool = True
    note: str | None = None

    @property
    def label(self) -> str:
        return str(self.cells[0].value)


@dataclass
class Table:
    name: str
    title: str
    columns: list[Column]
    rows: list[Row] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    estimates: dict[str, dict[str, Any]] = field(default_factory=dict)  # key -> Estimate.to_json(), for metrics.json

    def groups(self) -> list[tuple[str, int, int]]:
        """Runs of equal consecutive group labels as (label, first column index, span)."""
        out: list[tuple[str, int, int]] = []
        for i, col in enumerate(self.columns):
            if out and out[-1][0] == col.group:
                label, start, span = out[-1]
                out[-1] = (label, start, span + 1)
            else:
                out.append((col.group, i, 1))
        return out

    def all_notes(self) -> list[str]:
        """Row notes (prefixed with the row label) then table notes."""
        return [f"{r.label} — {r.note}" for r in self.rows if r.note] + list(self.notes)


@dataclass(frozen=True)
class Entry:
    """One policy or variant: its metrics.json (None when missing) and how to show it."""

    label: str
    metrics: Mapping[str, Any] | None
    source: str = ""
    components: Mapping[str, Any] = field(default_factory=dict)
    reference: bool = False
    rule_before: bool = False
    episodes: Mapping[str, Sequence[Mapping[str, Any]]] | None = None  # training seed -> episode results
    name: str = ""  # the variant's or policy's directory name (comparison keys)
    load_note: str | None = None  # what loading its training seeds left out


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def rank_columns(table: Table) -> Table:
    """Bold the best and underline the second-best distinct (displayed) value per ranked column.

    Rows with `ranked=False` (reference rows such as the privileged expert) are left out.
    """
    for j, col in enumerate(table.columns):
        if col.better is None:
            continue
        values = sorted(
            {round(float(r.cells[j].value), col.decimals) for r in table.rows
             if r.ranked and _is_number(r.cells[j].value)},
            reverse=col.better == "higher",
        )
        for r in table.rows:
            cell = r.cells[j]
            if not r.ranked or not _is_number(cell.value):
                continue
            shown = round(float(cell.value), col.decimals)
            cell.bold = bool(values) and shown == values[0]
            cell.underline = len(values) > 1 and shown == values[1]
    return table


def _n(seed_block: Mapping[str, Any], subset: str = "full") -> int:
    return int(seed_block.get(subset, {}).get("n", 0) or 0)


def seed_order(seed: str) -> tuple[int, str]:
    """Seeds as numbers sort: shorter first, then by digits ("42" before "12345")."""
    return len(seed), seed


def expected_seeds(entries: Sequence[Entry], split: str) -> list[str]:
    """Every seed any entry evaluated on `split`: the set a complete row must cover."""
    seeds: set[str] = set()
    for e in entries:
        if e.metrics and split in e.metrics:
            seeds.update(e.metrics[split].get("per_seed", {}).keys())
    return sorted(seeds, key=seed_order)


def expected_episodes(entries: Sequence[Entry], split: str) -> int:
    """Episode results a complete seed has on `split`: the most any seed of any entry has.

    Read from metrics.json's `per_seed[seed]["full"]["n"]`. Not the manifest's split size:
    `eval.max_episodes` caps every policy below it on purpose, and study directories hold no
    manifest. The policies of one table are evaluated on the same tasks, so a seed with fewer
    results than the largest count is an interrupted or partial evaluation. (A shortfall that
    every policy shares cannot be seen this way, so the table notes state the count.)
    """
    counts = [_n(v) for e in entries if e.metrics and split in e.metrics
              for v in e.metrics[split].get("per_seed", {}).values()]
    return max(counts, default=0)


@dataclass(frozen=True)
class SplitRef:
    """What a complete row covers on one split: these seeds, each with `episodes` results."""

    seeds: tuple[str, ...]
    episodes: int = 0


def split_ref(entries: Sequence[Entry], split: str, seeds: Sequence[int | str] | None = None) -> SplitRef:
    """The given seeds (else every seed any entry has) and the expected episodes per seed."""
    chosen = [str(x) for x in seeds] if seeds is not None else expected_seeds(entries, split)
    return SplitRef(tuple(chosen), expected_episodes(entries, split))


def _coverage(block: Mapping[str, Any], ref: SplitRef) -> tuple[list[str], str | None]:
    """The seeds to leave out of the mean (evaluated on only part of the split, or not among
    the table's seeds, which its notes name) and a note naming missing, incomplete and extra
    seeds, so none is ever averaged or dropped silently."""
    per_seed = block.get("per_seed", {})
    present = [s for s, v in per_seed.items() if _n(v) > 0]
    lacking = [s for s in ref.seeds if s not in present]
    extra = [s for s in present if s not in ref.seeds]
    partial = [s for s in present if s in ref.seeds and _n(per_seed[s]) < ref.episodes]
    notes = []
    if lacking:
        shown = len(present) - len(extra)
        notes.append(f"{shown} of {len(ref.seeds)} seeds (missing seed {', '.join(lacking)})")
    if partial:
        counts = ", ".join(f"{s} ({_n(per_seed[s])} of {ref.episodes} episodes)" for s in partial)
        notes.append(f"incomplete seed {counts} left out of the mean")
    if extra:
        notes.append(f"also evaluated on seed {', '.join(extra)}, not among the table's seeds: left out")
    return partial + extra, "; ".join(notes) or None


def _reaveraged(block: Mapping[str, Any], drop: Sequence[str]) -> dict[str, Any]:
    """The split's block averaged again without the seeds in `drop` (mean and population std
    of the per-seed values, as metrics.json does)."""
    per_seed = {s: v for s, v in block.get("per_seed", {}).items() if s not in drop}
    return {**over_seeds(per_seed), "per_seed": per_seed}


def _split_state(entry: Entry, split: str, ref: SplitRef) -> tuple[Mapping | None, str | None]:
    """The split's block (incomplete seeds left out) and a note if the entry is missing, lacks
    the split, or some seeds are missing or incomplete."""
    block, note, _ = _split_used(entry, split, ref)
    return block, note


def _split_used(entry: Entry, split: str, ref: SplitRef) -> tuple[Mapping | None, str | None, list[str]]:
    """`_split_state` and the evaluation seeds left out (also left out of the intervals)."""
    if entry.metrics is None:
        return None, "; ".join(filter(None, [entry.load_note, f"missing: {entry.source}"])), []
    if split not in entry.metrics:
        return None, f"no {split} results in {entry.source}", []
    block = entry.metrics[split]
    partial, note = _coverage(block, ref)
    note = "; ".join(filter(None, [entry.load_note, note])) or None
    return (_reaveraged(block, partial) if partial else block), note, partial


def _runs(entry: Entry, drop: Sequence[str] = ()) -> stats.Runs | None:
    """The entry's episode results per training seed, without the evaluation seeds `drop`."""
    if not entry.episodes:
        return None
    return {t: [r for r in rs if str(r["seed"]) not in drop] for t, rs in entry.episodes.items()}


def estimate_of(entry: Entry, splits: Sequence[str], subset: str, metric: str,
                refs: Mapping[str, SplitRef]) -> stats.Estimate | None:
    """The bootstrap estimate of one cell (None without episode results), the incomplete
    evaluation seeds of any split left out as the table's means leave them out."""
    drop = sorted({d for s in splits for d in _split_used(entry, s, refs[s])[2]})
    runs = _runs(entry, drop)
    return stats.estimate(runs, list(splits), subset, metric) if runs else None


def _ci_cell(value: Any, std: float | None, est: stats.Estimate | None) -> Cell:
    return Cell(value, None if est is not None and est.ci is not None else std, ci=est.ci if est else None)


def _train_seeds_text(entries: Sequence[Entry]) -> str:
    """Which training seeds stand behind the rows, e.g. 'training seeds 0, 1, 2 (RecoverFly)'."""
    multi = [(e.label, list(e.episodes)) for e in entries if e.episodes and len(e.episodes) > 1]
    if not multi:
        return "one training seed per row"
    parts = {", ".join(seeds): [] for _, seeds in multi}
    for label, seeds in multi:
        if label not in parts[", ".join(seeds)]:  # a policy in several comparisons is named once
            parts[", ".join(seeds)].append(label)
    rest = "; one for the others" if len(multi) < len({e.label for e in entries}) else ""
    return "; ".join(f"training seeds {k} ({', '.join(v)})" for k, v in parts.items()) + rest


def ci_note(entries: Sequence[Entry]) -> str:
    """What the intervals resampled, for every table that shows them."""
    return (f"[low, high]: 95% CI of the mean; {stats.RESAMPLED}; {_train_seeds_text(entries)}. "
            "Training seeds are not resampled: the intervals are conditional on the seeds trained.")


def _seed_count(block: Mapping[str, Any] | None) -> int:
    """Seeds behind a block's means: a std is shown only when there are several."""
    return sum(_n(v) > 0 for v in block.get("per_seed", {}).values()) if block else 0


def _seeds_text(refs: Sequence[SplitRef]) -> str:
    seeds = {s for r in refs for s in r.seeds}
    return ", ".join(sorted(seeds, key=seed_order)) or "none"


def main_table(split: str, entries: Sequence[Entry], seeds: Sequence[str] | None = None) -> Table:
    """Paper Tables 1-3: policies x Full/Easy/Hard x NE SR OSR SPL, mean ± std over seeds."""
    columns = [Column("method", "Method", align="left")]
    for subset, sub_label in SUBSET_LABELS.items():
        for metric, better in METRIC_BETTER.items():
            columns.append(Column(f"{subset}.{metric}", f"{metric}{ARROWS[better]}", sub_label, better))
    ref = split_ref(entries, split, seeds)
    refs = {split: ref}
    where = "the Validation set" if split == "val" else f"the Test {SPLIT_LABELS[split]} set"
    table = Table(f"main_{split}", f"Comparison on {where}", columns)
    for e in entries:
        block, note = _split_state(e, split, ref)
        cells = [Cell(e.label)]
        multi = _seed_count(block) > 1
        for subset in SUBSET_LABELS:
            for metric in METRIC_BETTER:
                sub = block.get(subset, {}) if block else {}
                est = estimate_of(e, [split], subset, metric, refs) if block else None
                if est is not None:
                    table.estimates[f"{e.name or e.label}/{split}/{subset}/{metric}"] = est.to_json()
                cells.append(_ci_cell(sub.get(metric), sub.get(f"{metric}_std") if multi else None, est))
        table.rows.append(Row(cells, e.rule_before, ranked=not e.reference, note=note))
    table.notes.append(
        "NE in metres, other metrics in %; mean over evaluation seeds "
        f"({_seeds_text([ref])}; {ref.episodes} episodes each), ± population std over them where no "
        "interval could be computed. Bold/underline: best/second-best, reference rows excluded."
    )
    if any(e.episodes for e in entries):
        table.notes.append(ci_note(entries))
    return rank_columns(table)


def full_sr(entry: Entry, split: str, ref: SplitRef) -> tuple[float | None, float | None, str | None]:
    """Full-split SR of one entry on one split: mean, std (None for a single seed) and a note
    when it is missing or incomplete."""
    block, note = _split_state(entry, split, ref)
    full = block.get("full", {}) if block else {}
    return full.get("SR"), (full.get("SR_std") if _seed_count(block) > 1 else None), note


def _row_splits(splits: Sequence[str]) -> list[str]:
    """The SR columns' order: the test splits of `splits`, "avg" over them (only when all three
    are there), then the others (val)."""
    tests = [s for s in TEST_SPLIT_NAMES if s in splits]
    avg = ["avg"] if len(tests) == len(TEST_SPLIT_NAMES) else []
    return tests + avg + [s for s in splits if s not in TEST_SPLIT_NAMES]


def _sr_columns(splits: Sequence[str], group: str = "") -> list[Column]:
    """A column per test split, Avg. over them, then Val when `splits` has it."""
    return [Column(s, "Avg." if s == "avg" else SPLIT_LABELS[s], group, "higher") for s in _row_splits(splits)]


def _sr_row(entry: Entry, refs: Mapping[str, SplitRef], base: list[float | None] | None,
            estimates: dict[str, dict] | None = None):
    """SR cells (mean with its CI, or ± std without episode results) per test split +
    unweighted Avg. over them (None unless every test split is there; its CI resamples each
    split's tasks), then val if `refs` has it, and notes (the order of `_sr_columns`)."""
    values, stds, ests, notes = [], [], [], []
    splits = _row_splits(list(refs))
    for split in splits:
        if split == "avg":
            tests = values[:len(TEST_SPLIT_NAMES)]
            complete = all(v is not None for v in tests)
            values.append(sum(tests) / len(tests) if complete else None)
            stds.append(None)
            ests.append(estimate_of(entry, TEST_SPLIT_NAMES, "full", "SR", refs) if complete else None)
            continue
        value, std, note = full_sr(entry, split, refs[split])
        values.append(value)
        stds.append(std)
        ests.append(estimate_of(entry, [split], "full", "SR", refs) if value is not None else None)
        if note and note not in notes:
            notes.append(note)
    cells = []
    for i, v in enumerate(values):
        delta = None
        if base is not None and v is not None and base[i] is not None:
            delta = round(v, 2) - round(base[i], 2)
        cell = _ci_cell(v, stds[i] if v is not None else None, ests[i])
        cell.delta = delta
        cells.append(cell)
        if estimates is not None and ests[i] is not None:
            estimates[f"{entry.name or entry.label}/{splits[i]}/full/SR"] = ests[i].to_json()
    return values, cells, ("; ".join(notes) or None)


def table_splits(entries: Sequence[Entry]) -> tuple[str, ...]:
    """The test splits, then `val` where any entry was evaluated on it (never in Avg.); a table
    of entries evaluated on val alone (a settings sweep) has no test-split columns."""
    has_val = any(e.metrics and "val" in e.metrics for e in entries)
    has_test = any(e.metrics and any(s in e.metrics for s in TEST_SPLIT_NAMES) for e in entries)
    tests = TEST_SPLIT_NAMES if has_test or not has_val else ()
    return (*tests, "val") if has_val else tests


def _refs_by_split(entries: Sequence[Entry], seeds: Sequence[int | str] | None) -> dict[str, SplitRef]:
    """What every row must cover per split: the given seeds, else all seeds any entry evaluated."""
    return {s: split_ref(entries, s, seeds) for s in table_splits(entries)}


def _sr_seeds_note(refs: Mapping[str, SplitRef]) -> str:
    """The seeds behind every ± and the episodes each seed covers, so a shortfall shared by
    every row (which `expected_episodes` cannot see) is visible too."""
    counts = ", ".join(f"{SPLIT_LABELS[s]} {r.episodes}" for s, r in refs.items())
    return (f"Full-split SR in %: mean over evaluation seeds {_seeds_text(list(refs.values()))} "
            f"(episodes per seed: {counts}); ± population std over them only where no interval could be "
            "computed, none for a single seed.")


def _sr_rows(table: Table, init: Entry | None, entries: Sequence[Entry], refs: dict[str, SplitRef],
             leading: Callable[[Entry | None], list[Cell]] = lambda e: []) -> None:
    """The initial policy's row (unranked, the reference) if given, then one row per entry with
    its change against it; `leading(entry)` gives the cells between label and SR (None: init)."""
    base = None
    if init is not None:
        base, cells, note = _sr_row(init, refs, None, table.estimates)
        table.rows.append(Row([Cell(init.label)] + leading(None) + cells, ranked=False, note=note))
    for i, e in enumerate(entries):
        _, cells, note = _sr_row(e, refs, base, table.estimates)
        table.rows.append(Row([Cell(e.label)] + leading(e) + cells, rule_before=init is not None and i == 0,
                              note=note))
    table.notes.append(_sr_seeds_note(refs))
    if init is not None:
        table.notes.append(f"Parenthesised values: change vs {init.label}; Avg. is the unweighted mean of the "
                           "splits' means.")
    everyone = [e for e in (init, *entries) if e is not None]
    if any(e.episodes for e in everyone):
        table.notes.append(ci_note(everyone))


# The component keys of recoverfly/presets/studies/ablations.yaml (and older spellings) -> Table 4 headers.
COMPONENT_LABELS = {
    "failure_replay": "Failure Replay",
    "replay": "Failure Replay",
    "reference_kl": "KL Regularization",
    "kl": "KL Regularization",
    "two_stage_curriculum": "Two-Stage Curriculum",
    "two_stage": "Two-Stage Curriculum",
    "curriculum": "Two-Stage Curriculum",
}


def component_label(key: str) -> str:
    return COMPONENT_LABELS.get(key, key.replace("_", " ").title())


def ablation_table(init: Entry, variants: Sequence[Entry], components: Sequence[str],
                   seeds: Sequence[str] | None = None) -> Table:
    """Paper Table 4: the initial policy, then each variant with component checks and SR (+change).

    Ranking covers the variants only; the initial policy row is the reference for the changes.
    """
    columns = [Column("id", "ID", align="left")]
    columns += [Column(f"c.{k}", component_label(k), "Framework Components", align="center") for k in components]
    refs = _refs_by_split([init, *variants], seeds)
    columns += _sr_columns(list(refs), "Success Rate (%)")
    table = Table("ablations", "Incremental ablation (full-split SR, %)", columns)

    def checks(v: Entry | None) -> list[Cell]:
        if v is None:
            return [Cell(None) for _ in components]
        return [Cell(bool(v.components[k]) if k in v.components else None) for k in components]

    _sr_rows(table, init, variants, refs, checks)
    return rank_columns(table)


def sampling_table(entries: Sequence[Entry], seeds: Sequence[str] | None = None,
                   init: Entry | None = None) -> Table:
    """Paper Table 5: scene-sampling strategies, full-split SR per split and Avg.

    With `init`, the initial policy heads the table (unranked) and every strategy shows its
    change against it, as in the ablation table."""
    return variants_table("sampling", "Scene-sampling strategies (full-split SR, %)", ("strategy", "Sampling Strategy"),
                          entries, seeds, init)


def sweep_table(entries: Sequence[Entry], seeds: Sequence[str] | None = None, init: Entry | None = None) -> Table:
    """A settings sweep (`recoverfly study --study val_sweep`): one row per setting, full-split
    SR per evaluated split (val, where settings are chosen) and its change against `init`."""
    return variants_table("sweep", "Settings sweep (full-split SR, %)", ("setting", "Setting"), entries, seeds, init)


def variants_table(name: str, title: str, header: tuple[str, str], entries: Sequence[Entry],
                   seeds: Sequence[str] | None = None, init: Entry | None = None) -> Table:
    """Rows of variants (the initial policy first, unranked, where given), full-split SR per split."""
    refs = _refs_by_split([e for e in (init, *entries) if e is not None], seeds)
    table = Table(name, title, [Column(*header, align="left")] + _sr_columns(list(refs)))
    _sr_rows(table, init, entries, refs)
    return rank_columns(table)


def ppo_table(entries: Sequence[Entry], seeds: Sequence[str] | None = None) -> Table:
    """Appendix Table 7: full-split SR per split (rows) for each PPO level (columns); higher bold."""
    columns = [Column("split", "Evaluation Split", align="left")]
    columns += [Column(f"v{i}", e.label, better="higher") for i, e in enumerate(entries)]
    table = Table("ppo", "Full-split SR (%) of sequence- vs token-level PPO", columns)
    refs = _refs_by_split(entries, seeds)
    for split in refs:
        cells = [Cell(SPLIT_LABELS[split])]
        for e in entries:
            value, std, note = full_sr(e, split, refs[split])
            est = estimate_of(e, [split], "full", "SR", refs) if value is not None else None
            if est is not None:
                table.estimates[f"{e.name or e.label}/{split}/full/SR"] = est.to_json()
            cells.append(_ci_cell(value, std, est))
            if note and f"{e.label} — {note}" not in table.notes:
                table.notes.append(f"{e.label} — {note}")
        numbers = [round(float(c.value), 2) for c in cells[1:] if _is_number(c.value)]
        for c in cells[1:]:
            c.bold = _is_number(c.value) and round(float(c.value), 2) == max(numbers)
        table.rows.append(Row(cells))
    table.notes.append(_sr_seeds_note(refs))
    if any(e.episodes for e in entries):
        table.notes.append(ci_note(entries))
    return table


def replay_table(by_split: Mapping[str, Mapping[str, Any] | None], title: str, notes: Sequence[str] = ()) -> Table:
    """Paper Table 6: paired outcome transitions per split and over all splits."""
    columns = [Column("split", "Evaluation Split", align="left")]
    g1, g2 = "Paired Outcome Transitions", "Replay Effect"
    columns += [Column(k, lab, g1, decimals=0) for k, lab in
                (("SS", "S→S"), ("SF", "S→F"), ("FS", "F→S"), ("FF", "F→F"))]
    columns += [
        Column("net", "Net Successes", g2, decimals=0, signed=True),
        Column("recovery_pct", "Recovery (%)", g2),
        Column("regression_pct", "Regression (%)", g2),
        Column("delta_sr_pp", "ΔSR (pp)", g2, signed=True),
    ]
    table = Table("replay", title, columns, notes=list(notes))
    labels = {**{s: SPLIT_LABELS[s] for s in TEST_SPLIT_NAMES}, "all": "All Splits", "val": SPLIT_LABELS["val"]}
    for split, label in labels.items():
        if split not in by_split:
            continue
        stats = by_split[split]
        cells = [Cell(label)] + [Cell(stats.get(c.key) if stats else None) for c in columns[1:]]
        note = None
        if stats and (stats.get("unmatched_baseline") or stats.get("unmatched_new")):
            note = (f"{stats['unmatched_baseline']} baseline and {stats['unmatched_new']} new "
                    "episode results had no counterpart and were left out")
        table.rows.append(Row(cells, rule_before=split == "all", note=note))
    return table


@dataclass(frozen=True)
class Comparison:
    """A difference the paper reads: `new` minus `base` on the same tasks."""

    label: str
    new: Entry
    base: Entry

    @property
    def key(self) -> str:
        return f"{self.new.name or self.new.label}-{self.base.name or self.base.label}"


def comparison_table(name: str, title: str, comparisons: Sequence[Comparison], metrics: Sequence[str] = ("SR",),
                     seeds: Sequence[str] | None = None, with_avg: bool = True,
                     splits: Sequence[str] = TEST_SPLIT_NAMES) -> Table:
    """Paired differences with 95% CIs and paired permutation-test p-values: one row per
    comparison and metric, one column per split (+ Avg. of the splits' differences). Needs the
    episode results of both sides; a cell without them shows "–" and the row says why."""
    entries = [e for c in comparisons for e in (c.new, c.base)]
    refs = _refs_by_split(entries, seeds)
    splits = list(splits)  # the test splits; a sweep on val passes ("val",)
    columns = [Column("comparison", "Comparison", align="left")]
    columns += [Column(s, SPLIT_LABELS[s], signed=True) for s in splits]
    if with_avg:
        columns.append(Column("avg", "Avg.", signed=True))
    table = Table(name, title, columns)
    for c in comparisons:
        for metric in metrics:
            label = c.label if len(metrics) == 1 else f"{c.label}: {metric}"
            cells, notes = [Cell(label)], []
            for key in splits + (["avg"] if with_avg else []):
                group = splits if key == "avg" else [key]
                d, note = _difference(c, group, metric, refs)
                if note and note not in notes:
                    notes.append(note)
                if d is None:
                    cells.append(Cell(None))
                    continue
                table.estimates[f"{c.key}/{key}/full/{metric}"] = {**d.to_json(), "label": label}
                cells.append(Cell(d.mean, ci=d.ci, p=d.p_value))
            table.rows.append(Row(cells, ranked=False, note="; ".join(notes) or None))
    table.notes.append(
        f"Paired difference (new − baseline) of full-split means, on the tasks both played; [low, high]: "
        f"95% CI, {stats.RESAMPLED}; p: two-sided paired permutation test over tasks (scipy.stats."
        f"permutation_test, permutation_type='samples': the two policies swapped within a task, "
        f"{stats.RESAMPLES} resamples). {_train_seeds_text(entries)}; training seeds are not resampled. "
        "95% per comparison, not corrected for multiple comparisons. NE in metres (lower is better), "
        "other metrics in percentage points.")
    return table


def _difference(c: Comparison, splits: Sequence[str], metric: str, refs: Mapping[str, SplitRef]):
    """The paired difference of one comparison over `splits`, or None and why."""
    if not c.new.episodes or not c.base.episodes:
        missing = [e.label for e in (c.new, c.base) if not e.episodes]
        return None, f"no episode results for {', '.join(missing)}"
    drops = []
    for e in (c.new, c.base):
        drops.append(sorted({d for s in splits for d in _split_used(e, s, refs[s])[2]}))
        if any(_split_used(e, s, refs[s])[0] is None for s in splits):
            return None, f"{e.label}: no results on {', '.join(splits)}"
    d = stats.difference(_runs(c.new, drops[0]), _runs(c.base, drops[1]), list(splits), "full", metric)
    return d, (None if d is not None else f"no common tasks on {', '.join(splits)}")
