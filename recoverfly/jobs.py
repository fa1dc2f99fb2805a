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
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import TypeVar

from recoverfly.progress import Bars

T = TypeVar("T")


def run_at_once(run: Callable[..., None], items: Sequence[T], jobs: int, labels: Sequence[str],
                what: str = "training runs") -> None:
    """`run(item, progress=...)` for every item, `jobs` at a time. One job: in this process, in
    order, with each run's own progress bars. More: `run` must be a module-level function. The
    first error is raised once the runs already going have ended (their work is kept: a rerun
    resumes them); the runs not started are not started."""
    if jobs <= 1 or len(items) <= 1:
        for item in items:
            run(item, progress=True)
        return
    with Bars() as bars, ProcessPoolExecutor(min(jobs, len(items)), mp_context=mp.get_context("spawn")) as pool:
        task = bars.add(f"{what} ({min(jobs, len(items))} at once)", len(items))
        pending = {pool.submit(run, item, progress=False): label for item, label in zip(items, labels, strict=True)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_EXCEPTION)
            for fut in done:
                label = pending.pop(fut)
                error = fut.exception()
                if error is not None:
                    for other in pending:
                        other.cancel()
                    if isinstance(error, BrokenProcessPool):
                        raise RuntimeError(f"{what}: the process of {label} ended abruptly (killed, or out of "
                                           "memory?); re-run the same command: finished runs are kept, the "
                                           "others resume") from None
                    raise error
                bars.advance(task, info=label)
