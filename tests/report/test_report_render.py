"""Rendering in each format: numbers, std, changes, bold/underline placement, notes."""

import csv
import io

import pytest
from rich.console import Console

from recoverfly.eval.transitions import transitions_from_counts
from recoverfly.report.render import (
    format_number, latex_escape, to_csv, to_latex, to_markdown, to_rich, write_table,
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
    rt = to_rich(table)
    ne_cells = list(rt.columns[1]._cells)
    assert str(ne_cells[2]) == "54.96\n± 1.19"          # std below the mean, as in the paper
    assert ne_cells[2].spans == [] and ne_cells[2].style == "bold"
    assert ne_cells[1].style == "underline" and ne_cells[0].style == ""
    console = Console(record=True, width=260, color_system=None)
    console.print(rt)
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
    assert row1[2] == "<u>48.17</u> (+0.21 ↑)"
    assert row1[3] == "**42.90** (+5.32 ↑)"
    assert row1[4] == "<u>56.44</u> (-0.16 ↓)"
    assert md_row(md, "ID 2").split(" | ")[2] == "**56.21** (+8.25 ↑)"
    tex = to_latex(t)
    assert r"\underline{48.17}\,$(+0.21\,\uparrow)$" in tex
    assert r"\underline{56.44}\,$(-0.16\,\downarrow)$" in tex
    assert r"$\times$" in tex and r"$\checkmark$" in tex
    rows = list(csv.reader(io.StringIO(to_csv(t))))
    assert "Success Rate (%) Seen change" in rows[0]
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
