"""Section (d): the live pipeline's latency from a segment's close to its message.

The daemon (agent.car.daemon) runs the FrontEnd on its main thread and the SegmentProcessor on
a worker thread: a closed segment is put on the worker's queue, the worker builds its
message (clustering, margins, matching) and hands it to the sinks. This is timed the same
way: a worker thread runs the daemon's loop (queue -> ``SegmentProcessor.process`` -> a
msgpack sink), the main thread puts each segment on the queue with its close time and,
until the message is out, keeps a FrontEnd busy with a recorded trip at the pace of a live
bus (20 ms of frames every 20 ms), so the worker competes for the GIL as it does in the
car. Latency = the message written - the segment put on the queue. Segments are put one at
a time (in a car they close tens of seconds apart, the worker idle in between).

The segments are those the agent's own front end closes on simulated trips: the first 10
minutes of the long loop (lot rows and a street, ~3,000 points each) and a pass along a
lot with its back rows at 1 mph (up to ~30,000 points: the slow pass gives the most points a
segment gets). One more is made from each trip's largest: its points resampled to 50,000
(each extra point a copy of one of them moved by 5 cm of noise: what a denser radar would
report), the biggest segment the target speaks of. The slow pass's repeats the same
places cycle after cycle, and the detector keeps one cycle per 0.1 m of travel
(agent.car.detect.thinning); the loop's is driven at speed, where no cycle repeats another, and
all of its points are worked.

On issue 14's dense trip (agent.lab.sim.scenes.build_dense: 30-60 objects a sensor cycle)
the front end's segments, one aisle each, hold more than 50,000 points. Each of those is
also closed early, every ``split_to`` points (the first 50,000 points of a pass, the next
50,000, ...: a segment cut at a points limit, its poses over its own time), so that the
target's segments up to 50,000 points come from the trip itself rather than resampled.
"""

from __future__ import annotations

import dataclasses
import io
import queue
import threading
import time
from pathlib import Path

import numpy as np

from agent.car.can_frames import FrameBatch
from agent.car.detect import margins
from agent.car.io.canlog import read_can_log
from agent.car.io.nmealog import read_nmea_log
from agent.car.pipeline import FrontEnd, SegmentProcessor
from agent.car.points import Segment
from agent.car.replay import fixes_time_key, replay_trip
from agent.car.trip import find_trip
from agent.lab.bench.proc import run_task
from agent.model.errors import SkipCounter
from agent.model.messages import MessageWriter
from agent.model.vehicle import load_vehicle

TARGET_P95_S = 0.200
LIVE_STEP_S = 0.02


def densified(segment, n: int, seed: int = 0):
    """The segment with its points resampled to n (originals kept, extras jittered 5 cm)."""
    pts = segment.points
    m = len(pts)
    if m == 0 or n <= m:
        return segment
    rng = np.random.default_rng(seed)
    extra = rng.integers(0, m, n - m)
    idx = np.concatenate([np.arange(m), extra])
    moved = pts.take(idx)
    jitter = np.zeros((n, 2))
    jitter[m:] = rng.normal(0.0, 0.05, (n - m, 2))
    moved = dataclasses.replace(moved, x_m=moved.x_m + jitter[:, 0], y_m=moved.y_m + jitter[:, 1])
    order = np.argsort(moved.t, kind="stable")
    return Segment(segment.index, moved.take(order), segment.poses, "densified")


def pieces(segment, n: int) -> list:
    """The segment closed every ``n`` points: consecutive pieces of at most ``n`` points
    (in time order), each with the poses that bracket its time (at least two)."""
    pts = segment.points
    m = len(pts)
    if n <= 0 or m <= n:
        return []
    order = np.argsort(pts.t, kind="stable")
    pt = segment.poses.t
    out = []
    for k, a in enumerate(range(0, m, n)):
        part = pts.take(order[a : a + n])
        lo = max(0, int(np.searchsorted(pt, part.t.min(), "right")) - 1)
        hi = min(len(pt), int(np.searchsorted(pt, part.t.max(), "left")) + 1)
        if hi - lo < 2:  # a piece within one pose step: the two poses around it
            hi = min(len(pt), lo + 2)
            lo = max(0, hi - 2)
        out.append(
            Segment(segment.index * 1000 + k, part, segment.poses.take(slice(lo, hi)), "split")
        )
    return out


def _segments(trip_dir: str):
    """(segments, projection, vehicle, stall map) as the agent's front end closes them."""
    res = replay_trip(find_trip(trip_dir), keep_results=True)
    pipe = res.pipeline
    return (
        [seg for seg, _, _ in pipe.results],
        pipe.front.projection,
        pipe.processor.vehicle,
        pipe.processor.stall_map,
    )


class _LiveLoad:
    """A FrontEnd fed a recorded trip at the pace of a live bus, 20 ms at a time."""

    def __init__(self, trip_dir: str):
        trip = find_trip(trip_dir)
        skips = SkipCounter()
        self.frames = FrameBatch.concat(list(read_can_log(trip.radar, skips, fast=True)))
        self.fixes = read_nmea_log(trip.gps, skips)
        self.key = fixes_time_key(self.fixes)
        self.vehicle = load_vehicle(trip.vehicle)
        self._new = lambda: FrontEnd(self.vehicle)
        self.front = self._new()
        self.t = float(self.frames.t[0]) if len(self.frames) else 0.0
        self.steps = 0

    def step(self) -> None:
        if not len(self.frames):
            return
        t1 = self.t + LIVE_STEP_S
        if t1 > float(self.frames.t[-1]):  # the trip is over: start it again
            self.front = self._new()
            self.t = float(self.frames.t[0])
            t1 = self.t + LIVE_STEP_S
        a, b = np.searchsorted(self.frames.t, [self.t, t1])
        fa, fb = np.searchsorted(self.key, [self.t, t1])
        if fb > fa:
            self.front.push_fixes(self.fixes.take(slice(int(fa), int(fb))))
        if b > a:
            self.front.push_frames(self.frames.take(slice(int(a), int(b))))
        self.t = t1
        self.steps += 1


def child(args: dict, emit) -> None:
    """Child task: close -> message latency of each segment, the daemon's way."""
    margins.preload()  # a daemon's start-up, not its first segment's latency

    runs = []  # (processor, projection, segment, the trip's name)
    n_max = int(args.get("densify_to") or 0)
    for trip_dir in args["trips"]:
        segs, proj, vehicle, stall_map = _segments(trip_dir)
        if not segs:
            continue
        proc = SegmentProcessor(vehicle, stall_map)
        name = Path(trip_dir).name
        runs.extend((proc, proj, s, name) for s in segs)
        # each trip's largest segment made denser: from the slow pass, its cycles repeat
        # the same places (the detector thins them); from the loop at speed, every cycle
        # is a new place and all 50,000 points are worked (a radar in cluster mode)
        big = max(segs, key=lambda s: len(s.points))
        if n_max > len(big.points):
            runs.append((proc, proj, densified(big, n_max), name))
        split_to = int(args.get("split_to") or 0)
        for seg in segs if split_to else []:
            runs.extend((proc, proj, piece, name) for piece in pieces(seg, split_to))
    if not runs:
        emit({"kind": "result", "samples": []})
        return
    load = _LiveLoad(args["live_trip"]) if args.get("live_trip") else None

    work: queue.Queue = queue.Queue()
    done: queue.Queue = queue.Queue()
    sink = MessageWriter(io.BytesIO(), "msgpack")

    def worker() -> None:  # agent.car.daemon.Daemon._work_loop, without its bookkeeping
        while True:
            item = work.get()
            if item is None:
                return
            proc, proj, seg, t_put = item
            c0 = time.thread_time()
            msg = proc.process(seg, proj)
            sink.write(msg)
            cpu = time.thread_time() - c0
            done.put((time.perf_counter() - t_put, cpu, len(seg.points), seg.close_reason))

    th = threading.Thread(target=worker, name="segments", daemon=True)
    th.start()
    samples = []
    for _ in range(int(args.get("repeats", 1))):
        for proc, proj, seg, name in runs:
            work.put((proc, proj, seg, time.perf_counter()))
            next_step = time.perf_counter()
            while True:
                try:
                    lat, cpu, n, why = done.get(timeout=max(0.0, next_step - time.perf_counter()))
                    break
                except queue.Empty:
                    if load is not None:
                        load.step()
                    next_step += LIVE_STEP_S
            samples.append(
                {"points": n, "latency_s": lat, "cpu_s": cpu, "reason": why, "trip": name}
            )
    work.put(None)
    th.join()
    emit({"kind": "result", "samples": samples, "live_steps": load.steps if load else 0})


def run(
    trips: list[Path],
    live_trip: Path | None,
    densify_to: int,
    repeats: int,
    settings,
    split_to: int = 0,
):
    """``split_to``: the trips' segments also closed every so many points (0: not)."""
    args = {
        "trips": [str(t) for t in trips],
        "live_trip": str(live_trip) if live_trip else None,
        "densify_to": densify_to,
        "repeats": repeats,
        "split_to": split_to,
    }
    return run_task("latency", args, settings)


def summarize(samples: list[dict], max_points: int = 50_000, key: str = "latency_s") -> dict:
    """p50/p95/max of ``key`` ("latency_s": wall clock, "cpu_s": the worker's CPU time)."""
    sel = [s for s in samples if s["points"] <= max_points]
    if not sel:
        return {"n": 0}
    lat = np.array([s[key] for s in sel])
    pts = np.array([s["points"] for s in sel])
    return {
        "n": int(lat.size),
        "points_min": int(pts.min()),
        "points_max": int(pts.max()),
        "p50_s": float(np.percentile(lat, 50)),
        "p95_s": float(np.percentile(lat, 95)),
        "max_s": float(lat.max()),
        "pass": bool(np.percentile(lat, 95) <= TARGET_P95_S),
    }
