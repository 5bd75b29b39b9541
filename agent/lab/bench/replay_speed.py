"""Section (b): end-to-end replay speed, the agent against the baseline, on one core.

Speed = the trip's span on the GPS clock / the processing time. The processing time is that
of ``agent.car.replay.replay_trip`` (for the baseline ``agent.lab.bench.baseline.replay_baseline``)
from the call to its return: reading the files, the DBC and the map, decoding, projecting,
segmenting, detecting and building every message. It is the CPU time of the child (one
thread does all the work, so on a machine of its own CPU and wall time agree; on a shared
one the wall time also holds the other processes' turns on the CPU, so it is shown beside
it), the best of a few runs for the short trips. Python's imports (numpy, scipy,
scikit-learn, cantools: ~1-2 s, the same for any trip) are done before the clock starts and
shown on their own. Each run is a child process pinned to one CPU with one thread per pool.

The baseline is slow enough that a long trip would take many minutes: it is capped at a
processing time, and its speed is the GPS time it covered in that time (the whole trip's
time extrapolated from it, and labelled so).
"""

from __future__ import annotations

import time

from agent.lab.bench.memory import peak_rss_kb, rss_kb
from agent.lab.bench.proc import run_task

TARGET_X = 100.0  # replay at least 100 times faster than real time


def child(args: dict, emit) -> None:
    """Child task: the agent's replay of one trip (imports first, not timed)."""
    t0 = time.perf_counter()
    # (b) here: numpy, scipy, cantools... timed as the child's import_s, apart from the replay
    import agent.car.detect.occupancy  # noqa: F401 - scipy comes with it
    import agent.car.pipeline  # noqa: F401
    import agent.model.messages  # noqa: F401
    from agent.car.detect import margins
    from agent.car.replay import replay_trip
    from agent.car.trip import find_trip
    from agent.lab.bench.baseline import stall_states

    margins.preload()  # scikit-learn: imported at the first fit otherwise, inside the clock
    import_s = time.perf_counter() - t0
    trip = find_trip(args["trip"])
    rss0, hwm0 = rss_kb(), peak_rss_kb()
    peak_first = None
    walls, cpus = [], []
    for _ in range(max(1, int(args.get("repeats", 1)))):
        w0, c0 = time.perf_counter(), time.process_time()
        res = replay_trip(trip)
        cpus.append(time.process_time() - c0)
        walls.append(time.perf_counter() - w0)
        if peak_first is None:
            peak_first = peak_rss_kb()  # the first replay's: later ones reuse its memory
    emit(
        {
            "kind": "result",
            "elapsed_s": min(cpus),
            "cpu_s": min(cpus),
            "wall_s": min(walls),
            "runs": len(cpus),
            "import_s": import_s,
            "trip_s": res.duration_s,
            "frames": res.frames,
            "detections": res.detections,
            "projected": res.projected,
            "messages": len(res.messages),
            "stalls": stall_states(res.messages),
            "rss_start_kb": rss0,
            "peak_start_kb": hwm0,
            "peak_rss_kb": peak_first,
        }
    )


def run_ours(trip, settings, repeats: int = 1, timeout: float | None = None) -> dict | None:
    return run_task("replay", {"trip": str(trip), "repeats": repeats}, settings, timeout)


def run_baseline(
    trip, settings, max_wall_s: float, max_trip_s: float | None = None, timeout=None
) -> dict | None:
    args = {"trip": str(trip), "max_wall_s": max_wall_s, "max_trip_s": max_trip_s}
    return run_task("baseline", args, settings, timeout)


def speed(result: dict | None, covered_key: str = "trip_s") -> float | None:
    if not result or result["elapsed_s"] <= 0:
        return None
    return result[covered_key] / result["elapsed_s"]
