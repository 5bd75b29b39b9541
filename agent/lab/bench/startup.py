"""Section (b)'s start-up row: what a replay spends before its work, in a fresh process.

Start-up = the wall time from the parent's start of the child process to the first CAN
frame read (the interpreter, the imports of ``parkagent replay``, the vehicle, DBC and map
loaded) plus the loads at the first SVM fit (``margins.preload``: what the first gap's fit
would load). The child stops there. Beside it, in the same run: a child that only imports
numpy, timed the same way (start to exit). The best of a few runs of each: start-up
varies with what else the machine runs, and the least is the machine's own figure. The
children use the user's DBC catalog cache (agent.car.radar.dbc_cache): the first run of a
fresh cache parses the DBC and stores its catalog, the others read it without cantools.
"""

from __future__ import annotations

import subprocess
import sys
import time

from agent.lab.bench.proc import run_task

TARGET_S = 1.0  # issue 14: a replay of a shipped trip spends under 1 s starting up
# what a replay no longer imports (reported, so that a regression shows in the row)
HEAVY = ("sklearn", "scipy.special", "scipy.spatial", "scipy.stats", "cantools")


class _Stop(Exception):
    """Raised at the first frame: the rest of the replay is not this row's."""


def child(args: dict, emit) -> None:
    """Child task: a replay's start-up (see the module docstring); ``t0`` is the parent's
    time.time() at the child's start."""
    # (b) here: the imports are what this child measures
    import agent.car.replay as replay
    from agent.car.detect import margins
    from agent.car.sinks.file import FileSink  # noqa: F401 - the replay command's sink
    from agent.car.trip import find_trip

    t_imports = time.time() - args["t0"]
    trip = find_trip(args["trip"])
    marks: dict[str, float] = {}
    read = replay.read_can_log

    def first_frame(*a, **kw):
        for batch in read(*a, **kw):
            marks["frame"] = time.time() - args["t0"]
            c0 = time.perf_counter()
            margins.preload()
            marks["fit"] = time.perf_counter() - c0
            raise _Stop
            yield batch  # pragma: no cover - a generator all the same

    replay.read_can_log = first_frame
    try:
        replay.replay_trip(trip)
    except _Stop:
        pass
    finally:
        replay.read_can_log = read
    emit(
        {
            "kind": "result",
            "imports_s": t_imports,
            "first_frame_s": marks["frame"],
            "first_fit_s": marks["fit"],
            "startup_s": marks["frame"] + marks["fit"],
            "heavy": sorted(m for m in HEAVY if m in sys.modules),
        }
    )


def _numpy_start_s(env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import numpy"], env=env, check=True)
    return time.perf_counter() - t0


def run(trip, settings, runs: int = 5) -> dict:
    """The best of ``runs`` start-ups of a replay of ``trip`` and of numpy's import."""
    best: dict | None = None
    base = []
    for _ in range(runs):
        r = run_task("startup", {"trip": str(trip), "t0": time.time()}, settings, 120.0)
        if r is not None and (best is None or r["startup_s"] < best["startup_s"]):
            best = r
        base.append(_numpy_start_s(settings.env()))
    if best is None:
        raise RuntimeError("the start-up child timed out")
    return {**best, "numpy_s": min(base)}
