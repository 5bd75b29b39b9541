"""The offline source: a trip's files fed through the pipeline in the order a live bus
would have delivered them (radar frames and GPS fixes interleaved by receive time)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from agent.car.can_frames import FrameBatch
from agent.car.gps.fixes import Fixes
from agent.car.io.canlog import read_can_log
from agent.car.io.nmealog import read_nmea_log
from agent.car.pipeline import Pipeline
from agent.car.trip import TripFiles
from agent.model.errors import InputError, SkipCounter
from agent.model.stallmap import load_stall_map
from agent.model.vehicle import VehicleConfig, load_vehicle

# Fixes are pushed this far ahead of the radar frames: a detection needs the fix after it
# to be interpolated, and in a live stream that fix arrives within ~0.1 s.
GPS_LEAD_S = 1.0
# A frame received further than this from every GPS fix of the trip has a broken time (no
# cold start takes ten minutes): it cannot be placed, and is left out.
RADAR_FAR_S = 600.0
R_RADAR_FAR = "radar: frame time far from every GPS fix"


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
    seq_source: Callable[[], int] | None = None,
) -> ReplayResult:
    """``seq_source``: where each message's seq comes from (a durable
    agent.model.state.SeqCounter for signed replays); by default seq counts from ``seq_start``."""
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
        seq_source=seq_source,
    )
    messages: list[dict] = []
    seen_ids: set[int] = set()
    counts = {"frames": 0, "radar": 0}
    radar_ids = list(pipe.front.profile.can_ids())

    def checked(batches: Iterable[FrameBatch]) -> Iterator[FrameBatch]:
        """The log's batches as read, counted; ids seen until the first radar frame."""
        for batch in batches:
            if counts["radar"] == 0:
                counts["radar"] = int(np.isin(batch.can_id, radar_ids).sum())
                if counts["radar"] == 0:
                    seen_ids.update(np.unique(batch.can_id).tolist())
            counts["frames"] += len(batch)
            yield batch

    batches = checked(read_can_log(trip.radar, skips, fast=fast_can))
    for kind, item in interleave(batches, fixes, skips, progress):
        if kind == "fixes":
            messages.extend(pipe.push_fixes(item))
        else:
            messages.extend(pipe.push_frames(item))
    if counts["frames"] == 0:
        raise no_frames_error(trip.radar, skips)
    if counts["radar"] == 0:
        raise not_radar_error(trip.radar, counts["frames"], seen_ids, vehicle, pipe.front.profile)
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
    batches: Iterable[FrameBatch],
    fixes: Fixes,
    skips: SkipCounter | None = None,
    progress: Callable[[int], None] | None = None,
) -> Iterator[tuple[str, FrameBatch | Fixes]]:
    """("frames", batch) and ("fixes", fixes) items in the order a live bus and receiver
    would have delivered them: the fixes up to GPS_LEAD_S ahead of the frames, the frames
    in slices of about a second, the rest of the fixes at the end. Frames far from every
    fix are left out (counted in ``skips``). ``progress`` is told the frames read so far
    after each log batch."""
    skips = skips if skips is not None else SkipCounter()
    key = fixes_time_key(fixes) if len(fixes) else None
    if key is not None and np.any(np.diff(key) < 0):
        order = np.argsort(key, kind="stable")
        fixes, key = fixes.take(order), key[order]
    pushed = 0

    def fixes_until(t: float) -> Fixes | None:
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
        n_read = len(batch)
        if key is not None:
            batch = _near_the_fixes(batch, key, skips)
        if len(batch):
            # Within a big batch the frames are pushed in slices of about a second, so
            # that the pipeline sees the same interleaving as a live bus. (Where the
            # second changes, not an array of every second from the first frame to the
            # last: that one would be as long as the timestamps say, not as the log is.)
            sec = np.floor(batch.t - batch.t[0])
            edges = np.concatenate([np.flatnonzero(np.diff(sec) != 0) + 1, [len(batch)]])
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
        frames += n_read
        if progress is not None:
            progress(frames)
    f = fixes_until(np.inf)
    if f is not None:
        yield "fixes", f


def _near_the_fixes(batch, key: np.ndarray, skips: SkipCounter):
    """The frames whose receive time lies within RADAR_FAR_S of some GPS fix's (the fixes'
    ``key``, sorted). A frame far from every fix cannot be placed, and in the file's order
    it would make the replay push every fix up to its time at once (a timestamp with an
    extra digit: all of them), leaving none for the frames after it: counted, left out."""
    i = np.searchsorted(key, batch.t)
    lo = key[np.clip(i - 1, 0, key.size - 1)]
    hi = key[np.clip(i, 0, key.size - 1)]
    with np.errstate(invalid="ignore"):
        near = np.minimum(np.abs(batch.t - lo), np.abs(hi - batch.t)) <= RADAR_FAR_S
    if near.all():
        return batch
    skips.skip(R_RADAR_FAR, n=int((~near).sum()))
    return batch.take(near)


def fixes_time_key(fixes: Fixes) -> np.ndarray:
    """Receive-time order of fixes (host time, else the fix's UTC time)."""
    return np.where(np.isnan(fixes.t_host), fixes.t_utc, fixes.t_host)


def no_frames_error(path, skips: SkipCounter) -> InputError:
    """A radar log with no frame in it: empty, or every line damaged. Fatal, since nothing
    the trip could say would be true (a trip with no detections reports no stall)."""
    from agent.car.io.canlog import R_DAMAGED, R_EMPTY, R_ERROR, R_REMOTE, R_UNREADABLE

    mine = SkipCounter()  # the radar log's own skips, not the map's or the NMEA log's
    for reason in (R_DAMAGED, R_ERROR, R_REMOTE, R_UNREADABLE):
        if skips.counts.get(reason):
            mine.skip(reason, n=skips.counts[reason])
            mine.examples[reason] = list(skips.examples.get(reason, []))
    if skips.counts.get(R_EMPTY) or not mine.total():
        return InputError(path, "the radar log is empty: no CAN frame to replay")
    line = None
    for ex in skips.examples.get(R_DAMAGED, []):
        head = ex.split(" ", 1)[0]
        if head.rpartition(":")[2].isdigit():
            line = int(head.rpartition(":")[2])
            break
    return InputError(
        path,
        f"no CAN frame could be read ({mine.summary()}); a candump -L line looks like "
        "'(1700000000.123456) can0 60A#0C00220100000000'",
        line=line,
    )


def not_radar_error(path, frames: int, seen_ids: set[int], vehicle, profile) -> InputError:
    """Frames, but none with an id of the vehicle file's radar: the wrong log, or the wrong
    profile or sensor ids in the vehicle file."""
    from agent.car.can_frames import CAN_EFF_FLAG

    def fmt(i: int) -> str:
        return f"{i & ~CAN_EFF_FLAG:08X}" if i & CAN_EFF_FLAG else f"{i:03X}"

    want = sorted(profile.can_ids())
    shown = ", ".join(fmt(i) for i in sorted(seen_ids)[:8]) + (", ..." if len(seen_ids) > 8 else "")
    sensors = ", ".join(str(s.id) for s in vehicle.sensors)
    return InputError(
        path,
        f"none of its {frames} CAN frames has an id of the vehicle file's radar (profile "
        f"'{vehicle.radar.name}', sensors {sensors}: ids {fmt(want[0])}..{fmt(want[-1])}); "
        f"the log has {shown}. Is it the radar bus, and does the vehicle file name the "
        "right profile and sensor ids?",
    )
