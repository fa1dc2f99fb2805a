"""Render a `Table` as a rich Table (terminal), Markdown, LaTeX booktabs or CSV.

Styling applies to the value only: Markdown **x** / <u>x</u>, LaTeX \\textbf / \\underline,
rich bold / underline. A std is shown as "x ± s", a change as "x (+0.21 ↑)". Missing values
are "–" ("--" in LaTeX, empty in CSV). CSV holds plain numbers, with the std and the change
in their own columns.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Iterable

from rich.table import Table as RichTable
from rich.text import Text

from recoverfly.report.tables import Cell, Column, Row, Table

MISSING = "–"
FORMATS = ("md", "tex", "csv")


def format_number(value: float | int, decimals: int, signed: bool = False) -> str:
    text = f"{float(value):.{decimals}f}"
    if text.startswith("-") and float(text) == 0.0:
        text = text[1:]
    if signed and not text.startswith("-"):
        text = "+" + text
    return text


def value_text(cell: Cell, col: Column) -> str:
    """The value alone, as displayed (no std, no change)."""
    v = cell.value
    if v is None:
        return MISSING
    if isinstance(v, bool):
        return "✓" if v else "×"
    if isinstance(v, (int, float)):
        return format_number(v, col.decimals, col.signed)
    return str(v)


def delta_sign(delta: float, decimals: int = 2) -> int:
    """+1, -1 or 0 for the change as displayed."""
    shown = round(delta, decimals)
    return (shown > 0) - (shown < 0)


def delta_text(delta: float, decimals: int = 2) -> str:
    arrow = {1: " ↑", -1: " ↓", 0: ""}[delta_sign(delta, decimals)]
    return f"({format_number(delta, decimals, signed=True)}{arrow})"


def _extras(cell: Cell, col: Column) -> tuple[str | None, str | None]:
    std = format_number(cell.std, col.decimals) if cell.std is not None and cell.value is not None else None
    delta = delta_text(cell.delta, col.decimals) if cell.delta is not None else None
    return std, delta


def header_text(col: Column, sep: str = " ") -> str:
    return f"{col.group}{sep}{col.label}" if col.group else col.label


# -- Markdown ---------------------------------------------------------------------------
def _md_escape(text: str) -> str:
    return text.replace("|", "\\|")


def _md_cell(cell: Cell, col: Column) -> str:
    text = _md_escape(value_text(cell, col))
    if cell.value is not None and cell.bold:
        text = f"**{text}**"
    if cell.value is not None and cell.underline:
        text = f"<u>{text}</u>"
    std, delta = _extras(cell, col)
    if std:
        text += f" ± {std}"
    if delta:
        text += f" {delta}"
    return text


def to_markdown(table: Table) -> str:
    align = {"left": ":---", "center": ":---:", "right": "---:"}
    lines = [f"**{_md_escape(table.title)}**", ""]
    lines.append("| " + " | ".join(_md_escape(header_text(c)) for c in table.columns) + " |")
    lines.append("|" + "|".join(align[c.align] for c in table.columns) + "|")
    for row in table.rows:
        lines.append("| " + " | ".join(_md_cell(cell, c) for cell, c in zip(row.cells, table.columns)) + " |")
    notes = table.all_notes()
    if notes:
        lines.append("")
        lines += [f"- {_md_escape(n)}" for n in notes]
    return "\n".join(lines) + "\n"


# -- LaTeX ------------------------------------------------------------------------------
_LATEX_CHARS = {
    "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
    "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\\": r"\textbackslash{}",
    "↓": r"$\downarrow$", "↑": r"$\uparrow$", "→": r"$\rightarrow$", "±": r"$\pm$",
    "Δ": r"$\Delta$", "—": "---", "–": "--", "✓": r"$\checkmark$", "×": r"$\times$",
    "<": r"\textless{}", ">": r"\textgreater{}",
}


def latex_escape(text: str) -> str:
    return "".join(_LATEX_CHARS.get(ch, ch) for ch in text)


def _tex_cell(cell: Cell, col: Column) -> str:
    text = latex_escape(value_text(cell, col))
    if cell.value is not None and cell.bold:
        text = rf"\textbf{{{text}}}"
    if cell.value is not None and cell.underline:
        text = rf"\underline{{{text}}}"
    std, delta = _extras(cell, col)
    if std:
        text += rf" $\pm$ {std}"
    if delta is not None:
        d = format_number(cell.delta, col.decimals, signed=True)
        arrow = {1: r"\,\uparrow", -1: r"\,\downarrow", 0: ""}[delta_sign(cell.delta, col.decimals)]
        text += rf"\,$({d}{arrow})$"
    return text


def to_latex(table: Table) -> str:
    spec = "".join({"left": "l", "center": "c", "right": "r"}[c.align] for c in table.columns)
    out = [r"\begin{table}[t]", r"\centering", rf"\caption{{{latex_escape(table.title)}}}",
           rf"\label{{tab:{table.name}}}", rf"\begin{{tabular}}{{{spec}}}", r"\toprule"]
    groups = table.groups()
    if any(label for label, _, _ in groups):
        heads, rules = [], []
        for label, start, span in groups:
            if not label:
                heads += [""] * span
                continue
            heads.append(rf"\multicolumn{{{span}}}{{c}}{{{latex_escape(label)}}}")
            rules.append(rf"\cmidrule(lr){{{start + 1}-{start + span}}}")
        out.append(" & ".join(heads) + r" \\")
        out.append(" ".join(rules))
    out.append(" & ".join(latex_escape(c.label) for c in table.columns) + r" \\")
    out.append(r"\midrule")
    for i, row in enumerate(table.rows):
        if row.rule_before and i > 0:
            out.append(r"\midrule")
        out.append(" & ".join(_tex_cell(cell, c) for cell, c in zip(row.cells, table.columns)) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}"]
    notes = table.all_notes()
    if notes:
        out.append(r"\par\smallskip")
        out.append(r"{\footnotesize " + r" \\ ".join(latex_escape(n) for n in notes) + "}")
    out.append(r"\end{table}")
    return "\n".join(out) + "\n"


# -- CSV --------------------------------------------------------------------------------
def _plain(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return format(value, ".10g")
    return str(value)


def to_csv(table: Table) -> str:
    def clean(text: str) -> str:
        return text.replace("↓", "").replace("↑", "").strip()

    cols = list(enumerate(table.columns))
    with_std = {j for j, _ in cols if any(r.cells[j].std is not None for r in table.rows)}
    with_delta = {j for j, _ in cols if any(r.cells[j].delta is not None for r in table.rows)}
    header: list[str] = []
    for j, c in cols:
        name = clean(header_text(c))
        header.append(name)
        if j in with_std:
            header.append(f"{name} std")
        if j in with_delta:
            header.append(f"{name} change")
    has_notes = any(r.note for r in table.rows)
    if has_notes:
        header.append("note")
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for row in table.rows:
        line = []
        for j, _ in cols:
            cell = row.cells[j]
            line.append(_plain(cell.value))
            if j in with_std:
                line.append(_plain(cell.std))
            if j in with_delta:
                line.append(_plain(cell.delta))
        if has_notes:
            line.append(row.note or "")
        writer.writerow(line)
    return buf.getvalue()


# -- rich -------------------------------------------------------------------------------
def to_rich(table: Table) -> RichTable:
    notes = table.all_notes()
    rt = RichTable(title=table.title, caption="\n".join(notes) or None, caption_justify="left")
    first_of_group = {start for _, start, _ in table.groups()}
    body = [_rich_row(row, table.columns) for row in table.rows]
    for j, c in enumerate(table.columns):  # a group label heads only the first column of its run
        group = c.group if j in first_of_group else ""
        rt.add_column(f"{group}\n{c.label}" if c.group else c.label, justify=c.align, no_wrap=j == 0)
    for i, texts in enumerate(body):
        rt.add_row(*texts, end_section=i + 1 < len(table.rows) and table.rows[i + 1].rule_before)
    return rt


def _rich_row(row: Row, columns: list[Column]) -> list[Text]:
    """Value on the first line, std / change below it (as the paper prints RecoverFly's std)."""
    texts = []
    for cell, c in zip(row.cells, columns):
        style = " ".join(s for s, on in (("bold", cell.bold), ("underline", cell.underline)) if on)
        text = Text(value_text(cell, c), style=style if cell.value is not None else "")
        std, delta = _extras(cell, c)
        if std:
            text.append(f"\n± {std}")
        if delta:
            text.append(f"\n{delta}")
        texts.append(text)
    return texts


# -- files ------------------------------------------------------------------------------
RENDERERS = {"md": to_markdown, "tex": to_latex, "csv": to_csv}


def atomic_write_text(path: Path, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def write_table(table: Table, out_dir: Path, formats: Iterable[str] = FORMATS) -> list[Path]:
    """Write `<out_dir>/<table.name>.<fmt>` for each file format; returns the paths."""
    return [atomic_write_text(Path(out_dir) / f"{table.name}.{fmt}", RENDERERS[fmt](table))
            for fmt in formats if fmt in RENDERERS]
