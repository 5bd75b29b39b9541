"""Worker processes for the lab's loops over independent trips and segments (the study, the
robustness sweep): the GIL keeps threads from helping (the detector is numpy and Python),
so they spread over forked processes, which inherit what the parent loaded. With
``jobs == 1`` everything runs in this process."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor


def default_jobs() -> int:
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(n, 4))


def _fork_context():
    try:
        return multiprocessing.get_context("fork")
    except ValueError:  # no fork on this platform: run in-process
        return None


def _init_worker() -> None:
    from threadpoolctl import threadpool_limits

    # One thread per worker: the workers themselves use the cores.
    threadpool_limits(limits=1)


def run_tasks(fn, tasks: list, jobs: int, on_done: Callable[[], None] | None = None) -> list:
    """``fn`` over ``tasks`` in forked worker processes (in this one for ``jobs == 1``),
    results in the tasks' order; ``on_done`` after each result, in that order."""
    ctx = _fork_context() if jobs > 1 and len(tasks) > 1 else None
    out = []
    if ctx is None:
        for t in tasks:
            out.append(fn(t))
            if on_done is not None:
                on_done()
        return out
    with ProcessPoolExecutor(
        max_workers=min(jobs, len(tasks)), mp_context=ctx, initializer=_init_worker
    ) as ex:
        for r in ex.map(fn, tasks):
            out.append(r)
            if on_done is not None:
                on_done()
    return out
