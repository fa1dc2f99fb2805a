"""The claims table: each of the paper's qualitative claims, reproduced or not, by the CIs.

A claim is one or more paired differences with the sign the paper reports. Verdicts, by the
95% intervals only (never from two overlapping intervals):
- reproduced: every part's interval excludes 0 on the paper's side;
- contradicted: some part's interval excludes 0 on the other side;
- not resolved at this power: otherwise (an interval covers 0);
- not measured: a part's study or episode results are missing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from recoverfly.eval import stats
from recoverfly.eval.metrics import TEST_SPLIT_NAMES
from recoverfly.report.log_fields import log_value
from recoverfly.report.render import format_number, p_text
from recoverfly.report.tables import Cell, Column, Row, Table

REPRODUCED, CONTRADICTED, UNRESOLVED, NOT_MEASURED = (
    "reproduced", "contradicted", "not resolved at this power", "not measured")
BUDGET_RANGE = (25.0, 35.0)  # "about 30%" of the training set, fresh tasks and replays
DOMINANT_SHARE = 50.0  # "collisions dominate": more than half of the failures


@dataclass(frozen=True)
class Part:
    """One difference of a claim: `table`'s estimate `key`, expected sign (+1 / -1)."""

    table: str
    key: str
    sign: int
    label: str


@dataclass(frozen=True)
class Claim:
    text: str
    paper: str
    parts: tuple[Part, ...]


CLAIMS: tuple[Claim, ...] = (
    Claim("Token-level PPO beats sequence-level PPO", "token − sequence: +6.21 / +5.11 / +7.63 pp (Avg. +6.32)",
          (Part("ppo_differences", "token-sequence/avg/full/SR", +1, "token − sequence, Avg."),)),
    Claim("Failure replay alone redistributes success across splits",
          "ID 2 − ID 1: +8.04 Seen, −11.69 Unseen Map, +3.34 Unseen Object (Avg. −0.10)",
          (Part("ablations_differences", "id2-id1/seen/full/SR", +1, "ID 2 − ID 1, Seen"),
           Part("ablations_differences", "id2-id1/unseen-map/full/SR", -1, "ID 2 − ID 1, Unseen Map"))),
    Claim("The reference KL helps on unseen maps", "ID 3 − ID 2: +6.26 pp Unseen Map",
          (Part("ablations_differences", "id3-id2/unseen-map/full/SR", +1, "ID 3 − ID 2, Unseen Map"),)),
    Claim("The two-stage curriculum beats uniform sampling and the original distribution",
          "Avg. SR 53.86 vs 48.08 (+5.78) and 52.06 (+1.80)",
          (Part("sampling_differences", "curriculum-uniform/avg/full/SR", +1, "curriculum − uniform, Avg."),
           Part("sampling_differences", "curriculum-original/avg/full/SR", +1, "curriculum − original, Avg."))),
)


def verdict(signs: Sequence[int | None], expected: Sequence[int]) -> str:
    """The rule of the module docstring; a None sign is a missing part."""
    if any(s is None for s in signs):
        return NOT_MEASURED
    if any(s == -e for s, e in zip(signs, expected)):
        return CONTRADICTED
    return REPRODUCED if all(s == e for s, e in zip(signs, expected)) else UNRESOLVED


def _interval_text(est: Mapping[str, Any], unit: str = "pp") -> str:
    lo, hi = est.get("low"), est.get("high")
    ci = f" [{format_number(lo, 2, True)}, {format_number(hi, 2, True)}]" if lo is not None else ""
    p = f" p {p_text(est['p_value'])}" if est.get("p_value") is not None else ""
    return f"{format_number(est['mean'], 2, True)}{ci} {unit}{p}"


def _sign(est: Mapping[str, Any] | None, offset: float = 0.0) -> int | None:
    if est is None:
        return None
    return stats.Estimate(est["mean"] - offset, None if est.get("low") is None else est["low"] - offset,
                          None if est.get("high") is None else est["high"] - offset, 0).excludes_zero()


def budget_share(stage_logs: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]]) -> float | None:
    """Tasks played over both stages (fresh and replayed) as % of the training set: the last
    update's `budget_share` of each stage, summed; the mean over training seeds."""
    totals = []
    for logs in stage_logs.values():
        shares = [log_value(max(stage, key=lambda r: log_value(r, "update") or 0), "budget_share") for stage in logs if stage]
        if shares and all(s is not None for s in shares):
            totals.append(100.0 * sum(shares))
    return sum(totals) / len(totals) if totals else None


def claims_table(evidence: Mapping[str, Any]) -> Table:
    """The claims table from the sections' evidence: comparison tables' estimates by table
    name, `init_episodes` (the initial policy's runs) and `stage_logs` (the final policy's)."""
    table = Table("claims", "The paper's claims at this benchmark's power",
                  [Column("claim", "Claim", align="left"), Column("paper", "Paper", align="left"),
                   Column("measured", "Measured (95% CI)", align="left"), Column("verdict", "Verdict", align="left")])
    for claim in CLAIMS:
        ests = [evidence.get(p.table, {}).get(p.key) for p in claim.parts]
        measured = "; ".join(f"{p.label}: {_interval_text(e) if e else '– (missing)'}" for p, e in zip(claim.parts, ests))
        result = verdict([_sign(e) for e in ests], [p.sign for p in claim.parts])
        table.rows.append(Row([Cell(claim.text), Cell(claim.paper), Cell(measured), Cell(result)], ranked=False))
    share = budget_share(evidence.get("stage_logs") or {})
    inside = share is not None and BUDGET_RANGE[0] <= share <= BUDGET_RANGE[1]
    table.rows.append(Row([Cell("About 30% of the training set is played (fresh + replays)"),
                           Cell("25% fresh, about 30% with replays"),
                           Cell("–" if share is None else f"{share:.1f}% (set by the budget, not a random quantity)"),
                           Cell(NOT_MEASURED if share is None else REPRODUCED if inside else CONTRADICTED)], ranked=False))
    init_runs = evidence.get("init_episodes") or {}
    results = [r for rs in init_runs.values() for r in rs]
    coll = stats.failure_share(results, "collision", TEST_SPLIT_NAMES) if results else None
    est = coll.to_json() if coll else None
    table.rows.append(Row([Cell("Collisions dominate the failures"), Cell("Figure 6: collision the main failure type"),
                           Cell("–" if est is None else "collision share of the initial policy's failed test "
                                f"episodes: {_interval_text(est, '%')}"),
                           Cell(verdict([_sign(est, DOMINANT_SHARE)], [+1]))], ranked=False))
    if est is not None:
        table.estimates["collision_share"] = est
    if share is not None:
        table.estimates["budget_share"] = {"mean": share}
    table.notes.append(
        "Verdict from the 95% CIs only: reproduced when every part's interval excludes 0 on the paper's side, "
        "contradicted when one excludes 0 on the other side, not resolved at this power when an interval covers 0 "
        f"(the collision share against {DOMINANT_SHARE:.0f}%; the budget against {BUDGET_RANGE[0]:.0f}-"
        f"{BUDGET_RANGE[1]:.0f}%). Intervals resample test tasks with the training seeds held fixed (see the "
        "comparison tables); 95% per part, not corrected for multiple comparisons.")
    return table
