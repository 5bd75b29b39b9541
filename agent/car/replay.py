"""The offline source: a trip's two logs merged into the order a live bus and receiver
would have delivered them (by host receive time), and run through the same driver as the
live daemon (agent.car.driver): the NMEA lines go to its parser with their receive times
as a serial reader hands them over."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.car.can_frames import CAN_EFF_FLAG, FrameBatch
from agent.car.driver import Driver
from agent.car.driver import fixes_time_key as fixes_time_key  # the lab's live-load bench
from agent.car.gps.nmea import host_time
from agent.car.io.canlog import R_DAMAGED, R_EMPTY, R_ERROR, R_REMOTE, R_UNREADABLE, read_can_log
from agent.car.io.nmealog import iter_nmea_lines
from agent.car.pipeline import Pipeline
from agent.car.points import Segment
from agent.car.trip import TripFiles
from agent.model.errors import InputError, SkipCounter
from agent.model.stallmap import load_stall_map
from agent.model.vehicle import VehicleConfig, load_vehicle

# A frame received further than this from every line of the NMEA log has a broken time (no
# cold start takes ten minutes): it cannot be placed, and is left out.
RADAR_FAR_S = 600.0
R_RADAR_FAR = "radar: frame time far from every GPS fix"
# Kept off the ends of the span of times that are near some line (where no two lines are
# further apart than twice RADAR_FAR_S): far more than the rounding of |t - line|.
NEAR_MARGIN_S = 1.0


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
    """``emit``: where each message goes as it is made (the replay command's file sink).
    ``seq_source``: where each message's seq comes from (a durable
    agent.model.state.SeqCounter for signed replays); by default seq counts from ``seq_start``."""
    skips = SkipCounter()
    vehicle = vehicle or load_vehicle(trip.vehicle)
    stall_map = load_stall_map(trip.map, skips) if trip.map is not None else None
    pipe = Pipeline(
        vehicle,
        stall_map,
        detect_params=detect_params,
        emit=emit,
        keep_results=keep_results,
        seq_start=seq_start,
        seq_source=seq_source,
    )
    driver = Driver(pipe.front)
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
    for event in trip_events(batches, trip.gps, skips, progress):
        messages.extend(pipe.process(drive(driver, event)))
    if counts["frames"] == 0:
        raise no_frames_error(trip.radar, skips)
    if counts["radar"] == 0:
        raise not_radar_error(trip.radar, counts["frames"], seen_ids, vehicle, pipe.front.profile)
    messages.extend(pipe.process(driver.close()))
    front = pipe.front
    skips.merge(front.stats.skips)
    span = driver.fix_span_utc
    return ReplayResult(
        messages=messages,
        skips=skips,
        frames=front.stats.frames,
        detections=front.stats.detections,
        projected=front.stats.projected,
        fixes=front.stats.fixes,
        duration_s=float(span[1] - span[0]) if span is not None else 0.0,
        pipeline=pipe,
    )


@dataclass(frozen=True)
class Event:
    """What a live source would have handed over at receive time ``t``: frames, or NMEA
    lines (``first_line`` numbers them in the log, for skip reports)."""

    kind: str  # "frames" | "nmea"
    t: float
    frames: FrameBatch | None = None
    lines: list[str] | None = None
    first_line: int = 1
    where: str = ""


def drive(driver: Driver, event: Event) -> list[Segment]:
    """Hands one event to the driver, as the daemon hands over its readers' batches."""
    if event.kind == "frames":
        return driver.frames(event.frames, event.t)
    return driver.nmea(event.lines, event.t, event.where, event.first_line)


def trip_events(
    batches: Iterable[FrameBatch],
    gps: str | Path,
    skips: SkipCounter,
    progress: Callable[[int], None] | None = None,
) -> Iterator[Event]:
    """The radar log's frames and the NMEA log's lines merged by receive time (a line goes
    ahead of the frames received at its time or later). A line without a host prefix is
    taken as received with the line before it (the first ones: before everything). Frames
    far from every line are left out (counted in ``skips``). ``progress`` is told the
    frames read so far after each log batch."""
    where = str(gps)
    lines = list(iter_nmea_lines(gps, skips))
    stamped = np.array([host_time(x) for x in lines], float)
    # Receive order: a line stamped before the one ahead of it arrived with that one.
    at = np.fmax.accumulate(np.where(np.isnan(stamped), -np.inf, stamped)) if lines else stamped
    key = np.sort(stamped[np.isfinite(stamped)])
    near = _near_span(key)
    i = 0  # the next line to hand over

    def lines_until(t: float) -> Iterator[Event]:
        """The lines received by ``t`` (before it, or at it), one event per receive time."""
        nonlocal i
        end = int(np.searchsorted(at, t, side="right"))
        while i < end:
            j = int(np.searchsorted(at, at[i], side="right"))
            yield Event("nmea", float(at[j - 1]), lines=lines[i:j], first_line=i + 1, where=where)
            i = j

    frames = 0
    for batch in batches:
        n_read = len(batch)
        if key.size:
            batch = _near_the_gps(batch, key, skips, near)
        if len(batch):
            t_run = np.maximum.accumulate(batch.t)
            # Where each line waiting falls among the frames: it goes before the first
            # frame received at its time or later.
            base = i
            cut = np.searchsorted(t_run, at[base:], side="left")
            start = 0
            while i < len(lines) and cut[i - base] < len(batch):
                pos = int(cut[i - base])
                if pos > start:
                    yield Event(
                        "frames", float(t_run[pos - 1]), frames=batch.take(slice(start, pos))
                    )
                    start = pos
                yield from lines_until(float(at[i]))
            if start < len(batch):
                yield Event("frames", float(t_run[-1]), frames=batch.take(slice(start, None)))
        frames += n_read
        if progress is not None:
            progress(frames)
    yield from lines_until(np.inf)


def _near_span(key: np.ndarray) -> tuple[float, float] | None:
    """(lo, hi): every time within it is within RADAR_FAR_S of some line of ``key``
    (sorted), when the lines leave no wider gap than twice that; None otherwise."""
    if key.size == 0 or (key.size > 1 and np.diff(key).max() >= 2 * RADAR_FAR_S - NEAR_MARGIN_S):
        return None
    reach = RADAR_FAR_S - NEAR_MARGIN_S
    return float(key[0]) - reach, float(key[-1]) + reach


def _near_the_gps(
    batch: FrameBatch, key: np.ndarray, skips: SkipCounter, span: tuple[float, float] | None
) -> FrameBatch:
    """The frames whose receive time lies within RADAR_FAR_S of some NMEA line's (``key``,
    sorted). A frame far from every line cannot be placed, and in receive order it would
    make the replay hand over every line up to its time at once (a timestamp with an extra
    digit: all of them), leaving none for the frames after it: counted, left out. A batch
    within ``span`` (_near_span) is near as a whole: two reductions instead of a search
    per frame (a 64-slot radar's log has eight times the frames)."""
    if span is not None and span[0] <= float(batch.t.min()) and float(batch.t.max()) <= span[1]:
        return batch  # (a nan time fails the test: the search below counts it)
    i = np.searchsorted(key, batch.t)
    lo = key[np.clip(i - 1, 0, key.size - 1)]
    hi = key[np.clip(i, 0, key.size - 1)]
    with np.errstate(invalid="ignore"):
        near = np.minimum(np.abs(batch.t - lo), np.abs(hi - batch.t)) <= RADAR_FAR_S
    if near.all():
        return batch
    skips.skip(R_RADAR_FAR, n=int((~near).sum()))
    return batch.take(near)


def no_frames_error(path, skips: SkipCounter) -> InputError:
    """A radar log with no frame in it: empty, or every line damaged. Fatal, since nothing
    the trip could say would be true (a trip with no detections reports no stall)."""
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
