"""Section (h): many trips on all cores (issue 14 item 4): the shipped and second-opinion
trips replayed one after another in one process (`parkagent replay --jobs 1`) and by two
worker processes (agent.car.replay_pool, `--jobs 2`), in one child, taking turns.

The time is wall clock from the first trip's start to the last message encoded, in trip
order with the run's seq, as the command writes them; the pool's fork and the messages'
way back to the parent are inside it. The child is not pinned (it needs two CPUs) but its
thread pools are at one thread; the imports are done before the clock. The speed-up is
jobs 1's best time over jobs 2's; the two runs' bytes must be equal. With one usable CPU
there is nothing to measure.
"""

from __future__ import annotations

import os
import resource
import time
from pathlib import Path

from agent.car.detect import margins
from agent.car.message import renumber
from agent.car.replay_pool import TripPool, replay_one, usable_cpus
from agent.car.trip import find_trip
from agent.lab.bench.proc import ChildSettings, run_task
from agent.lab.bench.trips import shipped_trips
from agent.model.messages import encode
from agent.model.vehicle import load_vehicle

TARGET_SPEEDUP = 1.7  # issue 14 item 4: near-linear on 2 cores
JOBS = 2
SECOND_OPINION = Path(__file__).resolve().parents[3] / "tests" / "data" / "second-opinion"


def bench_trips(quick: bool) -> list[Path]:
    """The shipped trips, and (not --quick) the second-opinion ones where the repository
    has them."""
    trips = shipped_trips()
    if not quick and SECOND_OPINION.is_dir():
        trips += sorted(d for d in SECOND_OPINION.iterdir() if (d / "vehicle.toml").is_file())
    return trips


def _written(runs) -> bytes:
    """The runs' messages as `parkagent replay --out FILE` writes them (unsigned)."""
    out, seq = [], 1
    for run in runs:
        if run.error is not None:
            raise run.error
        for msg in run.messages:
            out.append(encode(renumber(msg, seq)))
            seq += 1
    return b"".join(out)


def _autogroup() -> bool:
    try:
        return Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        return False


def _cpu_s() -> float:
    """CPU time of this process and of its children that have ended (the pool's workers,
    once it is closed)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def child(args: dict, emit) -> None:
    """Child task: the trips with jobs 1 and with jobs 2, ``rounds`` times each, in turns."""
    margins.preload()  # scikit-learn: the first fit would import it inside the clock
    trips = [find_trip(t) for t in args["trips"]]
    tasks = [(f, load_vehicle(f.vehicle)) for f in trips]
    best = {1: float("inf"), JOBS: float("inf")}
    cpu = {1: 0.0, JOBS: 0.0}  # of the best run: this process and its (joined) workers
    data: dict[int, bytes] = {}
    for _ in range(int(args.get("rounds", 1))):
        for jobs in (1, JOBS):
            c0, t0 = _cpu_s(), time.perf_counter()
            if jobs == 1:
                data[jobs] = _written([replay_one(f, v) for f, v in tasks])
            else:
                with TripPool(tasks, jobs) as pool:
                    data[jobs] = _written([pool.result(i) for i in range(len(tasks))])
            wall = time.perf_counter() - t0
            if wall < best[jobs]:
                best[jobs], cpu[jobs] = wall, _cpu_s() - c0
    emit(
        {
            "kind": "result",
            "cpus": usable_cpus(),
            "wall_1_s": best[1],
            "wall_n_s": best[JOBS],
            "cpu_1_s": cpu[1],
            "cpu_n_s": cpu[JOBS],
            "same": data[1] == data[JOBS],
            "bytes": len(data[1]),
        }
    )


def section(cfg, settings: ChildSettings, rep) -> None:
    """Prints the row and its target into the bench's report (agent.lab.bench.report)."""
    trips = bench_trips(cfg.quick)
    rounds = 1 if cfg.quick else 3
    rep.line()
    rep.line(
        f"(h) Many trips, all cores (issue 14): {len(trips)} trips (shipped"
        + ("" if cfg.quick else " and second-opinion")
        + f") replayed by `--jobs 1` and `--jobs {JOBS}` in one child, not pinned, "
        f"one thread per pool; wall clock, best of {rounds} in turns"
    )
    name = f"issue 14: --jobs {JOBS} >= {TARGET_SPEEDUP:g}x --jobs 1 over {len(trips)} trips"
    cpus = usable_cpus()
    if cpus < JOBS:
        rep.unmeasurable.add(name)
        rep.target(name, None, f"not measurable: this process may use {cpus} CPU")
        return
    unpinned = ChildSettings(cpu=None, unset=settings.unset)
    r = run_task("jobs", {"trips": [str(t) for t in trips], "rounds": rounds}, unpinned, 900)
    if r is None:
        raise RuntimeError("the --jobs bench did not finish in 900 s")
    x = r["wall_1_s"] / r["wall_n_s"] if r["wall_n_s"] > 0 else 0.0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    rep.line(f"    {'jobs':>6}  {'wall':>8}  {'speed-up':>8}  {'CPU, all processes':>18}  cores")
    for jobs, wall, cpu, ratio in (
        (1, r["wall_1_s"], r["cpu_1_s"], 1.0),
        (JOBS, r["wall_n_s"], r["cpu_n_s"], x),
    ):
        rep.line(
            f"    {jobs:>6}  {wall:>6.2f} s  {ratio:>7.2f}x  {cpu:>16.2f} s  "
            f"{cpu / wall if wall > 0 else 0.0:>5.2f}"
        )
    rep.line(
        f"    the same {r['bytes']:,} bytes of messages: {'yes' if r['same'] else 'NO'}; "
        f"{r['cpus']} usable CPUs" + (f"; load average {load:.1f}" if load is not None else "")
    )
    if load is not None and load > cpus and _autogroup():
        # Linux's autogroup gives each session a fair share as a whole: with other
        # sessions busy, a second worker adds no CPU to this one's share.
        rep.line(
            "    (a busy machine, and the scheduler shares the CPUs out per session "
            "(autogroup): 'cores' is what this session got; the speed-up cannot exceed it)"
        )
    rep.target(
        name,
        x >= TARGET_SPEEDUP and r["same"],
        f"{x:.2f}x ({r['wall_1_s']:.2f} s vs {r['wall_n_s']:.2f} s)"
        + ("" if r["same"] else "; the outputs differ"),
    )
