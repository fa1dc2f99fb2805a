"""Rich progress bars for long commands, on stderr (stdout keeps results and `--json`);
silent when disabled (tests, --json, non-main ranks) and when stderr is not a terminal (a log
file or a pipe gets no bar frames, and an error stays the only line there)."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Column


def stderr_console():
    return Console(stderr=True)


BAR_WIDTH = 20
TIME_WIDTH = 7  # h:mm:ss


class Bars:
    """`with Bars(enabled) as bars: t = bars.add("name", total); bars.advance(t, info="...")`.

    A long `info` is cut with an ellipsis to fit the terminal, so the label is never the column
    that rich shortens: an 80-column terminal still says which bar is which.
    """

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._progress = None
        self._label = None

    def __enter__(self) -> "Bars":
        if self.enabled:
            console = stderr_console()
            self._label = Column(no_wrap=True)
            self._progress = Progress(
                TextColumn("{task.description}", table_column=self._label), BarColumn(bar_width=BAR_WIDTH),
                MofNCompleteColumn(), "{task.fields[info]}", TimeElapsedColumn(), TimeRemainingColumn(),
                console=console, disable=not console.is_terminal)
            self._progress.__enter__()
        return self

    def add(self, name: str, total: int, completed: int = 0):
        if self._progress is None:
            return None
        self._label.min_width = max(self._label.min_width or 0, len(name))
        return self._progress.add_task(name, total=total, completed=completed, info="")

    def advance(self, task, info: str | None = None) -> None:
        if self._progress is not None:
            self._progress.update(task, advance=1, **({"info": self._fit(task, info)} if info else {}))

    def _fit(self, task, info: str) -> str:
        """`info` cut to what the line has left after the other columns (rich would squeeze the label)."""
        total = int(self._progress.tasks[task].total or 0) if isinstance(task, int) else 0
        used = (self._label.min_width or 0) + BAR_WIDTH + 2 * len(str(total)) + 1 + 2 * TIME_WIDTH + 5
        room = max(8, self._progress.console.width - used)
        return info if len(info) <= room else info[: room - 1] + "…"

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)
