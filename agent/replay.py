"""The offline source: a trip's files fed through the pipeline in the order a live bus
would have delivered them (radar frames and GPS fixes interleaved by receive time)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from agent.can_frames import FrameBatch
from agent.errors import SkipCounter
from agent.gps.fixes import Fixes
from agent.io.canlog import read_can_log
from agent.io.nmealog import read_nmea_log
from agent.io.stallmap import load_stall_map
from agent.pipeline import Pipeline
from agent.trip import TripFiles
from agent.vehicle import VehicleConfig, load_vehicle

# Fixes are pushed this far ahead of the radar frames: a detection needs the fix after it
# to be interpolated, and in a live stream that fix arrives within ~0.1 s.
GPS_LEAD_S = 1.0


@dataclass
class ReplayResult:
    messages: list[dict]
    skips: SkipCounter
    frames: int
    detections: int
    projected: int
    fixes: int
    duration_s: float  # the trip's span on the GPS clock
    pipeline: Pipeline = field(repr=False)


def replay_trip(
    trip: TripFiles,
    emit: Callable[[dict], None] | None = None,
    vehicle: VehicleConfig | None = None,
    progress: Callable[[int], None] | None = None,
    keep_results: bool = False,
    seq_start: int = 1,
    detect_params=None,
    fast_can: bool = True,
) -> ReplayResult:
    skips = SkipCounter()
    vehicle = vehicle or load_vehicle(trip.vehicle)
    stall_map = load_stall_map(trip.map, skips) if trip.map is not None else None
    fixes = read_nmea_log(trip.gps, skips)
    pipe = Pipeline(
        vehicle,
        stall_map,
        detect_params=detect_params,
        emit=emit,
        keep_results=keep_results,
        seq_start=seq_start,
    )
    messages: list[dict] = []
    for kind, item in interleave(read_can_log(trip.radar, skips, fast=fast_can), fixes, progress):
        if kind == "fixes":
            messages.extend(pipe.push_fixes(item))
        else:
            messages.extend(pipe.push_frames(item))
    messages.extend(pipe.close())
    front = pipe.front
    skips.merge(front.stats.skips)
    duration = float(fixes.t_utc[-1] - fixes.t_utc[0]) if len(fixes) > 1 else 0.0
    return ReplayResult(
        messages=messages,
        skips=skips,
        frames=front.stats.frames,
        detections=front.stats.detections,
        projected=front.stats.projected,
        fixes=front.stats.fixes,
        duration_s=duration,
        pipeline=pipe,
    )


def interleave(
    batches: Iterable[FrameBatch], fixes: Fixes, progress: Callable[[int], None] | None = None
) -> Iterator[tuple[str, FrameBatch | Fixes]]:
    """("frames", batch) and ("fixes", fixes) items in the order a live bus and receiver
    would have delivered them: the fixes up to GPS_LEAD_S ahead of the frames, the frames
    in slices of about a second (the rest of the fixes at the end). ``progress`` is told
    the frames read so far after each log batch."""
    key = fixes_time_key(fixes) if len(fixes) else None
    if key is not None and np.any(np.diff(key) < 0):
        order = np.argsort(key, kind="stable")
        fixes, key = fixes.take(order), key[order]
    pushed = 0

    def fixes_until(t: float):
        nonlocal pushed
        if key is None:
            return None
        end = int(np.searchsorted(key, t, side="right"))
        if end <= pushed:
            return None
        part = fixes.take(slice(pushed, end))
        pushed = end
        return part

    frames = 0
    for batch in batches:
        # Within a big batch the frames are pushed in slices of about a second, so that
        # the pipeline sees the same interleaving as a live bus.
        edges = np.searchsorted(batch.t, np.arange(batch.t[0], batch.t[-1] + 1.0, 1.0))
        edges = np.unique(np.concatenate([edges, [len(batch)]]))
        start = 0
        for end in edges:
            if end <= start:
                continue
            part = batch.take(slice(start, int(end)))
            f = fixes_until(float(part.t[-1]) + GPS_LEAD_S)
            if f is not None:
                yield "fixes", f
            yield "frames", part
            start = int(end)
        frames += len(batch)
        if progress is not None:
            progress(frames)
    f = fixes_until(np.inf)
    if f is not None:
        yield "fixes", f


def fixes_time_key(fixes: Fixes) -> np.ndarray:
    """Receive-time order of fixes (host time, else the fix's UTC time)."""
    return np.where(np.isnan(fixes.t_host), fixes.t_utc, fixes.t_host)
