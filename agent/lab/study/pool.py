"""The study's two expensive loops in worker processes (agent.lab.parallel): replaying the
trips, and re-running the detector on kept segments with other parameters. Workers are
forked after the trips are loaded, so they inherit them and a task is only (trip index,
segment index, parameters); what comes back is the detector's SegmentResult."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from agent.lab.parallel import run_tasks
from agent.lab.study.data import load_trip, simulate_spec

_TRIPS: list = []  # the parent's trips, inherited by forked workers


def _detect(task: tuple[int, int, object]):
    ti, si, params = task
    trip = _TRIPS[ti]
    return trip.detect(trip.segments[si], params)


def _load(task: tuple):
    kind, arg, params = task
    if kind == "dir":
        return load_trip(Path(arg), detect_params=params)
    spec, d = arg
    sim = simulate_spec(spec, Path(d))
    return load_trip(Path(d), role=spec.role, sim=sim, detect_params=params)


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
