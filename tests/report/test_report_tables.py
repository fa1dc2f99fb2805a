"""Table builders: values, ranking (NE lower is better, reference rows excluded), notes."""

import pytest

from recoverfly.eval.transitions import transitions_from_counts
from recoverfly.report.tables import (
    Entry, ablation_table, main_table, ppo_table, replay_table, sampling_table,
)


def col(table, key):
    return [c.key for c in table.columns].index(key)


def marks(table, key):
    """Per row: 'B' bold, 'U' underline, '' neither."""
    j = col(table, key)
    return ["B" if r.cells[j].bold else "U" if r.cells[j].underline else "" for r in table.rows]


@pytest.fixture
def main_entries(helpers):
    sm = helpers.split_metrics
    return [
        Entry("Expert (privileged)", {"seen": sm((10.0, 95.0, 95.0, 80.0))}, reference=True),
        Entry("Random Action", {"seen": sm((222.2, 0.14, 0.21, 0.07))}, rule_before=True),
        Entry("BC init", {"seen": sm((65.88, 47.96, 57.69, 38.54), std=0.5)}),
        Entry("RecoverFly", {"seen": sm((54.96, 56.33, 65.40, 45.98), std=1.19)}, rule_before=True),
    ]


def test_main_table_ranking_excludes_expert_and_ne_lower_is_better(main_entries):
    t = main_table("seen", main_entries)
    assert t.name == "main_seen" and len(t.columns) == 13
    assert [c.group for c in t.columns[1:5]] == ["Full"] * 4
    assert [c.label for c in t.columns[1:5]] == ["NE↓", "SR↑", "OSR↑", "SPL↑"]
    # expert has the lowest NE and highest SR but is reference-only: never marked
    assert marks(t, "full.NE") == ["", "", "U", "B"]
    assert marks(t, "full.SR") == ["", "", "U", "B"]
    assert marks(t, "hard.SPL") == ["", "", "U", "B"]
    final = t.rows[3]
    assert final.cells[col(t, "full.NE")].value == 54.96
    assert final.cells[col(t, "full.NE")].std == 1.19
    assert [r.rule_before for r in t.rows] == [False, True, False, True]
    assert t.all_notes()[-1].startswith("NE in metres")


def test_main_table_names_missing_split_and_seeds(helpers, main_entries):
    entries = main_entries + [
        Entry("Fixed Action", None, source="runs/x/eval/fixed/metrics.json"),
        Entry("Other", {"unseen-map": helpers.split_metrics((1, 2, 3, 4))}, source="runs/x/eval/other/metrics.json"),
        Entry("Partial", {"seen": helpers.split_metrics((1.0, 99.0, 99.0, 99.0), seeds=("1", "42"))}),
    ]
    t = main_table("seen", entries)
    notes = t.all_notes()
    assert "Fixed Action — missing: runs/x/eval/fixed/metrics.json" in notes
    assert "Other — no seen results in runs/x/eval/other/metrics.json" in notes
    assert "Partial — 2 of 3 seeds (missing seed 12345)" in notes
    fixed = t.rows[4]
    assert all(c.value is None and not c.bold for c in fixed.cells[1:])


def test_ties_share_bold(helpers):
    sm = helpers.split_metrics
    t = main_table("seen", [Entry("a", {"seen": sm((5.0, 10.0, 1.0, 1.0))}),
                            Entry("b", {"seen": sm((5.001, 10.0, 2.0, 1.0))}),
                            Entry("c", {"seen": sm((6.0, 9.0, 3.0, 1.0))})])
    assert marks(t, "full.NE") == ["B", "B", "U"]    # 5.00 == 5.00 as displayed
    assert marks(t, "full.SR") == ["B", "B", "U"]
    assert marks(t, "full.SPL") == ["B", "B", "B"]   # one distinct value: no second-best


PAPER_T4 = {
    "init": (47.96, 37.58, 56.60),
    "1": (48.17, 42.90, 56.44),
    "2": (56.21, 31.21, 59.78),
    "3": (55.01, 37.47, 62.32),
    "4": (56.28, 44.89, 60.41),
}
COMPONENTS = {"1": (False, False, False), "2": (True, False, False), "3": (True, True, False),
              "4": (True, True, True)}
KEYS = ("failure_replay", "reference_kl", "two_stage_curriculum")


def _sr(helpers, values):
    return helpers.sr_metrics(dict(zip(helpers.SPLITS, values)))


def test_ablation_table_reproduces_paper_table4(helpers):
    init = Entry("BC init", _sr(helpers, PAPER_T4["init"]))
    variants = [Entry(f"ID {i}", _sr(helpers, PAPER_T4[i]), components=dict(zip(KEYS, COMPONENTS[i])))
                for i in "1234"]
    t = ablation_table(init, variants, list(KEYS))
    assert [c.label for c in t.columns[1:4]] == ["Failure Replay", "KL Regularization", "Two-Stage Curriculum"]
    avg = [round(r.cells[col(t, "avg")].value, 2) for r in t.rows]
    assert avg == [47.38, 49.17, 49.07, 51.60, 53.86]
    deltas = [round(r.cells[col(t, "avg")].delta, 2) for r in t.rows[1:]]
    assert deltas == [1.79, 1.69, 4.22, 6.48]
    assert round(t.rows[1].cells[col(t, "seen")].delta, 2) == 0.21
    assert round(t.rows[1].cells[col(t, "unseen-object")].delta, 2) == -0.16
    # the paper's bold / underline placement (initial row not ranked)
    assert marks(t, "seen") == ["", "", "U", "", "B"]
    assert marks(t, "unseen-map") == ["", "U", "", "", "B"]
    assert marks(t, "unseen-object") == ["", "", "", "B", "U"]
    assert marks(t, "avg") == ["", "", "", "U", "B"]
    assert [c.value for c in t.rows[3].cells[1:4]] == [True, True, False]
    assert t.rows[0].cells[1].value is None and t.rows[1].rule_before


def test_ablation_missing_variant_is_named_and_has_no_average(helpers):
    init = Entry("BC init", _sr(helpers, PAPER_T4["init"]))
    partial = {"seen": helpers.split_metrics((1, 60.0, 1, 1)), "unseen-map": helpers.split_metrics((1, 40.0, 1, 1))}
    variants = [Entry("ID 1", _sr(helpers, PAPER_T4["1"]), components={"failure_replay": False}),
                Entry("ID 2", partial, source="s/id2/eval/final/metrics.json"),
                Entry("ID 3", None, source="s/id3/eval/final/metrics.json")]
    t = ablation_table(init, variants, ["failure_replay"])
    assert "ID 3 — missing: s/id3/eval/final/metrics.json" in t.all_notes()
    assert "ID 2 — no unseen-object results in s/id2/eval/final/metrics.json" in t.all_notes()
    assert t.rows[2].cells[col(t, "avg")].value is None          # never averaged over 2 splits
    assert t.rows[2].cells[col(t, "seen")].bold                 # 60.0 still ranked where present
    assert t.rows[2].cells[1].value is None                     # component not stated


def test_sampling_table_paper_table5(helpers):
    rows = {"Uniform Sampling": (50.71, 41.23, 52.31), "Original Distribution": (56.13, 40.92, 59.14),
            "Two-Stage Curriculum": (56.28, 44.89, 60.41)}
    t = sampling_table([Entry(k, _sr(helpers, v)) for k, v in rows.items()])
    assert [round(r.cells[col(t, "avg")].value, 2) for r in t.rows] == [48.08, 52.06, 53.86]
    assert marks(t, "seen") == ["", "U", "B"]
    assert marks(t, "unseen-map") == ["U", "", "B"]
    assert marks(t, "avg") == ["", "U", "B"]
    # With the initial policy: an unranked first row, and every strategy's change against it.
    t = sampling_table([Entry(k, _sr(helpers, v)) for k, v in rows.items()],
                       init=Entry("BC init", _sr(helpers, (50.0, 40.0, 60.0))))
    assert [r.cells[0].value for r in t.rows][0] == "BC init" and not t.rows[0].ranked
    assert [r.cells[col(t, "seen")].delta for r in t.rows] == [None, pytest.approx(0.71), pytest.approx(6.13),
                                                               pytest.approx(6.28)]
    assert marks(t, "seen") == ["", "", "U", "B"] and "change vs BC init" in t.notes[0]


def test_ppo_table_bolds_higher_per_row(helpers):
    seq = Entry("Sequence-Level PPO", _sr(helpers, (41.96, 37.79, 48.81)))
    tok = Entry("Token-Level PPO", _sr(helpers, (48.17, 42.90, 56.44)))
    t = ppo_table([seq, tok])
    assert [r.label for r in t.rows] == ["Seen", "Unseen Map", "Unseen Object"]
    assert [(r.cells[1].bold, r.cells[2].bold) for r in t.rows] == [(False, True)] * 3
    assert not any(c.underline for r in t.rows for c in r.cells)
    t2 = ppo_table([seq, Entry("Token-Level PPO", None, source="p/tok/eval/final/metrics.json")])
    assert "Token-Level PPO — missing: p/tok/eval/final/metrics.json" in t2.all_notes()
    assert t2.rows[0].cells[1].bold and t2.rows[0].cells[2].value is None


def test_replay_table_rows():
    by_split = {"seen": transitions_from_counts(493, 190, 304, 431),
                "all": {**transitions_from_counts(946, 503, 526, 1030), "unmatched_baseline": 2, "unmatched_new": 0}}
    t = replay_table(by_split, "ID 1 → ID 2")
    assert [r.label for r in t.rows] == ["Seen", "All Splits"]
    assert t.rows[0].cells[col(t, "net")].value == 114
    assert t.rows[1].rule_before
    assert "All Splits — 2 baseline and 0 new episode results had no counterpart and were left out" in t.all_notes()
