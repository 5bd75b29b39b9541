"""Worker processes for the study's two expensive loops: replaying the trips and
re-running the detector on kept segments with other parameters.

Each task is independent, so the loops spread over processes (the GIL keeps threads from
helping: the detector is numpy and Python). Workers are forked after the trips are loaded,
so they inherit them and a task is only (trip index, segment index, parameters); what comes
back is the detector's SegmentResult. With ``jobs == 1`` everything runs in this process.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

_TRIPS: list = []  # the parent's trips, inherited by forked workers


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


def _detect(task: tuple[int, int, object]):
    ti, si, params = task
    trip = _TRIPS[ti]
    return trip.detect(trip.segments[si], params)


def _load(task: tuple):
    from agent.study.data import load_trip, simulate_spec

    kind, arg, params = task
    if kind == "dir":
        return load_trip(Path(arg), detect_params=params)
    spec, d = arg
    sim = simulate_spec(spec, Path(d))
    return load_trip(Path(d), role=spec.role, sim=sim, detect_params=params)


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


def load_trips(tasks: list[tuple], jobs: int, on_done=None) -> list:
    """Tasks ("dir", path, params) or ("spec", (TripSpec, dir), params) -> StudyTrips."""
    return run_tasks(_load, tasks, jobs, on_done)


class DetectorPool:
    """Runs the detector on (trip, segment, parameters) tasks, in order."""

    def __init__(self, trips: list, jobs: int = 1):
        self.trips = trips
        self.jobs = jobs

    def detect(self, tasks: Iterable[tuple[int, int, object]], on_done=None) -> list:
        tasks = list(tasks)
        # Tasks whose result the replay kept need no worker.
        out: list = [None] * len(tasks)
        todo = []
        for i, (ti, si, p) in enumerate(tasks):
            trip = self.trips[ti]
            if p == trip.params:
                out[i] = trip.segments[si].result
                if on_done is not None:
                    on_done()
            else:
                todo.append(i)
        global _TRIPS
        _TRIPS = self.trips
        try:
            res = run_tasks(_detect, [tasks[i] for i in todo], self.jobs, on_done)
        finally:
            _TRIPS = []
        for i, r in zip(todo, res, strict=True):
            out[i] = r
        return out
