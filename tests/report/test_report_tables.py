"""Table builders: values, ranking (NE lower is better, reference rows excluded), notes."""

import re
from pathlib import Path

import pytest
import yaml

from recoverfly.config import PRESETS_DIR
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
    assert marks(t, "seen") == ["", "", "U", "B"] and "change vs BC init" in t.notes[1]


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


# -- incomplete seeds -----------------------------------------------------------------------
def per_seed_metrics(helpers, srs, ns, block_sr):
    """One split whose seeds have full-split SR `srs[seed]` over `ns[seed]` episodes, while the
    aggregated block (as metrics.json would hold it) says `block_sr`."""
    m = helpers.split_metrics((50.0, block_sr, block_sr, block_sr))
    for seed in m["per_seed"]:
        for sub in ("full", "easy", "hard"):
            m["per_seed"][seed][sub].update(SR=srs[seed], n=ns[seed])
    return m


def test_incomplete_seed_is_named_and_left_out_of_the_mean(helpers):
    full = per_seed_metrics(helpers, {"1": 60.0, "42": 40.0, "12345": 50.0}, {"1": 71, "42": 71, "12345": 71}, 50.0)
    part = per_seed_metrics(helpers, {"1": 60.0, "42": 0.0, "12345": 60.0}, {"1": 71, "42": 10, "12345": 71}, 40.0)
    t = main_table("seen", [Entry("A", {"seen": full}), Entry("B", {"seen": part})])
    b = t.rows[1].cells[col(t, "full.SR")]
    assert (b.value, b.std) == (60.0, 0.0)           # seeds 1 and 12345 only, not the block's 40.0
    assert b.bold                                    # and ranked on that mean
    assert "B — incomplete seed 42 (10 of 71 episodes) left out of the mean" in t.all_notes()
    assert not any(n.startswith("A —") for n in t.all_notes())
    a = t.rows[0].cells[col(t, "full.SR")]
    assert a.value == 50.0 and a.std == 0.0          # complete: metrics.json's own mean and std


def test_incomplete_seeds_in_sr_tables(helpers):
    def sr(values, ns, block_sr=99.0):
        return {s: per_seed_metrics(helpers, dict(zip(helpers.SEEDS, values)), dict(zip(helpers.SEEDS, ns)), block_sr)
                for s in helpers.SPLITS}

    init = Entry("BC init", sr((30.0, 30.0, 30.0), (71, 71, 71), block_sr=30.0))
    partial = Entry("ID 1", sr((40.0, 50.0, 90.0), (71, 71, 7)))
    all_partial = Entry("ID 2", sr((90.0, 90.0, 90.0), (7, 7, 7)))
    t = ablation_table(init, [partial, all_partial], [])
    row = t.rows[1].cells[col(t, "seen")]
    assert row.value == 45.0 and row.std == 5.0 and row.delta == 15.0
    assert "ID 1 — incomplete seed 12345 (7 of 71 episodes) left out of the mean" in t.all_notes()
    assert all(c.value is None for c in t.rows[2].cells[1:])     # nothing complete: nothing averaged
    assert "incomplete seed 1 (7 of 71 episodes), 42 (7 of 71 episodes), 12345 (7 of 71 episodes)" in \
        " ".join(t.all_notes())
    p = ppo_table([init, partial])
    assert p.rows[0].cells[2].value == 45.0 and "ID 1 — incomplete seed 12345" in " ".join(p.notes)


def test_seeds_outside_the_tables_seeds_are_left_out_and_named(helpers):
    """The note names the seeds a table is about (the config's); a policy also evaluated on
    other seeds (a val sweep's three) is averaged over the named ones only."""
    m = per_seed_metrics(helpers, {"1": 60.0, "42": 0.0, "12345": 30.0}, {"1": 71, "42": 71, "12345": 71}, 30.0)
    t = main_table("seen", [Entry("A", {"seen": m})], seeds=["1"])
    a = t.rows[0].cells[col(t, "full.SR")]
    assert a.value == 60.0                            # seed 1 alone, not the block's 30.0
    assert "A — also evaluated on seed 42, 12345, not among the table's seeds: left out" in t.all_notes()
    assert not any("missing" in n for n in t.all_notes())


# -- Table 4 headers from the preset's real component keys ----------------------------------------
PAPER = Path("/work/shared/reference/recoverfly-paper.tex")
PAPER_T4_COMPONENTS = ["Failure Replay", "KL Regularization", "Two-Stage Curriculum"]


def paper_t4_components(tex: str) -> list[str]:
    """The component headers (\\shortstack{A\\\\B}) of the table labelled tab:component_ablation."""
    end = tex.index(r"\label{tab:component_ablation}")
    table = tex[tex.rindex(r"\begin{table", 0, end):end]
    return [" ".join(s.split(r"\\")) for s in re.findall(r"\\shortstack\{(.*?)\}", table)][:3]


def test_ablation_headers_from_preset_match_paper(helpers):
    spec = yaml.safe_load((PRESETS_DIR / "studies" / "ablations.yaml").read_text())
    keys = list(spec["variants"][0]["components"])
    assert all(list(v["components"]) == keys for v in spec["variants"])
    variants = [Entry(v["label"], _sr(helpers, PAPER_T4["4"]), components=v["components"]) for v in spec["variants"]]
    t = ablation_table(Entry("BC init", _sr(helpers, PAPER_T4["init"])), variants, keys)
    assert [c.label for c in t.columns[1:1 + len(keys)]] == PAPER_T4_COMPONENTS
    assert all(c.group == "Framework Components" for c in t.columns[1:1 + len(keys)])
    if PAPER.is_file():   # the paper itself, where this checkout has it
        assert paper_t4_components(PAPER.read_text()) == PAPER_T4_COMPONENTS


def test_study_tables_show_std_and_seeds(helpers):
    def with_std(values, std):
        return {s: helpers.split_metrics((50.0, v, v, v), std=std) for s, v in zip(helpers.SPLITS, values)}

    init = Entry("BC init", with_std((47.96, 37.58, 56.60), 1.5))
    v = Entry("ID 1", with_std((48.17, 42.90, 56.44), 2.25))
    t = ablation_table(init, [v], [])
    cell = t.rows[1].cells[col(t, "seen")]
    assert (cell.value, cell.std, round(cell.delta, 2)) == (48.17, 2.25, 0.21)
    assert t.rows[0].cells[col(t, "seen")].std == 1.5
    assert t.rows[1].cells[col(t, "avg")].std is None
    assert "Full-split SR in %: mean over evaluation seeds 1, 42, 12345" in t.notes[0]
    assert "± population std over them only where no interval" in t.notes[0]
    s = sampling_table([v], init=init)
    assert s.rows[1].cells[col(s, "unseen-map")].std == 2.25 and "seeds 1, 42, 12345" in s.notes[0]
    p = ppo_table([init, v])
    assert p.rows[0].cells[2].std == 2.25 and "seeds 1, 42, 12345" in p.notes[-1]
    one = ppo_table([Entry("one seed", helpers.sr_metrics(dict(zip(helpers.SPLITS, (1.0, 2.0, 3.0))), seeds=("1",)))])
    assert one.rows[0].cells[1].std is None          # a single seed: no ± shown


def test_training_seed_note_names_each_policy_once():
    from recoverfly.report.tables import _train_seeds_text

    runs = {"0": [], "1": []}
    a, b = Entry("ID 1", None, episodes=runs), Entry("ID 2", None, episodes=runs)
    assert _train_seeds_text([a, b, b, a]) == "training seeds 0, 1 (ID 1, ID 2)"
