"""Rich progress bars for long commands; silent when disabled (tests, --json, non-main ranks)."""

from __future__ import annotations


class Bars:
    """`with Bars(enabled) as bars: t = bars.add("name", total); bars.advance(t, info="...")`."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._progress = None

    def __enter__(self) -> "Bars":
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

            self._progress = Progress("{task.description}", BarColumn(), MofNCompleteColumn(), "{task.fields[info]}",
                                      TimeElapsedColumn(), TimeRemainingColumn())
            self._progress.__enter__()
        return self

    def add(self, name: str, total: int, completed: int = 0):
        return self._progress.add_task(name, total=total, completed=completed, info="") if self._progress else None

    def advance(self, task, info: str | None = None) -> None:
        if self._progress is not None:
            self._progress.update(task, advance=1, **({"info": info} if info else {}))

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)
