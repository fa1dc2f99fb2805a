"""Rendering in each format: numbers, std, changes, bold/underline placement, notes."""

import csv
import io

import pytest
from rich.console import Console

from recoverfly.eval.transitions import transitions_from_counts
from recoverfly.report.render import (
    delta_text, format_number, latex_escape, terminal_parts, to_csv, to_latex, to_markdown, to_rich, write_table,
)
from recoverfly.report.tables import Entry, ablation_table, main_table, replay_table


@pytest.fixture
def table(helpers):
    sm = helpers.split_metrics
    entries = [
        Entry("Expert (privileged)", {"seen": sm((10.0, 95.0, 95.0, 80.0), std=0.1)}, reference=True),
        Entry("BC init", {"seen": sm((65.88, 47.96, 57.69, 38.54), std=0.5)}, rule_before=True),
        Entry("RecoverFly", {"seen": sm((54.96, 56.33, 65.40, 45.98), std=1.19)}),
        Entry("Fixed Action", None, source="runs/x/eval/fixed/metrics.json"),
    ]
    return main_table("seen", entries)


def md_row(text, label):
    return next(line for line in text.splitlines() if line.startswith(f"| {label} |"))


def test_markdown(table):
    md = to_markdown(table)
    assert "| Method | Full NE↓ | Full SR↑ |" in md
    final = md_row(md, "RecoverFly").split(" | ")
    assert final[1] == "**54.96** ± 1.19"          # NE: lower is better
    assert final[2] == "**56.33** ± 1.19"
    init = md_row(md, "BC init").split(" | ")
    assert init[1] == "<u>65.88</u> ± 0.50"
    expert = md_row(md, "Expert (privileged)")
    assert "**" not in expert and "<u>" not in expert and "10.00 ± 0.10" in expert
    assert md_row(md, "Fixed Action").count("–") == 12
    assert "- Fixed Action — missing: runs/x/eval/fixed/metrics.json" in md


def test_latex(table):
    tex = to_latex(table)
    assert r"\toprule" in tex and r"\midrule" in tex and r"\bottomrule" in tex
    assert r"\multicolumn{4}{c}{Full}" in tex and r"\cmidrule(lr){2-5}" in tex and r"\cmidrule(lr){10-13}" in tex
    assert r"NE$\downarrow$ & SR$\uparrow$" in tex
    line = next(l for l in tex.splitlines() if l.startswith("RecoverFly"))
    assert line.startswith(r"RecoverFly & \textbf{54.96} $\pm$ 1.19 & \textbf{56.33} $\pm$ 1.19")
    init = next(l for l in tex.splitlines() if l.startswith("BC init"))
    assert r"\underline{65.88} $\pm$ 0.50" in init
    expert = next(l for l in tex.splitlines() if l.startswith("Expert"))
    assert r"\textbf" not in expert and r"\underline" not in expert
    # a rule separates the reference row from the rest
    lines = tex.splitlines()
    assert lines[lines.index(init) - 1] == r"\midrule"
    assert "Fixed Action --- missing: runs/x/eval/fixed/metrics.json" in tex
    body = [l for l in lines if l.endswith(r"\\") and "multicolumn" not in l]
    assert len(body) == 5 and all(l.count("&") == 12 for l in body)   # header + 4 rows


def test_csv(table):
    rows = list(csv.reader(io.StringIO(to_csv(table))))
    header = rows[0]
    assert header[:5] == ["Method", "Full NE", "Full NE std", "Full SR", "Full SR std"]
    assert header[-1] == "note"
    final = dict(zip(header, rows[3]))
    assert float(final["Full NE"]) == 54.96 and float(final["Full NE std"]) == 1.19
    assert final["note"] == ""
    fixed = dict(zip(header, rows[4]))
    assert fixed["Full SR"] == "" and fixed["note"] == "missing: runs/x/eval/fixed/metrics.json"


def test_rich_styles(table):
    [rt] = terminal_parts(table, 260)       # wide enough: one table
    ne_cells = list(rt.columns[1]._cells)
    assert str(ne_cells[2]) == "54.96\n± 1.19"          # std below the mean, as in the paper
    assert ne_cells[2].spans == [] and ne_cells[2].style == "bold"
    assert ne_cells[1].style == "underline" and ne_cells[0].style == ""
    console = Console(record=True, width=260, color_system=None)
    console.print(to_rich(table))
    text = console.export_text()
    assert "RecoverFly" in text and "54.96" in text and "± 1.19" in text and "missing: runs/x/eval/fixed" in text


def test_changes_in_each_format(helpers):
    init = Entry("BC init", helpers.sr_metrics({"seen": 47.96, "unseen-map": 37.58, "unseen-object": 56.60}))
    v = Entry("ID 1", helpers.sr_metrics({"seen": 48.17, "unseen-map": 42.90, "unseen-object": 56.44}),
              components={"failure_replay": False})
    v2 = Entry("ID 2", helpers.sr_metrics({"seen": 56.21, "unseen-map": 31.21, "unseen-object": 59.78}),
               components={"failure_replay": True})
    t = ablation_table(init, [v, v2], ["failure_replay"])
    md = to_markdown(t)
    row1 = md_row(md, "ID 1").split(" | ")
    assert row1[1] == "×"
    assert row1[2] == "<u>48.17</u> ± 0.00 (+0.21 ↑)"
    assert row1[3] == "**42.90** ± 0.00 (+5.32 ↑)"
    assert row1[4] == "<u>56.44</u> ± 0.00 (-0.16 ↓)"
    assert md_row(md, "ID 2").split(" | ")[2] == "**56.21** ± 0.00 (+8.25 ↑)"
    tex = to_latex(t)
    assert r"\underline{48.17} $\pm$ 0.00\,$(+0.21\,\uparrow)$" in tex
    assert r"\underline{56.44} $\pm$ 0.00\,$(-0.16\,\downarrow)$" in tex
    assert r"$\times$" in tex and r"$\checkmark$" in tex
    rows = list(csv.reader(io.StringIO(to_csv(t))))
    assert "Success Rate (%) Seen change" in rows[0] and "Success Rate (%) Seen std" in rows[0]
    rec = dict(zip(rows[0], rows[2]))
    assert float(rec["Success Rate (%) Seen"]) == 48.17
    assert float(rec["Success Rate (%) Seen change"]) == pytest.approx(0.21)
    assert rec["Framework Components Failure Replay"] == "false"


def test_replay_formats():
    t = replay_table({"seen": transitions_from_counts(493, 190, 304, 431),
                      "unseen-map": transitions_from_counts(185, 226, 114, 433)}, "ID 1 → ID 2")
    md = to_markdown(t)
    assert md_row(md, "Seen") == "| Seen | 493 | 190 | 304 | 431 | +114 | 41.36 | 27.82 | +8.04 |"
    assert md_row(md, "Unseen Map") == "| Unseen Map | 185 | 226 | 114 | 433 | -112 | 20.84 | 54.99 | -11.69 |"
    assert r"S$\rightarrow$S" in to_latex(t) and r"$\Delta$SR (pp)" in to_latex(t)


def test_helpers_and_files(tmp_path, table):
    assert format_number(-0.001, 2, signed=True) == "+0.00"
    assert format_number(3, 0, signed=True) == "+3"
    assert latex_escape("a_b & 50%") == r"a\_b \& 50\%"
    paths = write_table(table, tmp_path / "out", ["md", "tex", "csv"])
    assert [p.name for p in paths] == ["main_seen.md", "main_seen.tex", "main_seen.csv"]
    assert all(p.stat().st_size > 0 for p in paths)
    assert not list((tmp_path / "out").glob("*.tmp"))


@pytest.fixture
def wide_tables(helpers):
    """Tables 1 and 4 with the widest real values: 100.00, 202.30 ± 11.79, long labels, changes."""
    sm = helpers.split_metrics
    main = main_table("seen", [
        Entry("Expert (privileged)", {"seen": sm((0.32, 100.0, 100.0, 86.56), std=0.01)}, reference=True),
        Entry("Random Action", {"seen": sm((202.3, 0.0, 0.0, 0.0), std=11.79)}, rule_before=True),
        Entry("BC init (AerialVLA analogue)", {"seen": sm((129.47, 37.56, 38.5, 20.36), std=10.32)}),
        Entry("RecoverFly", {"seen": sm((108.54, 43.66, 47.42, 26.44), std=7.54)}, rule_before=True),
    ])
    init = Entry("BC init (AerialVLA analogue)", helpers.sr_metrics(dict(zip(helpers.SPLITS, (37.56, 29.17, 35.42)))))
    comps = {"failure_replay": True, "kl": True, "two_stage": True}
    abl = ablation_table(init, [Entry("ID 4: + two-stage curriculum (RecoverFly)",
                                      helpers.sr_metrics(dict(zip(helpers.SPLITS, (43.66, 35.42, 40.62)))),
                                      components=comps)], list(comps))
    return main, abl


def shown_numbers(table):
    """Every number of the table as displayed: value, '± std' and '(change)'."""
    out = []
    for row in table.rows:
        for cell, c in zip(row.cells[1:], table.columns[1:]):
            if isinstance(cell.value, (int, float)) and not isinstance(cell.value, bool):
                out.append(format_number(cell.value, c.decimals, c.signed))
            if cell.std is not None:
                out.append(f"± {format_number(cell.std, c.decimals)}")
            if cell.delta is not None:
                out.append(delta_text(cell.delta, c.decimals))
    return out


@pytest.mark.parametrize("width", [80, 120])
def test_terminal_rendering_fits_and_never_cuts_a_number(wide_tables, width):
    for table in wide_tables:
        console = Console(record=True, width=width, color_system=None)
        console.print(to_rich(table))
        text = console.export_text()
        assert "…" not in text
        assert all(len(line) <= width for line in text.splitlines())
        for number in shown_numbers(table):
            assert number in text, number
        assert "100.00" in text or table.name == "ablations"
        assert "ID 4: + two-stage" in text or table.name == "main_seen"


def test_terminal_parts_split_by_group(wide_tables):
    main, abl = wide_tables
    parts = terminal_parts(main, 80)
    assert [p.title for p in parts] == [f"Comparison on the Test Seen set — {g} ({i}/3)"
                                       for i, g in enumerate(("Full", "Easy", "Hard"), start=1)]
    assert all(p.columns[0].header == "Method" for p in parts)
    assert parts[-1].caption and not parts[0].caption               # notes once, after the last part
    assert len(terminal_parts(main, 200)) == 1
    assert [p.title for p in terminal_parts(abl, 80)][0].startswith("Incremental ablation")
