"""Render a `Table` as a rich Table (terminal), Markdown, LaTeX booktabs or CSV.

Styling applies to the value only: Markdown **x** / <u>x</u>, LaTeX \\textbf / \\underline,
rich bold / underline. A std is shown as "x ± s", a 95% interval as "x [lo, hi]", a change as
"x (+0.21 ↑)", a paired test as "p 0.012". Missing values are "–" ("--" in LaTeX, empty in
CSV). CSV holds plain numbers, with the std, the interval bounds, the change and the p-value
in their own columns.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Iterable

from rich.cells import cell_len
from rich.table import Table as RichTable
from rich.text import Text

from recoverfly.io import make_output_dir, write_text
from recoverfly.report.tables import Cell, Column, Entry, Row, Table, main_table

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
    """The text after the value: '± std' or '[lo, hi]' (and ' p 0.012'), and the change."""
    spread = None
    if cell.value is not None and cell.ci is not None:
        lo, hi = (format_number(v, col.decimals, col.signed) for v in cell.ci)
        spread = f"[{lo}, {hi}]"
    elif cell.std is not None and cell.value is not None:
        spread = f"± {format_number(cell.std, col.decimals)}"
    if cell.value is not None and cell.p is not None:
        spread = f"{spread} " if spread else ""
        spread += f"p {p_text(cell.p)}"
    delta = delta_text(cell.delta, col.decimals) if cell.delta is not None else None
    return spread, delta


def p_text(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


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
    spread, delta = _extras(cell, col)
    if spread:
        text += f" {_md_escape(spread)}"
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
    spread, delta = _extras(cell, col)
    if spread:
        text += " " + latex_escape(spread)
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
    with_ci = {j for j, _ in cols if any(r.cells[j].ci is not None for r in table.rows)}
    with_delta = {j for j, _ in cols if any(r.cells[j].delta is not None for r in table.rows)}
    with_p = {j for j, _ in cols if any(r.cells[j].p is not None for r in table.rows)}
    header: list[str] = []
    for j, c in cols:
        name = clean(header_text(c))
        header.append(name)
        if j in with_std:
            header.append(f"{name} std")
        if j in with_ci:
            header += [f"{name} ci_low", f"{name} ci_high"]
        if j in with_delta:
            header.append(f"{name} change")
        if j in with_p:
            header.append(f"{name} p")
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
            if j in with_ci:
                line += [_plain(cell.ci[0]), _plain(cell.ci[1])] if cell.ci else ["", ""]
            if j in with_delta:
                line.append(_plain(cell.delta))
            if j in with_p:
                line.append(_plain(cell.p))
        if has_notes:
            line.append(row.note or "")
        writer.writerow(line)
    return buf.getvalue()


# -- rich -------------------------------------------------------------------------------
class TerminalTable:
    """A `Table` for a rich Console, fitted to its width when printed.

    Whole when it fits; otherwise split into parts that each repeat the label column and hold
    one column group (Full / Easy / Hard; components / SR) or, on a very narrow console, as many
    columns as fit. Value columns get the width of their widest line, so a number is never cut
    to "…"; headers and row labels wrap instead.
    """

    def __init__(self, table: Table) -> None:
        self.table = table

    def __rich_console__(self, console, options):
        yield from terminal_parts(self.table, options.max_width)


def to_rich(table: Table) -> TerminalTable:
    return TerminalTable(table)


def _width(texts: Iterable[str]) -> int:
    return max((cell_len(line) for t in texts for line in t.split("\n")), default=1)


def _min_header(text: str) -> int:
    """The longest word of a header: narrower, a header would split inside a word."""
    return max((cell_len(w) for w in text.split()), default=1)


def _value_widths(table: Table, body: list[list[Text]]) -> list[int]:
    """Column j's width: its widest value line, and at least the longest word of its label."""
    return [max(_width(str(r[j]) for r in body), _min_header(c.label)) for j, c in enumerate(table.columns)]


def _heads(table: Table, cols: list[int], groups: bool) -> dict[int, str]:
    """Each column's header; with `groups`, the group label heads the first column of each run."""
    heads = {}
    for k, j in enumerate(cols):
        c = table.columns[j]
        first = k > 0 and table.columns[cols[k - 1]].group != c.group
        heads[j] = f"{c.group}\n{c.label}" if groups and c.group and first else c.label
    return heads


def _widened(widths: list[int], heads: dict[int, str]) -> list[int]:
    """The widths, widened where a shown header (group label included) has a longer word."""
    out = list(widths)
    for j, head in heads.items():
        out[j] = max(out[j], _min_header(head))
    return out


def _units(table: Table) -> list[tuple[str, list[int]]]:
    """The columns after the label column, as runs of one group: (group label, column indices)."""
    return [(g, list(range(max(start, 1), start + span))) for g, start, span in table.groups() if start + span > 1]


def _fits(widths: list[int], cols: list[int], label_min: int, max_width: int) -> bool:
    """Whether the label column (at least `label_min` wide) and `cols` fit: 2 cells of padding
    and 1 border per column, plus the closing border."""
    return label_min + 3 + sum(widths[j] + 3 for j in cols) + 1 <= max_width


def _parts(table: Table, widths: list[int], label_min: int, max_width: int) -> list[tuple[str, list[int]]]:
    """Column groups packed greedily into parts that fit; a group too wide alone is cut into
    runs of columns. `widths` are without group labels (a one-group part has its label in
    the title)."""
    def merged_fits(cols: list[int]) -> bool:  # a part of several groups shows their labels
        return _fits(_widened(widths, _heads(table, [0, *cols], True)), cols, label_min, max_width)

    parts: list[tuple[str, list[int]]] = []
    for group, cols in _units(table):
        if parts and merged_fits(parts[-1][1] + cols):
            parts[-1] = (f"{parts[-1][0]}, {group}".strip(", "), parts[-1][1] + cols)
            continue
        if _fits(widths, cols, label_min, max_width):
            parts.append((group, list(cols)))
            continue
        run: list[int] = []
        for j in cols:
            if run and not _fits(widths, run + [j], label_min, max_width):
                parts.append((group, run))
                run = []
            run.append(j)
        parts.append((group, run))
    return parts


def terminal_parts(table: Table, max_width: int) -> list[RichTable]:
    """The rich tables that print `table` within `max_width` columns (see TerminalTable)."""
    body = [_rich_row(row, table.columns) for row in table.rows]
    widths = _value_widths(table, body)
    label_full = max(widths[0], _width([table.columns[0].label]))
    label_min = min(label_full, 12)
    everything = list(range(len(table.columns)))
    whole = _widened(widths, _heads(table, everything, True))
    if _fits(whole, everything[1:], label_full, max_width):
        return [_rich_part(table, body, whole, everything, table.title, True, label_full)]
    parts = _parts(table, widths, label_min, max_width)
    out = []
    for i, (group, cols) in enumerate(parts):
        cols = [0, *cols]
        groups = len({table.columns[j].group for j in cols[1:]}) > 1
        title = f"{table.title} — {group} ({i + 1}/{len(parts)})" if len(parts) > 1 and group else table.title
        part_widths = _widened(widths, _heads(table, cols, groups))
        room = max_width - 4 - sum(part_widths[j] + 3 for j in cols[1:])
        out.append(_rich_part(table, body, part_widths, cols, title, groups,
                              max(label_min, min(label_full, room)), caption=i == len(parts) - 1))
    return out


def _rich_part(table: Table, body: list[list[Text]], widths: list[int], cols: list[int], title: str,
               groups: bool, label_width: int, caption: bool = True) -> RichTable:
    """One rich table of the columns `cols` (see `_heads` for `groups`); the notes go in the
    caption of the last part."""
    notes = table.all_notes() if caption else []
    rt = RichTable(title=title, caption=Text("\n".join(notes)) if notes else None, caption_justify="left")
    heads = _heads(table, cols, groups)
    for j in cols:
        rt.add_column(heads[j], justify=table.columns[j].align, width=label_width if j == 0 else widths[j],
                      overflow="fold")
    for i, texts in enumerate(body):
        rt.add_row(*(texts[j] for j in cols),
                   end_section=i + 1 < len(table.rows) and table.rows[i + 1].rule_before)
    return rt


def _rich_row(row: Row, columns: list[Column]) -> list[Text]:
    """Value on the first line, std / change below it (as the paper prints RecoverFly's std)."""
    texts = []
    for cell, c in zip(row.cells, columns):
        style = " ".join(s for s, on in (("bold", cell.bold), ("underline", cell.underline)) if on)
        text = Text(value_text(cell, c), style=style if cell.value is not None else "")
        spread, delta = _extras(cell, c)
        if spread:
            text.append(f"\n{spread}")
        if delta:
            text.append(f"\n{delta}")
        texts.append(text)
    return texts


def print_metrics(metrics: dict, name: str, console) -> None:
    """An evaluation's metrics.json on the console: the paper's Table 1 layout per split, then
    the count of each termination event."""
    entry = Entry(name, metrics)
    for split in metrics:
        console.print(to_rich(main_table(split, [entry])))
        events = ", ".join(f"{k} {v}" for k, v in sorted(metrics[split].get("terminations", {}).items()))
        console.print(f"  terminations ({split}): {events}")


# -- files ------------------------------------------------------------------------------
RENDERERS = {"md": to_markdown, "tex": to_latex, "csv": to_csv}


def write_table(table: Table, out_dir: Path, formats: Iterable[str] = FORMATS) -> list[Path]:
    """Write `<out_dir>/<table.name>.<fmt>` for each file format (atomically); returns the paths."""
    make_output_dir(out_dir)
    return [write_text(Path(out_dir) / f"{table.name}.{fmt}", RENDERERS[fmt](table))
            for fmt in formats if fmt in RENDERERS]
