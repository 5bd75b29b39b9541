"""The study's trips: simulated (or given), replayed once, kept with everything known of them.

Each trip is replayed once through the real pipeline with ``keep_results``; the analyses
then re-run the detector (``detect_segment``) on the kept segments with other parameters
instead of decoding the CAN log again. For a simulated trip the simulator is run again in
memory (it is deterministic and takes a fraction of a second): that gives the exact
parked cars (their footprints, not just their stalls) and the GPS receiver's true error
along the trip, which the step-one criterion needs to place clusters against cars.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import agent.lab.sim
from agent.car.detect.occupancy import SegmentResult, detect_segment
from agent.car.points import Segment
from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.lab.sim.scenes import SceneOptions
from agent.lab.sim.trip import simulate
from agent.lab.sim.world import is_vehicle, rect_corners
from agent.lab.sim.writer import FILES, write_trip
from agent.lab.truth import Truth, load_truth
from agent.model.errors import SkipCounter
from agent.model.stallmap import StallMapUtm, load_stall_map
from agent.model.vehicle import VehicleConfig

OFF_STREET = "off-street"
ON_STREET = "on-street"
SETTINGS = (OFF_STREET, ON_STREET)
MPH = 0.44704  # m/s per mile per hour

# The simulated places and what they stand for in the paper.
SCENE_SETTING = {"pilot": OFF_STREET, "lot": OFF_STREET, "street": ON_STREET}


@dataclass(frozen=True)
class TripSpec:
    """One simulated trip to make: a scene, a seed, and its role in the study."""

    scene: str
    seed: int
    role: str  # "train" | "test"
    stalls: int | None = None  # the scene's own number when None

    @property
    def name(self) -> str:
        extra = f"-n{self.stalls}" if self.stalls else ""
        return f"{self.role}-{self.scene}{extra}-s{self.seed}"


@dataclass
class CarTruth:
    """The parked cars of a trip, in the trip's UTM plane (the true frame, no GPS bias)."""

    stall_ids: list[str]
    center_xy: np.ndarray  # (n, 2)
    corners_xy: np.ndarray  # (n, 4, 2) footprints
    t_on: np.ndarray  # (n,) present from (UTC s) ...
    t_off: np.ndarray  # ... until
    exact: bool  # True: the simulator's cars; False: centres of the occupied stalls

    def present(self, t0: float, t1: float) -> np.ndarray:
        mid = 0.5 * (t0 + t1)
        return (self.t_on <= mid) & (mid < self.t_off)


@dataclass
class SegmentRecord:
    trip: str
    setting: str
    role: str
    index: int
    segment: Segment
    result: SegmentResult  # the detector with the study's base parameters
    speed_mph: float  # mean speed while moving

    @property
    def key(self) -> str:
        return f"{self.trip}#{self.index}"


@dataclass
class StudyTrip:
    name: str
    path: Path
    setting: str
    role: str
    vehicle: VehicleConfig
    stall_map: StallMapUtm | None
    truth: Truth | None
    kinds: dict[str, str]
    segments: list[SegmentRecord] = field(default_factory=list)
    cars: CarTruth | None = None
    # the GPS receiver's position error along the trip (simulated trips only)
    gps_error: GpsError | None = None
    scene: str | None = None
    seed: int | None = None
    replay_s: float = 0.0
    params: object = None  # the DetectParams the kept results were made with

    def detect(self, rec: SegmentRecord, params) -> SegmentResult:
        """The detector on a kept segment; the kept result where the parameters are those
        of the replay."""
        if params == self.params:
            return rec.result

        return detect_segment(rec.segment, self.vehicle, self.stall_map, params)


def moving_speed_mph(segment: Segment, min_mps: float = 1.0) -> float:
    """Mean speed over the segment's fixes while the probe moved (a stop at a stop sign is
    not driving speed), in mph as the paper reports it."""
    v = np.asarray(segment.poses.speed_mps, float)
    moving = v[np.isfinite(v) & (v >= min_mps)]
    if moving.size == 0:
        return float(np.nanmean(v) / MPH) if v.size else float("nan")
    return float(moving.mean() / MPH)


def setting_of_kinds(kinds: list[str]) -> str:
    """On-street where most stalls are parallel (kerbside), else off-street (a lot)."""
    if not kinds:
        return OFF_STREET
    par = sum(k == "parallel" for k in kinds)
    return ON_STREET if par > len(kinds) / 2 else OFF_STREET


# ------------------------------------------------------------------ simulation


def _scene_options(spec: TripSpec):
    return SceneOptions(seed=spec.seed, stalls=spec.stalls)


def _simulator_digest() -> str:
    """A digest of the simulator's source: a cached trip from another simulator is stale."""
    import hashlib

    h = hashlib.sha256()
    for f in sorted(Path(agent.lab.sim.__file__).parent.glob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _cache_key(spec: TripSpec) -> dict:
    return {
        "scene": spec.scene,
        "seed": spec.seed,
        "stalls": spec.stalls,
        "simulator": _simulator_digest(),
    }


def simulate_spec(spec: TripSpec, out_dir: Path):
    """Simulates the trip in memory and writes its directory unless an identical one is
    already there (same scene, seed, options and simulator version). Returns SimResult."""
    res = simulate(spec.scene, _scene_options(spec))
    key_file = out_dir / ".study-key.json"
    key = _cache_key(spec)
    cached = (
        key_file.is_file()
        and all((out_dir / f).is_file() for f in FILES)
        and json.loads(key_file.read_text()) == key
    )
    if not cached:
        res.sizes = write_trip(out_dir, res.scene, res.frames, res.gps.lines, res.passed, res.meta)
        key_file.write_text(json.dumps(key) + "\n")
    return res


def cars_from_scene(scene) -> CarTruth:
    o = scene.objects
    sel = np.flatnonzero(is_vehicle(o.kind) & (o.stall >= 0))  # motorcycles, trucks too
    corners = rect_corners(
        o.cx_m[sel], o.cy_m[sel], o.heading_rad[sel], o.length_m[sel], o.width_m[sel]
    )
    return CarTruth(
        stall_ids=[scene.stalls[int(i)].id for i in o.stall[sel]],
        center_xy=np.column_stack([o.cx_m[sel], o.cy_m[sel]]),
        corners_xy=np.asarray(corners).reshape(-1, 4, 2),
        t_on=o.t_on[sel].astype(float),
        t_off=o.t_off[sel].astype(float),
        exact=True,
    )


@dataclass
class GpsError:
    """The receiver's position error (reported antenna position minus the true one) per
    fix, interpolated in time. Subtracting it from a projected point puts the point where
    the true pose would have put it (the heading's own error, a fraction of a degree, is
    left). A class rather than a closure, so that a trip can cross a process boundary."""

    t: np.ndarray
    ex_m: np.ndarray
    ey_m: np.ndarray

    def __call__(self, tq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tq = np.asarray(tq, float)
        return np.interp(tq, self.t, self.ex_m), np.interp(tq, self.t, self.ey_m)


def gps_error_from_sim(res) -> GpsError:
    g = res.gps
    veh = res.scene.vehicle
    ok = np.asarray(g.valid, bool)
    t = np.asarray(g.t_utc, float)[ok]
    x, y, h, _, _ = res.scene.trajectory.at(t)
    c, s = np.cos(h), np.sin(h)
    ax = x + c * veh.antenna_x_m - s * veh.antenna_y_m
    ay = y + s * veh.antenna_x_m + c * veh.antenna_y_m
    rx, ry = res.scene.proj.forward(np.asarray(g.lat_deg)[ok], np.asarray(g.lon_deg)[ok])
    return GpsError(t, np.asarray(rx) - ax, np.asarray(ry) - ay)


def cars_from_stalls(stall_map: StallMapUtm, truth: Truth) -> CarTruth:
    """Without the simulator: a car at the centre of every stall that truth says is
    occupied (for the whole trip; stalls with intervals get them as presence)."""
    ids, cen, cor, t_on, t_off = [], [], [], [], []
    for i, sid in enumerate(stall_map.ids):
        spans = truth.intervals.get(sid)
        if spans is None:
            spans = [(-1e12, 1e12)] if truth.occupied.get(sid) else []
        poly = np.asarray(stall_map.polygons_m[i], float)
        for a, b in spans:
            ids.append(sid)
            cen.append(stall_map.centers_m[i])
            cor.append(poly[:4] if poly.shape[0] >= 4 else np.resize(poly, (4, 2)))
            t_on.append(a)
            t_off.append(b)
    return CarTruth(
        ids,
        np.asarray(cen, float).reshape(-1, 2),
        np.asarray(cor, float).reshape(-1, 4, 2),
        np.asarray(t_on, float),
        np.asarray(t_off, float),
        exact=False,
    )


# ------------------------------------------------------------------ replay


def load_trip(
    path: Path,
    role: str | None = None,
    setting: str | None = None,
    sim=None,
    detect_params=None,
) -> StudyTrip:
    """Replays a trip directory once (keeping each segment and its detector result) and
    gathers its map, truth and, where known, the exact cars and GPS error."""
    files = find_trip(path)
    t0 = time.monotonic()
    rr = replay_trip(files, keep_results=True, detect_params=detect_params)
    replay_s = time.monotonic() - t0
    pipe = rr.pipeline
    proj = pipe.front.projection
    stall_map = None
    kinds: dict[str, str] = {}
    if files.map is not None and proj is not None:
        m = load_stall_map(files.map, SkipCounter())
        kinds = m.kind_by_id()
        stall_map = m.to_utm(proj)
    truth = load_truth(files.truth) if files.truth is not None else None
    meta = {}
    sim_json = Path(path) / "simulation.json"
    if sim_json.is_file():
        try:
            meta = json.loads(sim_json.read_text())
        except (OSError, json.JSONDecodeError):
            meta = {}
    scene = meta.get("scene")
    if setting is None:
        setting = SCENE_SETTING.get(scene) or setting_of_kinds(list(kinds.values()))
    if role is None:
        role = "train" if scene == "pilot" else "test"
    trip = StudyTrip(
        name=files.name,
        path=Path(path),
        setting=setting,
        role=role,
        vehicle=pipe.processor.vehicle,
        stall_map=stall_map,
        truth=truth,
        kinds=kinds,
        scene=scene,
        seed=meta.get("seed"),
        replay_s=replay_s,
        params=pipe.processor.detect_params,
    )
    if sim is not None and proj is not None and sim.scene.proj.epsg == proj.epsg:
        trip.cars = cars_from_scene(sim.scene)
        trip.gps_error = gps_error_from_sim(sim)
    elif stall_map is not None and truth is not None:
        trip.cars = cars_from_stalls(stall_map, truth)
    for i, (seg, result, _msg) in enumerate(pipe.results):
        trip.segments.append(
            SegmentRecord(trip.name, setting, role, i, seg, result, moving_speed_mph(seg))
        )
    return trip


def segment_message(rec: SegmentRecord, result: SegmentResult | None = None) -> dict:
    """The parts of an occupancy message that evaluate_messages reads."""
    res = result if result is not None else rec.result
    return {
        "seq": rec.index + 1,
        "segment": {"id": rec.key, "t_start": rec.segment.t_start, "t_end": rec.segment.t_end},
        "stalls": [{"id": s.id, "occupied": bool(s.occupied)} for s in res.stalls],
    }
