"""Many probe cars over hours: several cars pass the same lot and street while parked cars
arrive and leave; their messages are signed, ingested and fused as the service does it,
and the fused map is scored against the truth.

``python -m agent.lab.sim.fleet`` (or ``parkagent fuse --simulate``) prints:

- the measurement model, calibrated first from independent simulated trips of the same
  scenes (``parkagent calibrate``'s counting, written to and read back from a calibration
  file): the rates, the share of misregistered segments and the rates per confidence bin
  of the detector's p_occupied;
- the accuracy of the fused map right after a stall's 1st, 2nd, 3rd, 5th, 10th pass (a
  stall judged occupied when the fused P(occupied) >= 0.5), against the truth when the
  probe passed the stall (its closest approach on the true track), beside the
  single-pass detector's on the same judgements and beside the same fused judgements
  against the truth at the pass's end. The target is judged on the first: a car that
  arrived or left in the minute or two between the probe passing its stall and the pass
  ending (a street has ~1 such change a pass) is no error of the fusion, no sensor saw
  it; how the map ages after its observations is what the freshness table shows;
- freshness: the age of each stall's last observation sampled every minute, and the map's
  accuracy at any moment by that age (the belief relaxing toward the prior).

The world. Each place (the ``lot`` and ``street`` scenes of ``agent.lab.sim.scenes``, with their
background unless ``--no-background``) is built once from the world seed with every stall
holding a vehicle (occupancy 1), which gives each stall a realistically parked car's pose
(off centre, off angle). What is not parked in a mapped stall stays as it is: the hedges,
walls, fences, bushes and poles, the cars of unmapped rows. Each stall then gets hours of
occupied intervals from the scenes' alternating renewal process (``occupancy_intervals``:
the place's occupancy and turnover), and each interval a vehicle of its own (drawn from the
place's mix: cars, long vehicles, motorcycles; kept inside the stall; where the stall held a
motorcycle or a long vehicle, square in its middle), present only during its interval (the
radar model honours t_on / t_off). Cars over a line (which want a free neighbour, and the
base world has none), long vehicles reaching into the next stall and cars past the head line
are the single-trip scenes' only: an arrival here fits its own stall (the truth rule of
agent.lab.sim.stall_truth applies all the same). A pass is the same scene built from the pass's
own seed and start time, whose trajectory (speed, the driver's wander) and traffic (oncoming
cars, pedestrians, a car ahead) are laid on the world's stalls and cars: the scene's route
depends only on the frame and the row length, so it runs down the same aisle or street. The
street's cross traffic is left out (it would cross the world's parked cars); the probe stops
where the pass's own street had its stop sign.

Passes come at random (a Poisson process per place, ``--pass-interval`` minutes apart on
average), each by one of ``--cars`` vehicles, whose seq counts up over its passes. The
trips are simulated and replayed in parallel (``--jobs``), then fused in time order.
"""

from __future__ import annotations

import argparse
import math
import os
import secrets
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from agent.backend.ingest import Ingestor
from agent.backend.service import stall_model_lookup
from agent.backend.store import FusionStore
from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.lab.evaluate import Counts, evaluate_messages, pct
from agent.lab.sim.canbus import BusParams, build_frames
from agent.lab.sim.fleet_options import FleetOptions, add_arguments, options_from_args  # noqa: F401
from agent.lab.sim.gps_model import GpsParams, simulate_gps
from agent.lab.sim.probe import probe_vehicle
from agent.lab.sim.radar_model import RadarParams, RadarSimulator, stalls_passed
from agent.lab.sim.scenes import DEFAULT_T0, SceneOptions, build_scene, occupancy_intervals
from agent.lab.sim.stall_truth import settle_truth, stall_axes
from agent.lab.sim.trip import simulate_to_dir
from agent.lab.sim.vehicles import CAR_CATALOG, VehicleMix, draw_parked
from agent.lab.sim.world import KIND_CAR, StaticObjects, is_vehicle
from agent.lab.sim.writer import write_trip
from agent.lab.truth import Truth, load_truth
from agent.model.auth import sign
from agent.model.belief import BeliefMap
from agent.model.calibration import (
    calibration_from_counts,
    load_calibration,
    merge_counts,
    segment_judgements,
    write_calibration,
)
from agent.model.errors import InputError, SkipCounter
from agent.model.geojson import build_geojson, write_geojson
from agent.model.stallmap import StallMap, load_stall_map

# Places: scene name, the stalls option (lot: per row; street: total), the kind.
PLACES = {
    "lot": {"stalls": 22, "kind": "perpendicular"},
    "street": {"stalls": 40, "kind": "parallel"},
}
PASS_BUCKETS = (1, 2, 3, 5, 10)


@dataclass(frozen=True)
class PassSpec:
    place: str
    index: int
    seed: int
    t0: float
    vehicle_id: str


@dataclass
class PassResult:
    spec: PassSpec
    messages: list[dict]
    passed: list[str]
    t_start: float
    t_end: float
    seconds: float
    # The probe's true track (t, x_m, y_m) every 0.25 s: when it passed each stall.
    track: np.ndarray | None = None


# ------------------------------------------------------------------------ the world

_WORLDS: dict = {}


def _default_t0() -> float:
    return DEFAULT_T0


def build_world(place: str, opt: FleetOptions):
    """The place's scene with hours of arrivals and departures (module docstring)."""
    key = (
        place,
        opt.seed,
        opt.hours,
        opt.turnover_per_h[place],
        opt.occupancy[place],
        opt.background,
    )
    if key in _WORLDS:
        return _WORLDS[key]
    t0 = opt.start_utc if opt.start_utc is not None else _default_t0()
    base = build_scene(
        place,
        SceneOptions(
            seed=opt.seed,
            stalls=PLACES[place]["stalls"],
            occupancy=1.0,
            start_utc=t0,
            background=opt.background,
        ),
    )
    rng = np.random.default_rng([opt.seed, 7001, list(PLACES).index(place)])
    occ = opt.occupancy[place]
    mix = base.habits.mix if base.habits is not None else VehicleMix()
    span = (t0 - 3600.0, t0 + opt.hours * 3600.0 + 3600.0)
    objs = base.objects
    # What stays: everything but the vehicles parked in the map's stalls (the background,
    # the cars of unmapped rows); those are replaced by the hours of arrivals.
    keep = ~is_vehicle(objs.kind) | (objs.stall < 0)
    rows = [tuple(float(c[i]) for c in _columns(objs)) for i in np.flatnonzero(keep)]
    car_of_stall = {int(objs.stall[i]): i for i in np.flatnonzero(~keep)}
    longest_car = max(c[2][1] for c in CAR_CATALOG)
    stalls = []
    for si, st in enumerate(base.stalls):
        intervals = occupancy_intervals(
            rng, bool(rng.random() < occ), occ, *span, opt.turnover_per_h[place]
        )
        st = replace(st, occupied=intervals)
        stalls.append(st)
        i = car_of_stall.get(si)
        if i is not None and objs.kind[i] == KIND_CAR and objs.length_m[i] <= longest_car:
            # A plain car's pose (off centre, off angle, over a line) for every arrival.
            cx, cy, h = float(objs.cx_m[i]), float(objs.cy_m[i]), float(objs.heading_rad[i])
            base_l, base_w = float(objs.length_m[i]), float(objs.width_m[i])
        else:
            # The stall held a motorcycle, a long vehicle or none (a neighbour's reached in):
            # its arrivals park square in its middle.
            ctr, axis, _ = stall_axes(st.polygon_m)
            cx, cy, h = float(ctr[0]), float(ctr[1]), float(np.arctan2(axis[1], axis[0]))
            base_l, base_w = 0.0, 0.0
        half_l, half_w = _room(st.polygon_m, cx, cy, h)
        half_l = max(half_l, base_l / 2)
        half_w = max(half_w, base_w / 2)
        for t_on, t_off in intervals:
            v = draw_parked(rng, mix)
            rows.append(
                (
                    cx,
                    cy,
                    h,
                    min(v.length_m, 2 * half_l),
                    min(v.width_m, 2 * half_w),
                    float(v.kind),
                    v.rcs_dbsm,
                    t_on,
                    t_off,
                    float(si),
                )
            )
    world = replace(base, stalls=stalls, objects=StaticObjects.from_rows(rows))
    # A car over a line takes its neighbour while it is there (agent.lab.sim.stall_truth).
    settle_truth(world.stalls, world.objects)
    _WORLDS[key] = world
    return world


def _columns(o) -> list[np.ndarray]:
    return [
        o.cx_m,
        o.cy_m,
        o.heading_rad,
        o.length_m,
        o.width_m,
        o.kind,
        o.rcs_dbsm,
        o.t_on,
        o.t_off,
        o.stall,
    ]


def _room(poly: np.ndarray, cx: float, cy: float, h: float) -> tuple[float, float]:
    """Half the length and width a car at (cx, cy, h) has inside the stall outline
    (10 cm short of its lines), so that a bigger car does not reach into the next stall."""
    d = poly - np.array([cx, cy])
    u = d @ np.array([math.cos(h), math.sin(h)])
    v = d @ np.array([-math.sin(h), math.cos(h)])
    return min(-u.min(), u.max()) - 0.1, min(-v.min(), v.max()) - 0.1


def pass_scene(spec: PassSpec, opt: FleetOptions):
    """The world with this pass's probe car: its trajectory and traffic, the world's stalls."""
    world = build_world(spec.place, opt)
    own = build_scene(
        spec.place,
        SceneOptions(
            seed=spec.seed,
            stalls=PLACES[spec.place]["stalls"],
            start_utc=spec.t0,
            vehicle_id=spec.vehicle_id,
            background=opt.background,
        ),
    )
    return replace(
        world,
        movers=[m for m in own.movers if m.label != "crossing"],
        trajectory=own.trajectory,
        vehicle=probe_vehicle(spec.vehicle_id),
        params={"scene": spec.place, "fleet_pass": spec.index, "seed": spec.seed},
    )


def simulate_pass(spec: PassSpec, opt: FleetOptions) -> PassResult:
    """Simulates the pass (radar, CAN bus, GPS as ``agent.lab.sim.trip.simulate`` does), writes
    the trip to a temporary directory and replays it through the pipeline."""
    t_wall = time.perf_counter()
    scene = pass_scene(spec, opt)
    traj = scene.trajectory

    def rng(stream: int) -> np.random.Generator:
        return np.random.default_rng([spec.seed, 8000 + stream])

    clk = rng(3)
    host_offset = float(clk.choice([-1.0, 1.0]) * clk.uniform(0.015, 0.060))
    cycles, reports = RadarSimulator(scene, RadarParams()).run(rng(0))
    te = np.arange(traj.t_start, traj.t_end, 0.01)
    _, _, _, v, w = traj.at(te)
    frames = build_frames(
        cycles, reports, te, v, w, traj.t_start, traj.t_end, host_offset, rng(1), BusParams()
    )
    gps = simulate_gps(
        traj,
        scene.vehicle.antenna_x_m,
        scene.vehicle.antenna_y_m,
        scene.proj,
        host_offset,
        rng(2),
        GpsParams(),
    )
    passed = stalls_passed(scene)
    meta = {
        "simulated": True,
        "generator": "agent.lab.sim.fleet",
        "scene": spec.place,
        "fleet_pass": spec.index,
        "seed": spec.seed,
        "vehicle_id": spec.vehicle_id,
    }
    with tempfile.TemporaryDirectory(prefix="parkagent-fleet-") as tmp:
        write_trip(Path(tmp), scene, frames, gps.lines, passed, meta)
        messages = replay_trip(find_trip(tmp)).messages
    tt = np.arange(traj.t_start, traj.t_end, 0.25)
    tx, ty = traj.at(tt)[:2]
    return PassResult(
        spec,
        messages,
        passed,
        traj.t_start,
        traj.t_end,
        time.perf_counter() - t_wall,
        np.column_stack([tt, tx, ty]),
    )


def schedule(opt: FleetOptions) -> list[PassSpec]:
    """Poisson passes per place over the hours, each by a random car of the fleet."""
    t0 = opt.start_utc if opt.start_utc is not None else _default_t0()
    rng = np.random.default_rng([opt.seed, 7002])
    specs = []
    mean_s = opt.pass_interval_min * 60.0
    for pi, place in enumerate(PLACES):
        t = t0 + float(rng.uniform(0.0, mean_s))
        k = 0
        while t < t0 + opt.hours * 3600.0:
            car = int(rng.integers(opt.cars))
            specs.append(
                PassSpec(
                    place, k, int(opt.seed) * 100000 + pi * 10000 + k + 1, t, f"probe-{car + 1:02d}"
                )
            )
            k += 1
            t += float(rng.exponential(mean_s))
    return sorted(specs, key=lambda s: s.t0)


# -------------------------------------------------------------------- calibration


def _calibration_trip(args: tuple[str, int, bool]) -> tuple[str, dict, dict]:
    """One independent trip of a place's scene (the scene's own random occupancy), evaluated
    against its truth: its counts per kind, and its segments' judgements per kind (for the
    share of misregistered segments and the rates per confidence bin)."""
    place, seed, background = args
    with tempfile.TemporaryDirectory(prefix="parkagent-cal-") as tmp:
        # The scene's own random occupancy and speeds: calibration drives are ordinary
        # drives past places of the same kinds, with ground truth.
        simulate_to_dir(
            place,
            tmp,
            SceneOptions(seed=seed, stalls=PLACES[place]["stalls"], background=background),
        )
        files = find_trip(tmp)
        m = load_stall_map(files.map, SkipCounter())
        messages = replay_trip(files).messages
        truth = load_truth(files.truth)
        kinds = dict(zip(m.ids, m.kinds, strict=True))
        ev = evaluate_messages(messages, truth, kinds)
    return (
        f"{place}-seed{seed}",
        {k: vars(c) for k, c in ev.by_kind.items()},
        segment_judgements(messages, truth, kinds),
    )


def calibrate(opt: FleetOptions, pool, work: Path):
    if opt.calibration is not None:
        return load_calibration(opt.calibration), opt.calibration
    jobs = [
        (place, 900000 + opt.seed * 100 + k, opt.background)
        for place in PLACES
        for k in range(opt.calibration_trips)
    ]
    counts: dict = {}
    segments: dict = {}
    names = []
    done = _map(
        pool, _calibration_trip, jobs, "calibration trip", lambda job: f"{job[0]}, seed {job[1]}"
    )
    for name, by_kind, segs in done:
        merge_counts(counts, by_kind)
        for kind, v in segs.items():
            segments.setdefault(kind, []).extend(v)
        names.append(name)
    turnover = {PLACES[p]["kind"]: opt.turnover_per_h[p] for p in PLACES}
    turnover[""] = float(np.mean(list(opt.turnover_per_h.values())))
    # The Markov model's stationary occupancy and turnover are the deployment's settings
    # (what the operator knows of the place), not something a calibration drive measures.
    prior = {PLACES[p]["kind"]: opt.occupancy[p] for p in PLACES}
    cal = calibration_from_counts(counts, names, turnover, prior, segments=segments)
    path = work / "calibration.json"
    write_calibration(path, cal)
    return load_calibration(path), path


# ------------------------------------------------------------------------ scoring


@dataclass
class FleetReport:
    after_pass: dict  # n -> (Counts fused, Counts single-pass)
    at_least_3: tuple
    at_least_3_by_kind: dict  # kind -> (Counts fused, Counts single-pass)
    by_age: dict  # bucket label -> Counts
    ages_s: list
    passes: int
    messages: int
    verdicts: dict
    order_delta: float
    lines: list[str] = field(default_factory=list)
    # The same fused judgements against the truth at the end of the pass, not at the moment
    # the probe passed the stall: a car that came or went in between (up to a few minutes
    # on a lot passed down and back) is counted as an error here. n (and ">= 3") -> Counts.
    at_end: dict = field(default_factory=dict)

    @property
    def target_met(self) -> bool:
        t1, t2 = self.at_least_3[0].type1, self.at_least_3[0].type2
        r3 = self.after_pass.get(3)
        ok = t1 is not None and t2 is not None and t1 <= 0.03 and t2 <= 0.03
        if r3 is not None:
            a, b = r3[0].type1, r3[0].type2
            ok = ok and a is not None and b is not None and a <= 0.03 and b <= 0.03
        return ok


AGE_BUCKETS = ((0, 5), (5, 15), (15, 30), (30, 60), (60, math.inf))


def _age_label(lo: float, hi: float) -> str:
    return f">= {lo} min" if math.isinf(hi) else f"{lo}-{hi} min"


def passed_at(track: np.ndarray | None, stall, t0: float, t1: float) -> float:
    """When the probe passed the stall in [t0, t1]: its closest approach on the true track
    to the stall's centre (the end of the span where there is no track)."""
    if track is None or len(track) == 0:
        return t1
    w = (track[:, 0] >= t0) & (track[:, 0] <= t1)
    if not w.any():
        return t1
    c = stall.polygon_m.mean(axis=0)
    seg = track[w]
    return float(seg[np.argmin(np.hypot(seg[:, 1] - c[0], seg[:, 2] - c[1])), 0])


def fuse_and_score(results: list[PassResult], cal, opt: FleetOptions, work: Path) -> FleetReport:
    """Signs every message with its car's key, ingests it (agent.backend.ingest, SQLite
    store) in the order the passes end, and scores the fused map (module docstring)."""
    import msgpack

    worlds = {p: build_world(p, opt) for p in PLACES}
    stalls = {st.id: st for w in worlds.values() for st in w.stalls}
    ids, kinds, polys = [], [], []
    for w in worlds.values():
        for st in w.stalls:
            lon, lat = w.proj.inverse(st.polygon_m[:, 0], st.polygon_m[:, 1])
            ids.append(st.id)
            kinds.append(st.kind)
            polys.append(np.column_stack([lon, lat]))
    stall_map = StallMap(ids, kinds, polys)
    truth = Truth({}, {sid: list(st.occupied) for sid, st in stalls.items()})
    model_for = stall_model_lookup(cal, stall_map)
    keys = {f"probe-{i + 1:02d}": secrets.token_bytes(32) for i in range(opt.cars)}
    db = work / "fusion.sqlite"
    for suffix in ("", "-wal", "-shm"):
        Path(str(db) + suffix).unlink(missing_ok=True)
    store = FusionStore(db)
    beliefs = BeliefMap(model_for)
    ing = Ingestor(store, keys, beliefs, set(ids), max_future_s=None)
    next_seq = dict.fromkeys(keys, 1)
    results = sorted(results, key=lambda r: r.t_end)
    after_pass: dict[int, tuple[Counts, Counts]] = {}
    at3 = (Counts(), Counts())
    at_end: dict = {}
    at3_kind: dict[str, tuple[Counts, Counts]] = {}
    passes_of: dict[str, int] = {}
    by_age = {_age_label(*b): Counts() for b in AGE_BUCKETS}
    ages: list[float] = []
    n_obs = 0
    t_first = results[0].t_end if results else 0.0
    t_last = max((r.t_end for r in results), default=0.0)
    sample_t = t_first + opt.sample_s
    n_msgs = 0

    def sample_until(t_stop: float) -> None:
        nonlocal sample_t
        while sample_t < t_stop:
            for sid, st in stalls.items():
                b = beliefs.beliefs.get(sid)
                if b is None or b.t is None:
                    continue
                age = sample_t - b.t
                ages.append(age)
                judged = beliefs.p_at(sid, sample_t) >= 0.5
                for lo, hi in AGE_BUCKETS:
                    if lo * 60 <= age < hi * 60:
                        by_age[_age_label(lo, hi)].count(st.occupied_at(sample_t), judged)
                        break
            sample_t += opt.sample_s

    for r in results:
        sample_until(r.t_end)
        single: dict[str, tuple[bool, float, float]] = {}
        with store.transaction():
            for msg in r.messages:
                vid = msg["vehicle_id"]
                msg = dict(msg, seq=next_seq[vid])
                msg["segment"] = dict(msg["segment"], id=f"{vid}-{next_seq[vid]:06d}")
                next_seq[vid] += 1
                data = msgpack.packb(sign(msg, keys[vid]), use_bin_type=True)
                v = ing.submit(data, "sim")
                if v.kind != "accepted":
                    raise RuntimeError(f"the simulation's own message was rejected: {v}")
                n_msgs += 1
                t0, t1 = msg["segment"]["t_start"], msg["segment"]["t_end"]
                for s in msg["stalls"]:
                    # The pass's last word on the stall, with its segment's span.
                    single[s["id"]] = (s["occupied"], t0, t1)
                    n_obs += 1
        for sid, (judged_single, seg_t0, seg_t1) in single.items():
            if sid not in stalls:
                continue
            n = passes_of.get(sid, 0) + 1
            passes_of[sid] = n
            t_seen = passed_at(r.track, stalls[sid], seg_t0, seg_t1)
            true_seen = stalls[sid].occupied_at(t_seen)
            true_end = stalls[sid].occupied_at(r.t_end)
            fused = beliefs.p_at(sid, r.t_end) >= 0.5
            fc, sc = after_pass.setdefault(n, (Counts(), Counts()))
            fc.count(true_seen, fused)
            for key in (n, ">= 3") if n >= 3 else (n,):
                at_end.setdefault(key, Counts()).count(true_end, fused)
            # The single pass is judged as evaluate does: the state over the segment.
            seg_truth = truth.occupied_at(sid, seg_t0, seg_t1)
            sc.count(bool(seg_truth), judged_single)
            if n >= 3:
                kc = at3_kind.setdefault(stalls[sid].kind, (Counts(), Counts()))
                for fc3, sc3 in (at3, kc):
                    fc3.count(true_seen, fused)
                    sc3.count(bool(seg_truth), judged_single)
    sample_until(t_last + 1.0)
    verdicts = dict(ing.session)
    write_geojson(
        work / "map.geojson", build_geojson(store.beliefs(), stall_map, model_for, t_last)
    )
    all_obs = store.conn.execute(
        "SELECT stall_id, t, occupied, l_occ, l_free FROM observations"
    ).fetchall()
    assert len(all_obs) == n_obs
    store.close()
    # Order independence: the same observations (with the likelihoods they were fused
    # with) in a random order give the same map.
    shuffled = BeliefMap(model_for)
    order = np.random.default_rng([opt.seed, 7003]).permutation(len(all_obs))
    for i in order:
        sid, t, judged, lo, lf = all_obs[i]
        shuffled.observe(sid, t, bool(judged), (lo, lf))
    delta = max(
        (abs(shuffled.p_at(sid, t_last) - beliefs.p_at(sid, t_last)) for sid in beliefs.beliefs),
        default=0.0,
    )
    return FleetReport(
        after_pass,
        at3,
        at3_kind,
        by_age,
        ages,
        len(results),
        n_msgs,
        verdicts,
        delta,
        at_end=at_end,
    )


# -------------------------------------------------------------------------- running


def progress(text: str) -> None:
    """A progress line on stderr (the report itself goes to stdout): a run takes minutes."""
    print(f"parkagent fuse --simulate: {text}", file=sys.stderr, flush=True)


def _map(pool, fn, items, what: str = "", describe=None):
    """fn over items (in a process pool when there is one), in order; with ``what``, a
    progress line as each one is done (``describe(item)`` says which)."""
    items = list(items)
    results = (fn(x) for x in items) if pool is None else pool.map(fn, items, chunksize=1)
    out = []
    t0 = time.perf_counter()
    for i, r in enumerate(results, 1):
        out.append(r)
        if what:
            which = f" ({describe(items[i - 1])})" if describe is not None else ""
            progress(f"{what} {i}/{len(items)}{which}, {time.perf_counter() - t0:.0f} s")
    return out


def _pass_job(args):
    spec, opt = args
    return simulate_pass(spec, opt)


def run_fleet(opt: FleetOptions, out=None) -> FleetReport:
    out = out or sys.stdout
    t_wall = time.perf_counter()
    jobs = opt.jobs or os.cpu_count() or 1
    owned_tmp = None
    work = opt.work_dir
    if work is None:
        owned_tmp = tempfile.TemporaryDirectory(prefix="parkagent-fleet-")
        work = Path(owned_tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    pool = None
    if jobs > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("fork"))
    try:
        cal, cal_path = calibrate(opt, pool, work)
        t_cal = time.perf_counter() - t_wall
        specs = schedule(opt)
        results = _map(
            pool,
            _pass_job,
            [(s, opt) for s in specs],
            "pass simulated and replayed",
            lambda job: f"{job[0].vehicle_id} at the {job[0].place}",
        )
        t_sim = time.perf_counter() - t_wall - t_cal
        progress(f"fusing the {len(results)} passes' messages and scoring them")
        report = fuse_and_score(results, cal, opt, work)
    finally:
        if pool is not None:
            pool.shutdown()
    report.lines = _format(report, opt, cal, cal_path, results, work if owned_tmp is None else None)
    report.lines.append(
        f"runtime {time.perf_counter() - t_wall:.0f} s (calibration {t_cal:.0f} s, "
        f"{len(results)} passes simulated and replayed {t_sim:.0f} s, {jobs} jobs)"
    )
    print("\n".join(report.lines), file=out)
    if owned_tmp is not None:
        owned_tmp.cleanup()
    return report


def _format(rep: FleetReport, opt, cal, cal_path, results, kept: Path | None) -> list[str]:
    per_place = {p: sum(1 for r in results if r.spec.place == p) for p in PLACES}
    worlds = {p: build_world(p, opt) for p in PLACES}
    L = [
        f"fleet simulation: {opt.cars} cars, {opt.hours:g} h, a pass of each place every "
        f"{opt.pass_interval_min:g} min on average (seed {opt.seed})",
    ]
    for p in PLACES:
        L.append(
            f"  {p:<7} {len(worlds[p].stalls)} {PLACES[p]['kind']} stalls, occupancy "
            f"{opt.occupancy[p]:.2f}, turnover {opt.turnover_per_h[p]:g}/stall-h: "
            f"{per_place[p]} passes"
        )
    L.append(
        f"  {rep.passes} passes, {rep.messages} messages signed, ingested and fused: "
        + ", ".join(f"{k} {v}" for k, v in sorted(rep.verdicts.items()))
    )
    L.append(f"measurement model from {cal_path} ({len(cal.sources)} calibration trips):")
    for kind in sorted(cal.kinds):
        m = cal.model_for_kind(kind)
        kc = cal.kinds[kind]
        L.append(
            f"  {kind:<14} measured Type I {pct(kc.type1)} of {kc.occupied_observed}, Type II "
            f"{pct(kc.type2)} of {kc.free_observed}; model {pct(m.measurement.type1)}, "
            f"{pct(m.measurement.type2)}; prior {m.markov.prior:.2f}, turnover "
            f"{m.markov.turnover_per_h:g}/h"
        )
        if kc.fit is not None:
            ms = m.measurement
            conf = ""
            if ms.occ_cells:
                # P(error | state, bin) of the well-registered judgements, per bin.
                e1 = [c[1] / sum(c) for c in ms.occ_cells]
                e2 = [c[0] / sum(c) for c in ms.free_cells]
                edges = ", ".join(f"{e:g}" for e in ms.edges)
                conf = (
                    f"; by confidence |2p-1| (edges {edges}): Type I "
                    + "/".join(f"{100 * x:.1f}" for x in e1)
                    + " %, Type II "
                    + "/".join(f"{100 * x:.1f}" for x in e2)
                    + " %"
                )
            L.append(
                f"  {'':<14} misregistered segments {kc.fit.misaligned_segments:.1f} of "
                f"{kc.fit.segments}: share {pct(ms.misaligned)}{conf}"
            )
    L.append("accuracy of the fused map right after a stall's n-th pass (p >= 0.5 is occupied),")
    L.append("against the truth when the probe passed the stall; of the single pass's own")
    L.append("judgement of the same stalls (the state over its segment, as evaluate counts); and")
    L.append("of the fused map against the truth at the pass's end (a car that came or went after")
    L.append("the probe passed it counts as an error there: that is freshness, below):")
    L.append(
        f"  {'passes':<7} {'occ':>5} {'TypeI':>7} {'free':>5} {'TypeII':>7}   "
        f"{'single TypeI':>12} {'TypeII':>7}   {'at end TypeI':>12} {'TypeII':>7}"
    )

    def row(label, fused, single, same=None):
        a, b = fused.type1, fused.type2
        c, d = single.type1, single.type2
        e, f = (same.type1, same.type2) if same is not None else (None, None)
        tail = f"   {pct(e):>12} {pct(f):>7}" if same is not None else ""
        return (
            f"  {label:<7} {fused.occupied_observed:>5} {pct(a):>7} "
            f"{fused.free_observed:>5} {pct(b):>7}   "
            f"{pct(c):>12} {pct(d):>7}" + tail
        )

    for n in PASS_BUCKETS:
        if n in rep.after_pass:
            L.append(row(str(n), *rep.after_pass[n], rep.at_end.get(n)))
        else:
            L.append(f"  {n:<7} (no stall had {n} passes)")
    L.append(row(">= 3", *rep.at_least_3, rep.at_end.get(">= 3")))
    for kind, (fused, single) in sorted(rep.at_least_3_by_kind.items()):
        L.append(row(">= 3", fused, single) + f"   ({kind})")
    L.append(
        "target (after 3 passes Type I and Type II <= 3 %, at the 3rd pass and over all "
        f"later ones): {'MET' if rep.target_met else 'NOT MET'}"
    )
    if rep.ages_s:
        a = np.array(rep.ages_s) / 60.0
        L.append(
            f"freshness (every stall, every {opt.sample_s:g} s): age of the last observation "
            f"median {np.median(a):.1f} min, 90 % {np.percentile(a, 90):.1f} min, max "
            f"{a.max():.1f} min"
        )
        L.append("accuracy of the map at any moment, by that age (the belief decays to the prior):")
        L.append(f"  {'age':<10} {'occ':>6} {'TypeI':>7} {'free':>6} {'TypeII':>7}")
        for label, c in rep.by_age.items():
            if c.observed == 0:
                continue
            L.append(
                f"  {label:<10} {c.occupied_observed:>6} {pct(c.type1):>7} "
                f"{c.free_observed:>6} {pct(c.type2):>7}"
            )
    L.append(
        f"order independence: the same observations fused in a random order differ by at "
        f"most {rep.order_delta:.1e} in p"
    )
    if kept is not None:
        L.append(f"kept in {kept}: calibration.json, fusion.sqlite, map.geojson")
    return L


def run_from_args(args) -> int:
    try:
        opt = options_from_args(args)
    except ValueError as e:
        print(f"parkagent fuse --simulate: {e}", file=sys.stderr)
        return 2
    run_fleet(opt)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m agent.lab.sim.fleet",
        description="Many probe cars over hours, fused: accuracy after n passes, freshness.",
    )
    add_arguments(p)
    p.add_argument("--calibration", metavar="FILE", help="use this calibration file")
    args = p.parse_args(argv)

    try:
        return run_from_args(args)
    except InputError as e:
        print(f"python -m agent.lab.sim.fleet: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
