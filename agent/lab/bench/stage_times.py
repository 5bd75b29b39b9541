"""Section (g): where a replay's time goes, stage by stage (issue 14).

One child replays a trip with every part of the pipeline timed on the child's CPU clock:
reading the radar log, decoding it, parsing the NMEA log, loading the map, projecting the
detections, segmenting, each detection stage (agent.car.detect.stages.STAGES, through
``detect_segment``'s ``on_stage`` hook) and the message. The timers wrap the replay's parts
from outside, in the child only (the car's modules stay as they are); what no timer covers
(the interleaving, the clock sync) is "other". The baseline (agent.lab.bench.baseline) is
timed the same way in its own child, capped like section (b): its read, decode and NMEA
are its own (python-can, cantools, pynmea2), its clustering and gaps scikit-learn's, the
rest the agent's code.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from collections.abc import Callable, Iterator

import agent.car.detect.margins as margins
from agent.car import pipeline, replay
from agent.car.detect import occupancy
from agent.car.detect.stages import STAGES
from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.lab.bench import baseline as base
from agent.lab.bench.proc import run_task
from agent.model import stallmap

# the rows of the table, in pipeline order (detection stages go between segment and message)
FRONT = ("setup", "read", "decode", "nmea", "map", "track", "project", "segment")
BACK = ("message", "other")


class StageClock:
    """Seconds of CPU per stage name, summed over the run."""

    def __init__(self, clock: Callable[[], float] = time.process_time):
        self.clock = clock
        self.s: dict[str, float] = defaultdict(float)
        self.segments = 0
        self.points = 0

    def add(self, name: str, seconds: float) -> None:
        self.s[name] += seconds

    def wrap(self, name: str, fn: Callable) -> Callable:
        clock, s = self.clock, self.s

        def timed(*a, **k):
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                s[name] += clock() - t0

        return timed

    def iterate(self, name: str, it: Iterator) -> Iterator:
        """``it``'s items, the time spent producing each counted under ``name``."""
        clock, s = self.clock, self.s
        while True:
            t0 = clock()
            try:
                item = next(it)
            except StopIteration:
                s[name] += clock() - t0
                return
            s[name] += clock() - t0
            yield item


@contextlib.contextmanager
def _patched(obj, name: str, value) -> Iterator[None]:
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


@contextlib.contextmanager
def instrumented(sc: StageClock, baseline: bool = False) -> Iterator[None]:
    """The pipeline's parts timed into ``sc`` while inside (class and module attributes are
    swapped back at exit)."""
    detect = occupancy.detect_segment
    seg_cls = pipeline.Segmenter

    def timed_detect(segment, *a, **k):
        sc.segments += 1
        sc.points += len(segment.points)
        return detect(segment, *a, on_stage=sc.add, clock=sc.clock, **k)

    class TimedSegmenter(seg_cls):
        push_points = sc.wrap("segment", seg_cls.push_points)
        push_poses = sc.wrap("segment", seg_cls.push_poses)
        pop_ready = sc.wrap("segment", seg_cls.pop_ready)
        close = sc.wrap("segment", seg_cls.close)

    proc = pipeline.SegmentProcessor.process_with_result

    def timed_process(self, segment, projection):
        # the message row: the whole call less the detection's stages, timed inside it
        before = sum(v for k, v in sc.s.items() if k not in FRONT and k not in BACK)
        t0 = sc.clock()
        out = proc(self, segment, projection)
        inside = sum(v for k, v in sc.s.items() if k not in FRONT and k not in BACK) - before
        sc.add("message", sc.clock() - t0 - inside)
        return out

    track_cls = pipeline.PoseTrack

    class TimedTrack(track_cls):
        extend = sc.wrap("track", track_cls.extend)

    with contextlib.ExitStack() as stack:
        enter = stack.enter_context
        # setup: the vehicle file's radar profiles (the DBC), decoders, parser
        enter(_patched(pipeline, "Pipeline", sc.wrap("setup", pipeline.Pipeline)))
        enter(_patched(replay, "Pipeline", sc.wrap("setup", replay.Pipeline)))
        enter(_patched(pipeline, "PoseTrack", TimedTrack))
        enter(_patched(occupancy, "detect_segment", timed_detect))
        enter(_patched(pipeline, "Segmenter", TimedSegmenter))
        enter(_patched(pipeline.SegmentProcessor, "process_with_result", timed_process))
        enter(
            _patched(pipeline.FrontEnd, "_project", sc.wrap("project", pipeline.FrontEnd._project))
        )
        if baseline:
            dec = base.FrameDecoder

            class TimedFrameDecoder(dec):
                push = sc.wrap("decode", dec.push)
                flush = sc.wrap("decode", dec.flush)

            frames, fixes = base.iter_frames, base.iter_fixes
            enter(_patched(base, "FrameDecoder", TimedFrameDecoder))
            enter(_patched(base, "iter_frames", lambda p: sc.iterate("read", frames(p))))
            enter(_patched(base, "iter_fixes", lambda p: sc.iterate("nmea", fixes(p))))
            # replay_baseline imports load_stall_map at its call: the module's attribute
            enter(_patched(stallmap, "load_stall_map", sc.wrap("map", stallmap.load_stall_map)))
        else:
            dec = pipeline.BusDecoders

            class TimedDecoders(dec):
                push = sc.wrap("decode", dec.push)
                flush = sc.wrap("decode", dec.flush)

            parser = pipeline.NmeaParser

            class TimedParser(parser):
                feed = sc.wrap("nmea", parser.feed)
                flush = sc.wrap("nmea", parser.flush)

            read = replay.read_can_log
            lines = replay.iter_nmea_lines
            enter(_patched(pipeline, "BusDecoders", TimedDecoders))
            enter(_patched(pipeline, "NmeaParser", TimedParser))
            enter(
                _patched(replay, "read_can_log", lambda *a, **k: sc.iterate("read", read(*a, **k)))
            )
            # the log's lines as read (the driver hands them to the parser, timed above)
            enter(
                _patched(
                    replay, "iter_nmea_lines", lambda *a, **k: sc.iterate("nmea", lines(*a, **k))
                )
            )
            enter(_patched(replay, "load_stall_map", sc.wrap("map", replay.load_stall_map)))
        yield


def _counts(trip) -> dict:
    """NMEA lines of the trip (outside the clock)."""
    import gzip

    p = trip.gps
    opener = gzip.open if str(p).endswith(".gz") else open
    with opener(p, "rb") as f:
        return {"nmea_lines": sum(1 for _ in f)}


def child(args: dict, emit) -> None:
    """Child task: one timed replay of a trip, the agent's or (``baseline``) the baseline's."""
    margins.preload()  # scikit-learn before the clock, as section (b) does
    trip = find_trip(args["trip"])
    sc = StageClock()
    is_base = bool(args.get("baseline"))
    if is_base:
        import can  # noqa: F401
        import cantools  # noqa: F401
        import pynmea2  # noqa: F401
        import sklearn.cluster  # noqa: F401
    with instrumented(sc, baseline=is_base):
        c0 = time.process_time()
        if is_base:
            res = base.replay_baseline(trip, args.get("max_wall_s"), args.get("max_trip_s"))
            covered, capped = res.covered_s, res.capped
        else:
            res = replay_trip(trip)
            covered, capped = res.duration_s, False
        total = time.process_time() - c0
    sc.add("other", total - sum(sc.s.values()))
    emit(
        {
            "kind": "result",
            "stages_s": dict(sc.s),
            "total_s": total,
            "segments": sc.segments,
            "points": sc.points,
            "frames": res.frames,
            "detections": res.detections,
            "covered_s": covered,
            "capped": capped,
            **_counts(trip),
        }
    )


def run(trip, settings, baseline: bool = False, max_wall_s=None, max_trip_s=None) -> dict:
    args = {
        "trip": str(trip),
        "baseline": baseline,
        "max_wall_s": max_wall_s,
        "max_trip_s": max_trip_s,
    }
    return run_task("stages", args, settings)


def detection_stage_names() -> list[str]:
    return [s.__name__ for s in STAGES]


def rows(result: dict) -> list[str]:
    """The table's row names for a result, in pipeline order."""
    return [*FRONT, *detection_stage_names(), *BACK]
