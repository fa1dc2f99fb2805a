"""Independent runs at once, each in a process of its own (`run.jobs`).

A study's training runs (variant x training seed) share nothing but their inputs, and each is
deterministic on its own, so running several at once changes no result. It pays on a small
machine because one run leaves cores idle: its env workers wait while the policy updates on
one thread, and the learner waits while they step. Each run gets a fresh spawned process (its
own torch threads, RNG and env workers) and draws no progress bars; one bar here counts the runs.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection, wait
from typing import Any

from recoverfly.progress import Bars


def _child(run: Callable[..., None], item: Any, conn: Connection) -> None:
    """One run in its process; what it raised goes back to the parent, which raises it."""
    try:
        run(item, progress=False)
        result = None
    except BaseException as exc:  # noqa: BLE001 - every ending is reported, Ctrl-C included
        result = exc
    try:
        conn.send(result)
    except Exception:  # an exception that does not pickle: its type and message
        conn.send(RuntimeError(f"{type(result).__name__}: {result}"))
    conn.close()


def run_at_once(run: Callable[..., None], items: Sequence[Any], jobs: int, labels: Sequence[str],
                what: str = "training runs") -> None:
    """`run(item, progress=...)` for every item, `jobs` at a time. One job: in this process, in
    order, with each run's own progress bars. More: `run` must be a module-level function; after
    the first error no run starts, the runs going finish (their work is kept), then it is raised.
    Interrupted (Ctrl-C), the runs going are stopped: a rerun resumes them."""
    if jobs <= 1 or len(items) <= 1:
        for item in items:
            run(item, progress=True)
        return
    ctx = mp.get_context("spawn")
    waiting = list(zip(items, labels, strict=True))
    running: dict[Connection, tuple[Any, str]] = {}  # its pipe's end -> (process, label)
    error: BaseException | None = None
    with Bars() as bars:
        task = bars.add(f"{what} ({min(jobs, len(items))} at once)", len(items))
        try:
            while running or (waiting and error is None):
                while waiting and error is None and len(running) < jobs:
                    item, label = waiting.pop(0)
                    receive, send = ctx.Pipe(duplex=False)
                    proc = ctx.Process(target=_child, args=(run, item, send), name=f"recoverfly {label}")
                    proc.start()
                    send.close()
                    running[receive] = (proc, label)
                for receive in wait(list(running)):  # an answer, or the end of a process that died
                    proc, label = running.pop(receive)
                    try:
                        result = receive.recv()  # before the join: a long answer would wait on the pipe
                    except EOFError:  # it died before it could answer
                        result = EOFError
                    proc.join()
                    receive.close()
                    if result is EOFError:
                        result = RuntimeError(
                            f"{what}: the process of {label} ended abruptly (exit code {proc.exitcode}: killed, or "
                            "out of memory?); re-run the same command: finished runs are kept, the others resume")
                    if result is None:
                        bars.advance(task, info=label)
                    elif error is None:
                        error = result
        finally:
            for receive, (proc, _) in running.items():  # interrupted here: stop the runs going
                proc.terminate()
                proc.join()
                receive.close()
    if error is not None:
        raise error
