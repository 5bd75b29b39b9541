"""A straightforward baseline pipeline, for the bench to compare the agent with (issue 4 b).

What one writes first, with the libraries the seed paper's approach suggests:

- radar: python-can's ``can.LogReader`` yields one ``can.Message`` per frame, and cantools
  decodes every frame of the radar's object list (``Database.decode_message``, physical
  values); the measurement cycles are assembled in Python, frame by frame: a cycle per
  ``Obj_0_Status``, its ``Obj_1_General`` objects up to ``NofObjects``, ``Obj_2_Quality``
  joined to them by object ID, the cycle closed by its sensor's next status;
- GPS: ``pynmea2.parse`` per line (checksums checked), an epoch's RMC and GGA paired by
  their time field, the fix valid with RMC status A and GGA quality 1..6;
- detection: the agent's ``detect_segment``, with scikit-learn's
  ``MeanShift(bandwidth, seeds, bin_seeding=False, cluster_all=True)`` (the detector's cell
  seeds) in place of agent.car.detect.meanshift, and a C-SVC ``SVC(kernel='linear')`` fitted
  on every point of the two clusters in place of the nu-SVC on the 150 points nearest the gap.

Everything in between is the agent's own, so that segmenting and matching mean the same:
the decoded detections go into the agent's FrontEnd in place of its vectorised decoder (the
front end's ``decoder`` is handed a per-frame one), the pynmea2 fixes into the agent's
driver (agent.car.driver, which schedules them as it does the agent's), and the segments
through the agent's SegmentProcessor. What differs is how frames and sentences are read
and decoded and the two statistical steps: what issue 4 compares.

The baseline can be capped: ``max_wall_s`` stops reading once that much processing (CPU)
time has passed; the open segment is closed and processed, and the speed is the GPS time covered
over the processing time (the bench says "first X s of the trip, extrapolated").
"""

from __future__ import annotations

import dataclasses
import re
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

import agent.car.detect.occupancy  # noqa: F401 - the detection's modules, before any clock
from agent.car.can_frames import FrameBatch, frame_key
from agent.car.detect.params import DetectParams
from agent.car.driver import Driver
from agent.car.gps.fixes import Fixes
from agent.car.radar.detections import DYNPROP_UNKNOWN, Detections
from agent.car.radar.profile import KIND_GENERAL, KIND_QUALITY, KIND_STATUS, prob_exist_from_class
from agent.car.trip import TripFiles, find_trip
from agent.lab.bench.memory import peak_rss_kb
from agent.model.errors import SkipCounter
from agent.model.vehicle import load_vehicle

_PREFIX = re.compile(r"\s*\(\s*(\d+(?:\.\d*)?)\s*\)\s*")
_KIND_STATUS, _KIND_GENERAL, _KIND_QUALITY = 0, 1, 2
_GENERAL = (
    ("ID", "obj_id"),
    ("DistLong", "dist_long_m"),
    ("DistLat", "dist_lat_m"),
    ("VrelLong", "vrel_long_mps"),
    ("VrelLat", "vrel_lat_mps"),
    ("DynProp", "dyn_prop"),
    ("RCS", "rcs_dbsm"),
)


@dataclass
class BaselineResult:
    messages: list[dict]
    frames: int
    detections: int
    fixes: int
    trip_s: float  # the whole trip's span on the GPS clock
    covered_s: float  # the GPS time processed (less than trip_s when capped)
    capped: bool
    elapsed_s: float  # CPU time of the process
    wall_s: float = 0.0
    meanshift_calls: int = 0
    skips: SkipCounter = field(default_factory=SkipCounter)


# -- radar ---------------------------------------------------------------------------------


class FrameDecoder:
    """Per-frame decoding with cantools and cycle assembly in Python. It stands in for
    agent.car.radar.decoder.RadarDecoder inside the FrontEnd (same push/flush/skips)."""

    def __init__(self, profile):
        self.db = profile.db
        self.skips = SkipCounter()
        self.cycles = 0
        kinds = {
            KIND_STATUS: _KIND_STATUS,
            KIND_GENERAL: _KIND_GENERAL,
            KIND_QUALITY: _KIND_QUALITY,
        }
        # can id -> (sensor, kind, {our name: DBC signal name})
        self.ids: dict[int, tuple[int, int, dict[str, str]]] = {}
        for s, per in profile.conti.items():
            for kind, (cid, lay) in per.items():
                if kind in kinds:
                    names = {k: f.name for k, f in lay.fields.items()}
                    self.ids[cid] = (s, kinds[kind], names)
        self._open: dict[int, dict] = {}  # sensor -> open cycle
        self._rows: list[tuple] = []  # closed cycles' detections

    def push(self, batch) -> Detections:
        for t, cid, dlc, data in zip(
            batch.t.tolist(), batch.can_id.tolist(), batch.dlc.tolist(), batch.data, strict=True
        ):
            self.frame(t, cid, bytes(data[:dlc]))
        return self._take()

    def flush(self) -> Detections:
        for s in sorted(self._open):
            self._close(self._open[s])
        self._open = {}
        return self._take()

    def frame(self, t: float, cid: int, data: bytes) -> None:
        what = self.ids.get(cid)
        if what is None:
            return
        s, kind, names = what
        try:
            sig = self.db.decode_message(cid, data, decode_choices=False)
        except Exception:  # noqa: BLE001 - a frame cantools cannot decode is skipped
            self.skips.skip("frame cantools cannot decode")
            return
        if kind == _KIND_STATUS:
            if s in self._open:
                self._close(self._open[s])
            self._open[s] = {"t": t, "s": s, "nof": int(sig[names["NofObjects"]]), "obj": []}
            return
        cyc = self._open.get(s)
        if cyc is None:
            self.skips.skip("object frame without an open cycle")
            return
        if kind == _KIND_GENERAL:
            if len(cyc["obj"]) < cyc["nof"]:
                cyc["obj"].append({ours: sig[dbc] for ours, dbc in names.items()})
        elif "ProbOfExist" in names:
            oid = sig[names["ID"]]
            for o in cyc["obj"]:
                if o["ID"] == oid and "prob" not in o:
                    o["prob"] = sig[names["ProbOfExist"]]

    def _close(self, cyc: dict) -> None:
        self.cycles += 1
        for o in cyc["obj"]:
            prob = float(prob_exist_from_class(o["prob"])) if "prob" in o else np.nan
            row = [cyc["t"], cyc["s"]]
            for name, _ in _GENERAL:
                v = o.get(name)
                row.append(np.nan if v is None else float(v))
            row.append(prob)
            self._rows.append(tuple(row))

    def _take(self) -> Detections:
        if not self._rows:
            return Detections.empty()
        a = np.array(self._rows, np.float64)
        self._rows = []
        cols = {name: a[:, 2 + i] for i, (_, name) in enumerate(_GENERAL)}
        dyn = cols.pop("dyn_prop")
        return Detections(
            t=a[:, 0],
            sensor=a[:, 1].astype(np.int16),
            obj_id=np.nan_to_num(cols.pop("obj_id"), nan=-1).astype(np.int16),
            dist_long_m=cols["dist_long_m"],
            dist_lat_m=cols["dist_lat_m"],
            vrel_long_mps=cols["vrel_long_mps"],
            vrel_lat_mps=cols["vrel_lat_mps"],
            dyn_prop=np.nan_to_num(dyn, nan=DYNPROP_UNKNOWN).astype(np.int8),
            rcs_dbsm=cols["rcs_dbsm"],
            prob_exist=a[:, -1],
        )


def iter_frames(path):
    """(t, can id, payload) per frame, straight from python-can's LogReader; the id as a
    FrameBatch id (a 29-bit one with CAN_EFF_FLAG)."""
    import can

    with can.LogReader(str(path)) as reader:
        for msg in reader:
            if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
                continue
            yield msg.timestamp, frame_key(msg.arbitration_id, msg.is_extended_id), bytes(msg.data)


# -- GPS -----------------------------------------------------------------------------------


def iter_fixes(path):
    """Fixes, one per epoch, as rows (t_utc, t_host, lat, lon, speed, course, quality,
    hdop), parsing each line with pynmea2."""
    import pynmea2

    ep: dict | None = None

    def done(e: dict):
        rmc, gga = e.get("RMC"), e.get("GGA")
        try:
            if rmc is None or rmc.status != "A" or getattr(rmc, "mode_indicator", "") == "N":
                return None
            if gga is not None and gga.gps_qual not in range(1, 7):
                return None
            if not (rmc.lat and rmc.lon) or rmc.datestamp is None or rmc.timestamp is None:
                return None
            t = datetime.combine(rmc.datestamp, rmc.timestamp).replace(tzinfo=UTC).timestamp()
            q = gga.gps_qual if gga is not None else 0
            hdop = _f(gga.horizontal_dil) if gga is not None else np.nan
            lat, lon = float(rmc.latitude), float(rmc.longitude)
        except (TypeError, ValueError, AttributeError):
            return None
        speed = _f(rmc.spd_over_grnd) * 1852.0 / 3600.0
        return (t, e["t_host"], lat, lon, speed, _f(rmc.true_course), q, hdop)

    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            t_host = np.nan
            m = _PREFIX.match(line)
            if m:
                t_host = float(m.group(1))
                line = line[m.end() :]
            try:
                msg = pynmea2.parse(line.strip(), check=True)
            except (pynmea2.ParseError, ValueError, AttributeError, TypeError):
                continue
            kind = getattr(msg, "sentence_type", None)
            if kind not in ("RMC", "GGA") or not msg.data:
                continue
            key = msg.data[0]
            if ep is not None and ep["key"] != key:
                row = done(ep)
                if row is not None:
                    yield row
                ep = None
            if ep is None:
                ep = {"key": key, "t_host": t_host}
            ep.setdefault(kind, msg)
    if ep is not None:
        row = done(ep)
        if row is not None:
            yield row


def _f(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return np.nan


def _fixes(rows: list[tuple]) -> Fixes:
    a = np.array(rows, np.float64).reshape(-1, 8)
    nan = np.full(len(a), np.nan)
    return Fixes(
        t_utc=a[:, 0],
        t_host=a[:, 1],
        lat_deg=a[:, 2],
        lon_deg=a[:, 3],
        speed_mps=a[:, 4],
        course_deg=a[:, 5],
        heading_deg=nan,
        quality=a[:, 6].astype(np.int8),
        hdop=a[:, 7],
    )


# -- detection with scikit-learn -----------------------------------------------------------


class SklearnMeanShift:
    """agent.car.detect.meanshift.mean_shift's signature, scikit-learn's MeanShift inside."""

    def __init__(self):
        self.calls = 0

    def __call__(self, X: np.ndarray, bandwidth: float, seeds: np.ndarray | None = None):
        from sklearn.cluster import MeanShift

        self.calls += 1
        ms = MeanShift(bandwidth=bandwidth, seeds=seeds, bin_seeding=False, cluster_all=True)
        ms.fit(X)
        return ms.labels_, ms.cluster_centers_


def baseline_params(params=None):
    """The detector's parameters with the SVM step made the plain one: C-SVC on every point
    of the two clusters, fitted with the estimator's own ``fit`` (input validation and
    all)."""
    params = params or DetectParams()
    return dataclasses.replace(
        params,
        margins=dataclasses.replace(
            params.margins, svm_nu=0.0, svm_max_points=1 << 30, svm_fast_fit=False
        ),
    )


# -- the pipeline --------------------------------------------------------------------------


def replay_baseline(
    trip: TripFiles, max_wall_s: float | None = None, max_trip_s: float | None = None
) -> BaselineResult:
    """The baseline's replay of a trip; ``max_wall_s`` caps its CPU time (checked every
    second of driving), ``max_trip_s`` the driving it reads (from the first frame)."""
    # (c) here: agent.lab.bench.stage_times times these two by swapping the modules' names
    from agent.car.pipeline import Pipeline
    from agent.model.stallmap import load_stall_map

    t_start = time.perf_counter()
    c_start = time.process_time()
    skips = SkipCounter()
    vehicle = load_vehicle(trip.vehicle)
    stall_map = load_stall_map(trip.map, skips) if trip.map is not None else None
    messages: list[dict] = []
    ms = SklearnMeanShift()
    pipe = Pipeline(vehicle, stall_map, detect_params=baseline_params(), mean_shift=ms)
    # The agent's front end, with the per-frame decoder in place of its own.
    pipe.front.decoder = FrameDecoder(pipe.front.profile)
    driver = Driver(pipe.front)
    fix_rows = iter_fixes(trip.gps)
    pending: list[tuple] = []  # one fix read ahead
    first_fix: list[float] = []
    last_fix = [np.nan]
    exhausted = [False]

    def fixes_until(t: float) -> None:
        """Hands the driver the fixes received up to ``t``, as a receiver would have."""
        rows = []
        while not exhausted[0]:
            if not pending:
                nxt = next(fix_rows, None)
                if nxt is None:
                    exhausted[0] = True
                    break
                pending.append(nxt)
            row = pending[0]
            key = row[1] if np.isfinite(row[1]) else row[0]
            if key > t:
                break
            rows.append(pending.pop())
        if rows:
            if not first_fix:
                first_fix.append(rows[0][0])
            last_fix[0] = rows[-1][0]
            key = rows[-1][1] if np.isfinite(rows[-1][1]) else rows[-1][0]
            messages.extend(pipe.process(driver.fixes(_fixes(rows), now=min(key, t))))

    capped = False
    frames: list[tuple] = []
    slice_end = None
    for t, cid, data in iter_frames(trip.radar):
        if slice_end is None:
            slice_end = t + 1.0
            t_first = t
        if max_trip_s is not None and t - t_first > max_trip_s:
            capped = True
        if t >= slice_end or capped:
            fixes_until(frames[-1][0])
            messages.extend(pipe.process(driver.frames(_batch(FrameBatch, frames))))
            frames = []
            slice_end = t + 1.0
            if capped or (max_wall_s is not None and time.process_time() - c_start > max_wall_s):
                capped = True
                break
        frames.append((t, cid, data))
    if frames and not capped:
        fixes_until(frames[-1][0])
        messages.extend(pipe.process(driver.frames(_batch(FrameBatch, frames))))
    if not capped:
        fixes_until(np.inf)
    messages.extend(pipe.process(driver.close()))
    elapsed = time.process_time() - c_start
    wall = time.perf_counter() - t_start
    front = pipe.front
    covered = float(last_fix[0] - first_fix[0]) if first_fix else 0.0
    if capped:
        trip_s = _trip_span(trip)
    else:
        trip_s = covered
    return BaselineResult(
        messages=messages,
        frames=front.stats.frames,
        detections=front.stats.detections,
        fixes=front.stats.fixes,
        trip_s=trip_s,
        covered_s=covered,
        capped=capped,
        elapsed_s=elapsed,
        wall_s=wall,
        meanshift_calls=ms.calls,
        skips=skips,
    )


def _batch(FrameBatch, frames: list[tuple]):
    t, cid, data = zip(*frames, strict=True)
    return FrameBatch.from_lists(list(t), list(cid), list(data))


def _trip_span(trip: TripFiles) -> float:
    """The trip's GPS span, from the NMEA log (not timed: only for the label)."""
    first = last = None
    for row in iter_fixes(trip.gps):
        if first is None:
            first = row[0]
        last = row[0]
    return 0.0 if first is None else float(last - first)


def stall_states(messages: list[dict]) -> dict[str, bool]:
    """Each stall's last judgement over a run's messages."""
    out: dict[str, bool] = {}
    for m in messages:
        for s in m.get("stalls", []):
            out[s["id"]] = bool(s["occupied"])
    return out


def child(args: dict, emit) -> None:
    """Child task: the baseline on one trip (imports first, not timed)."""
    import can  # noqa: F401 - imported before the clock starts
    import cantools  # noqa: F401
    import pynmea2  # noqa: F401
    import sklearn.cluster  # noqa: F401
    import sklearn.svm  # noqa: F401

    trip = find_trip(args["trip"])
    res = replay_baseline(trip, args.get("max_wall_s"), args.get("max_trip_s"))
    emit(
        {
            "kind": "result",
            "elapsed_s": res.elapsed_s,
            "cpu_s": res.elapsed_s,
            "wall_s": res.wall_s,
            "trip_s": res.trip_s,
            "covered_s": res.covered_s,
            "capped": res.capped,
            "frames": res.frames,
            "detections": res.detections,
            "messages": len(res.messages),
            "meanshift_calls": res.meanshift_calls,
            "stalls": stall_states(res.messages),
            "peak_rss_kb": peak_rss_kb(),
        }
    )
