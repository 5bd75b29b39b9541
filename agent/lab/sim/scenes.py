"""The simulated places: the seed paper's pilot row, an off-street lot, a street, a long loop.

Real-world dimensions (US practice): perpendicular stalls 2.6-2.75 m x 5.5 m along a 7.3 m
two-way aisle, parallel stalls 6.1-7.0 m x 2.4 m along a 3.3 m travel lane, the cars a mix of
compacts, sedans, SUVs, pickups and minivans with their real footprints, parked a little off
centre and off angle the way people park. Everything random is drawn from the seed's numpy
Generator, so a seed names one world. Scenes sit around Ann Arbor (UTM zone 17N): the pilot
at UMTRI, the lot on North Campus (NC-27 in the paper), the street on Bonisteel Blvd.

A scene builder lays out the stalls, the reflectors and the route, builds the probe's true
trajectory, and then the traffic (which depends on when the probe is where).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from agent.lab.sim.background import (
    BACK_TO_BACK_GAP_M,
    PERIMETER_GAP_M,
    STRIP_TREE_MIN_GAP_M,
    Backdrop,
    Background,
    draw_backdrop,
    lay_frontage,
    lay_island,
    lay_perimeter,
    lay_strip_trees,
)
from agent.lab.sim.layout import FOREVER, REFLECTORS, Layout
from agent.lab.sim.probe import PROBE_LENGTH_M, PROBE_WIDTH_M, probe_vehicle
from agent.lab.sim.rows import (
    Curbside,
    Habits,
    angled_side_m,
    choose_occupied,
    curbside_habits,
    nose_in_row,
    occupancy_intervals,
    row_depth_m,
    settle_curbside,
)
from agent.lab.sim.stall_truth import settle_truth
from agent.lab.sim.trajectory import PathBuilder, Trajectory, build_trajectory
from agent.lab.sim.vehicles import CAR_CATALOG, draw_car
from agent.lab.sim.world import (
    KIND_CAR,
    KIND_FENCE,
    KIND_HEDGE,
    KIND_HYDRANT,
    KIND_NAMES,
    KIND_PEDESTRIAN,
    KIND_POLE,
    KIND_SIGN,
    KIND_TREE,
    KIND_WALL,
    Frame,
    Mover,
    Stall,
    StaticObjects,
    straight_path,
)
from agent.model.projection import UtmProjection
from agent.model.vehicle import VehicleConfig

# What the builders share with the modules they were split into (fleet and tests import
# them from here).
__all__ = [
    "CAR_CATALOG",
    "FOREVER",
    "REFLECTORS",
    "SCENES",
    "Scene",
    "SceneOptions",
    "build_scene",
    "choose_occupied",
    "draw_car",
    "occupancy_intervals",
    "scene_descriptions",
    "scene_from_parts",
]

MPH = 0.44704  # m/s per mile per hour
DEFAULT_T0 = 1715695200.0  # 2024-05-14T14:00:00Z, a Tuesday 10:00 in Ann Arbor

PEDESTRIAN_SIZE_M = (0.35, 0.55)  # depth, shoulder width
PEDESTRIAN_RCS_DBSM = -6.0


@dataclass
class SceneOptions:
    """What the command line may override; None means the scene's own (random) choice."""

    seed: int = 1
    speed_mph: float | None = None  # the probe's target speed along the stalls
    occupancy: float | None = None  # fraction of stalls occupied
    stalls: int | None = None  # pilot: stalls in the row; lot: per row; street: total
    duration_s: float | None = None  # long: minimum driving time
    traffic_per_min: float | None = None  # street: oncoming vehicles per minute
    back_rows: bool = False  # lot: the head-to-head rows behind each row (mapped too)
    # What real places have behind and around their stalls (agent.lab.sim.background): on by
    # default; off only to compare with the plain world of the same seed.
    background: bool = True
    # Off-street scenes: how the stalls are passed. "normal": the scene's speed; "slow":
    # 0.5-1 m/s; "creep": 0.5-1 m/s with a stop of several seconds and stretches at a crawl.
    pass_style: str = "normal"
    turnover_per_h: float = 0.0  # long: arrivals/departures per stall per hour
    wander_m: float = 0.12  # rms lateral wander of the driver
    start_utc: float = DEFAULT_T0
    vehicle_id: str = "sim-probe-01"


@dataclass
class Scene:
    name: str
    description: str
    proj: UtmProjection
    stalls: list[Stall]
    objects: StaticObjects
    movers: list[Mover]
    curbs_m: np.ndarray  # (n, 2, 2) curb segments (ground-clutter sources)
    trajectory: Trajectory
    vehicle: VehicleConfig
    params: dict = field(default_factory=dict)  # the resolved parameters (for simulation.json)
    ego_length_m: float = PROBE_LENGTH_M
    ego_width_m: float = PROBE_WIDTH_M
    habits: Habits | None = None  # how the place parks (the fleet parks its arrivals so)
    radar: dict = field(default_factory=dict)  # RadarParams the scene's sensors differ by


# ---------------------------------------------------------------------------- helpers


def _scene(
    name: str,
    description: str,
    proj: UtmProjection,
    L: Layout,
    traj: Trajectory,
    vehicle: VehicleConfig,
    params: dict,
    **extra,
) -> Scene:
    """The scene of what a builder laid out in ``L`` (its stalls, rows, movers, curbs)."""
    return Scene(
        name,
        description,
        proj,
        L.stalls,
        StaticObjects.from_rows(L.rows),
        L.movers,
        L.curbs_array(),
        traj,
        vehicle,
        params,
        **extra,
    )


def _doc(f) -> str:
    return " ".join((f.__doc__ or "").split())


_Layout = Layout  # the builders' accumulator (agent.lab.sim.layout)

# Slow passes (SceneOptions.pass_style), drawn from a stream of their own: walking pace, as
# a driver searching a lot row by row drives it; a stop of several seconds (waiting for a car
# to back out, for a pedestrian); stretches of creeping below walking pace.
PASS_STYLES = ("normal", "slow", "creep")
PASS_STREAM = 78
SLOW_PASS_MPS = (0.5, 1.0)
CREEP_STOP_S = (3.0, 10.0)
CREEP_MPS = (0.15, 0.35)
CREEP_STRETCH_M = (2.0, 6.0)
CREEP_STRETCHES = (1, 3)


def _lay_pass(b: PathBuilder, length_m: float, v_mps: float, opt: SceneOptions, key: int) -> dict:
    """The stretch of the route along the stalls, at the pass style's speeds (``key`` names
    the stretch within the scene). Returns what was drawn, for the scene's parameters."""
    if opt.pass_style not in PASS_STYLES:
        raise ValueError(f"pass_style {opt.pass_style!r}: one of {', '.join(PASS_STYLES)}")
    if opt.pass_style == "normal":
        b.straight(length_m, v_mps)
        return {"speed_mps": round(v_mps, 3)}
    rng = np.random.default_rng([opt.seed, key, PASS_STREAM])
    v = float(rng.uniform(*SLOW_PASS_MPS))
    if opt.pass_style == "slow":
        b.straight(length_m, v)
        return {"speed_mps": round(v, 3)}
    # Creep: pieces a few metres long, some at a crawl, one stop between two pieces
    # somewhere in the middle of the stretch.
    edges = [0.0]
    while edges[-1] < length_m:
        edges.append(min(length_m, edges[-1] + float(rng.uniform(*CREEP_STRETCH_M))))
    n_piece = len(edges) - 1
    k = min(n_piece, int(rng.integers(CREEP_STRETCHES[0], CREEP_STRETCHES[1] + 1)))
    crawl = set(rng.choice(n_piece, size=k, replace=False).tolist())
    s_stop = float(rng.uniform(0.3, 0.7)) * length_m
    stop_after = int(np.argmin([abs(e - s_stop) for e in edges[1:-1]])) if n_piece > 1 else -1
    dwell = float(rng.uniform(*CREEP_STOP_S))
    for j in range(n_piece):
        vj = float(rng.uniform(*CREEP_MPS)) if j in crawl else v
        b.straight(edges[j + 1] - edges[j], vj)
        if j == stop_after:
            b.stop(dwell)
    return {"speed_mps": round(v, 3), "crawl_pieces": k, "stop_s": round(dwell, 2)}


def _row_kw(bg: Background | None, bd: Backdrop | None, head_room_m: float = 1.0) -> dict:
    """nose_in_row's keywords for a row with the scene's background behind it."""
    if bg is None:
        return {}
    kw = {"habits": bg.habits, "rng_bg": bg.rng, "head_room_m": head_room_m}
    if bd is not None:
        kw["head_room_m"] = bd.head_room_m
        kw["head_curb"] = bd.head_curb
    return kw


def _lay_backdrop(
    L: Layout,
    F_row: Frame,
    bg: Background,
    bd: Backdrop,
    prefix: str,
    n: int,
    stall_w: float,
    theta_deg: float = 90.0,
    stall_len: float = 5.5,
    t_span: tuple[float, float] = (0.0, 0.0),
    turnover_per_h: float = 0.0,
) -> None:
    """What stands behind a nose-in row laid in ``F_row`` (agent.lab.sim.rows' frame)."""
    rng = bg.rng
    depth = row_depth_m(stall_len, theta_deg)
    t = math.radians(theta_deg)
    pitch = stall_w / math.sin(t)
    shift = depth * math.cos(t) / math.sin(t)
    bg.note("backdrops", {"row": prefix, **bd.as_dict()})
    if bd.kind == "row":
        # The next aisle's row, its head line bd.gap_m behind this one's: built from its own
        # aisle (a frame turned round), a stall or two longer or shorter, not aligned.
        n_b = max(3, n + int(rng.integers(-2, 3)))
        x_off = n * pitch + shift + float(rng.uniform(-0.5, 0.5)) * pitch
        F_back = F_row.compose(x_off, -(2 * depth + bd.gap_m), np.pi)
        theta_b = theta_deg if bd.interlocked else 180.0 - theta_deg
        nose_in_row(
            L,
            F_back,
            rng,
            prefix,
            n_b,
            stall_w,
            choose_occupied(rng, n_b, bd.occupancy),
            stall_len=stall_len,
            t_span=t_span,
            turnover_per_h=turnover_per_h if bd.mapped else 0.0,
            occupancy=bd.occupancy,
            head_curb=False,
            theta_deg=theta_b,
            mapped=bd.mapped,
            habits=bg.habits,
            rng_bg=rng,
            head_room_m=bd.head_room_m,
        )
    elif bd.kind == "perimeter":
        x0, x1 = min(0.0, shift) - 2.0, n * pitch + max(0.0, shift) + 2.0
        lay_perimeter(L, F_row, rng, x0, x1, -(depth + bd.gap_m), bd.reflector)
        if bd.gap_m >= STRIP_TREE_MIN_GAP_M and rng.random() < 0.5:
            lay_strip_trees(L, F_row, rng, x0, x1, -(depth + bd.gap_m / 2 + 0.1))


def _time_of(traj: Trajectory, s_nominal: float) -> float:
    return float(traj.time_at_nominal_s(np.array([s_nominal]))[0])


def _leader(
    traj: Trajectory, ahead: bool, tau_s: float, gap_m: float, t_on: float, t_off: float, rng
) -> Mover:
    """A car ahead of (or behind) the probe in its lane: the probe's own motion shifted in
    time and space, so it keeps a plausible gap, stops where the probe stops, and never
    overlaps it (s_lead(t) = s_probe(t + tau) + gap with s_probe non-decreasing)."""
    length, width, rcs = draw_car(rng)
    p = traj.path
    sign = 1.0 if ahead else -1.0
    # The probe's line, continued straight for 80 m past both ends: a car ahead drives on
    # when the probe's path ends (and one behind came from somewhere) instead of piling up.
    ext = np.linspace(0.0, 80.0, 41)[1:]
    h0, h1 = p.heading_rad[0], p.heading_rad[-1]
    s_m = np.concatenate([-ext[::-1], p.s_m, p.s_m[-1] + ext])
    x_m = np.concatenate([p.x_m[0] - ext[::-1] * np.cos(h0), p.x_m, p.x_m[-1] + ext * np.cos(h1)])
    y_m = np.concatenate([p.y_m[0] - ext[::-1] * np.sin(h0), p.y_m, p.y_m[-1] + ext * np.sin(h1)])
    hd = np.concatenate([np.full(ext.size, h0), p.heading_rad, np.full(ext.size, h1)])
    # Before the probe starts and after it stops, the other car keeps rolling at ~5 m/s.
    t_k = np.concatenate([[traj.t_knots[0] - 16.0], traj.t_knots, [traj.t_knots[-1] + 16.0]])
    s_k = np.concatenate([[-80.0], traj.s_knots, [traj.s_knots[-1] + 80.0]])
    t_k = t_k - sign * tau_s
    s_k = s_k + sign * gap_m
    return Mover(
        s_m,
        x_m,
        y_m,
        hd,
        t_k,
        s_k,
        t_on,
        t_off,
        length,
        width,
        KIND_CAR,
        rcs,
        "leader" if ahead else "follower",
    )


def _stop_and_go(
    t_a: float, v: float, length: float, s_stop: float | None, dwell: float, a: float = 1.5
) -> tuple[np.ndarray, np.ndarray]:
    """s(t) knots of a vehicle at speed ``v`` from s=0 to ``length``, optionally braking to a
    stop at ``s_stop`` for ``dwell`` s (constant deceleration/acceleration ``a``)."""
    if s_stop is None or s_stop <= 0 or s_stop >= length:
        return np.array([t_a, t_a + length / v]), np.array([0.0, length])
    d_brake = v * v / (2 * a)
    tb = v / a
    s_b = max(0.0, s_stop - d_brake)
    t1 = t_a + s_b / v
    tt = np.linspace(0, tb, 8)
    ts, ss = [t_a, t1], [0.0, s_b]
    ts += list(t1 + tt[1:])
    ss += list(s_b + v * tt[1:] - 0.5 * a * tt[1:] ** 2)
    t2 = ts[-1] + dwell
    ts.append(t2)
    ss.append(ss[-1])
    ts += list(t2 + tt[1:])
    ss += list(ss[-1] + 0.5 * a * tt[1:] ** 2)
    rest = length - ss[-1]
    ts.append(ts[-1] + max(rest, 0.0) / v)
    ss.append(length)
    return np.array(ts), np.array(ss)


def _traffic_car(path, t_knots, s_knots, label, rng) -> Mover:
    length, width, rcs = draw_car(rng)
    s, x, y, h = path
    return Mover(
        s,
        x,
        y,
        h,
        t_knots,
        s_knots,
        float(t_knots[0]),
        float(t_knots[-1]),
        length,
        width,
        KIND_CAR,
        rcs,
        label,
    )


def _pedestrian(
    F: Frame, lx0: float, ly: float, forward: bool, walk_m: float, t_a: float, rng
) -> Mover:
    speed = rng.uniform(1.1, 1.5)
    h_local = 0.0 if forward else np.pi
    x0, y0 = F.xy(lx0, ly)
    path = straight_path(float(x0), float(y0), float(F.heading(h_local)), walk_m, 0.5)
    t_k = np.array([t_a, t_a + walk_m / speed])
    return Mover(
        *path,
        t_k,
        np.array([0.0, walk_m]),
        t_a,
        t_k[-1],
        PEDESTRIAN_SIZE_M[0],
        PEDESTRIAN_SIZE_M[1],
        KIND_PEDESTRIAN,
        PEDESTRIAN_RCS_DBSM + rng.normal(0, 2),
        "pedestrian",
    )


# --------------------------------------------------------------- perpendicular rows


def perpendicular_row(
    L: Layout, F: Frame, rng, prefix: str, n: int, stall_w: float, occupied, **kw
) -> list[Stall]:
    """A row of ``n`` perpendicular stalls (agent.lab.sim.rows.nose_in_row at 90 degrees)."""
    return nose_in_row(L, F, rng, prefix, n, stall_w, occupied, **kw)


# ------------------------------------------------------------------------ pilot


def build_pilot(opt: SceneOptions) -> Scene:
    """The seed paper's pilot: 13 cars in 17 perpendicular stalls, the probe passing 80 in
    (2.03 m) from the stall ends at 5-10 mph on a straight line."""
    rng = np.random.default_rng([opt.seed, 1])
    lat0, lon0 = 42.30035, -83.70470  # UMTRI, Baxter Rd
    proj = UtmProjection.for_point(lat0, lon0)
    x0, y0 = proj.forward(lat0, lon0)
    F = Frame(float(x0), float(y0), math.radians(12.0))
    n = opt.stalls or 17
    stall_w = float(rng.uniform(2.6, 2.75))
    occ_frac = opt.occupancy if opt.occupancy is not None else 13.0 / 17.0
    occupied = choose_occupied(rng, n, occ_frac)
    speed = (opt.speed_mph or float(rng.uniform(5.0, 10.0))) * MPH
    clearance = 80 * 0.0254  # the paper's D: probe side to the stall ends
    bg = Background.for_scene(opt.background, opt.seed, 1, street=False)
    # The paper's map is its one row: a row parked back to back behind it is not in it.
    backdrop = replace(draw_backdrop(bg.rng, occ_frac), mapped=False) if bg else None
    L = _Layout()
    perpendicular_row(L, F, rng, "P", n, stall_w, occupied, **_row_kw(bg, backdrop))
    for lx in (-1.4, n * stall_w + 1.4):  # lamp posts on the islands at the row's ends
        L.reflector(F, KIND_POLE, lx, -4.0, rng)
    L.curb(F, -1.0, -0.2, -1.0, -5.5)
    L.curb(F, n * stall_w + 1.0, -0.2, n * stall_w + 1.0, -5.5)
    if bg:
        _lay_backdrop(L, F, bg, backdrop, "PX", n, stall_w)
        for x_lo, x_hi, pole_x in (
            (-3.2, -1.1, -1.4),
            (n * stall_w + 1.1, n * stall_w + 3.2, None),
        ):
            avoid = [(pole_x if pole_x is not None else n * stall_w + 1.4, -4.0)]
            lay_island(L, F, bg.rng, x_lo, x_hi, -5.3, -0.4, False, avoid)
        _pilot_across(L, F, bg, n * stall_w, occ_frac)
    y_path = clearance + PROBE_WIDTH_M / 2
    sx, sy = F.xy(-25.0, y_path)
    b = PathBuilder(float(sx), float(sy), float(F.heading(0.0)), speed)
    if opt.pass_style == "normal":
        b.straight(25.0 + n * stall_w + 22.0)
        passes = {}
    else:
        b.straight(20.0)
        passes = _lay_pass(b, 10.0 + n * stall_w, speed, opt, 1)
        b.straight(17.0)
    traj = build_trajectory(b, opt.start_utc, rng, wander_m=opt.wander_m)
    return _scene(
        "pilot",
        _doc(build_pilot),
        proj,
        L,
        traj,
        probe_vehicle(opt.vehicle_id),
        {
            "stalls": n,
            "occupied": int(occupied.sum()),
            "stall_width_m": round(stall_w, 3),
            "stall_length_m": 5.5,
            "clearance_m": round(clearance, 4),
            "speed_mph": round(speed / MPH, 2),
            **({"pass": passes} if passes else {}),
            **({"background": bg.summary()} if bg else {}),
        },
        habits=bg.habits if bg else None,
    )


# Across the pilot's aisle (the paper's map holds only its one row): the facing row of
# another lot's part (in the world, not in the map), or a landscaped edge, or nothing.
PILOT_ACROSS_SHARES = (("row", 0.4), ("edge", 0.4), ("open", 0.2))
PILOT_AISLE_M = (6.7, 7.6)  # two-way aisles of 22-25 ft


def _pilot_across(L: Layout, F: Frame, bg: Background, x_end: float, occ: float) -> None:
    rng = bg.rng
    p = np.array([w for _, w in PILOT_ACROSS_SHARES])
    what = PILOT_ACROSS_SHARES[int(rng.choice(len(p), p=p / p.sum()))][0]
    aisle = float(rng.uniform(*PILOT_AISLE_M))
    bg.note("across_aisle", {"kind": what, "aisle_m": round(aisle, 2)})
    if what == "row":
        n = max(3, int(round(x_end / 2.7)) + int(rng.integers(-3, 2)))
        occ_a = float(np.clip(occ + rng.normal(0.0, 0.15), 0.2, 0.95))
        F_across = F.compose(x_end + float(rng.uniform(-1.0, 1.0)), aisle, np.pi)
        nose_in_row(
            L,
            F_across,
            rng,
            "PA",
            n,
            float(rng.uniform(2.6, 2.75)),
            choose_occupied(rng, n, occ_a),
            mapped=False,
            habits=bg.habits,
            rng_bg=rng,
        )
    elif what == "edge":
        # A curb at the aisle's edge, shrubs and a hedge or fence a little behind it.
        L.curb(F, -10.0, aisle, x_end + 10.0, aisle)
        kind = (KIND_HEDGE, KIND_FENCE)[int(rng.random() < 0.35)]
        lay_perimeter(
            L, F, rng, -10.0, x_end + 10.0, aisle + float(rng.uniform(1.0, 4.0)), kind, 1.0
        )
        x = float(rng.uniform(0.0, 6.0))
        while x < x_end:
            L.bush(F, x, aisle + 0.6, float(rng.uniform(0.6, 1.2)), rng)
            x += float(rng.uniform(4.0, 12.0))


# -------------------------------------------------------------------------- lot


def _lot_rows(
    L: _Layout,
    F: Frame,
    rng,
    opt: SceneOptions,
    n_a: int,
    n_b: int,
    stall_w: float,
    occ: float,
    aisle_w: float,
    t_span: tuple[float, float],
    prefix: str = "",
    bg: Background | None = None,
    backdrops: tuple[Backdrop, Backdrop] | None = None,
    neighbours: tuple[bool, bool] = (False, False),
) -> float:
    """Two rows facing an aisle along local +x (aisle centre on y = 0): row A on the right,
    row B on the left, optional head-to-head rows C (behind A) and D (behind B), and with
    background what stands behind A and B and on the islands. ``backdrops``: what stands
    behind A and B, given (else drawn); ``neighbours``: that one is the next aisle's own row,
    laid with it (here only its room behind the head line counts). Returns the x where the
    rows end."""
    half = aisle_w / 2
    turnover = opt.turnover_per_h
    forced = opt.back_rows  # the old --back-rows: mapped rows C and D 0.3 m behind A and B
    if backdrops is not None and bg:
        bd_a, bd_b = backdrops
    else:
        bd_a = draw_backdrop(bg.rng, occ) if bg and not forced else None
        bd_b = draw_backdrop(bg.rng, occ) if bg and not forced else None
    FA = F.compose(0.0, -half, 0.0)
    perpendicular_row(
        L,
        FA,
        rng,
        prefix + "A",
        n_a,
        stall_w,
        choose_occupied(rng, n_a, occ),
        t_span=t_span,
        turnover_per_h=turnover,
        occupancy=occ,
        **_row_kw(bg, bd_a, 0.15 if forced else 1.0),
    )
    # Row B, seen from the same aisle: a row of the same kind turned by 180 degrees, its
    # local x running back along the aisle (B-001 is at the far end, numbered in the
    # direction of the return pass).
    FB = F.compose(n_b * stall_w, half, np.pi)
    perpendicular_row(
        L,
        FB,
        rng,
        prefix + "B",
        n_b,
        stall_w,
        choose_occupied(rng, n_b, occ),
        t_span=t_span,
        turnover_per_h=turnover,
        occupancy=occ,
        **_row_kw(bg, bd_b, 0.15 if forced else 1.0),
    )
    if forced:
        FC = F.compose(n_a * stall_w, -half - 2 * 5.5 - 0.3, np.pi)
        perpendicular_row(
            L,
            FC,
            rng,
            prefix + "C",
            n_a,
            stall_w,
            choose_occupied(rng, n_a, occ),
            t_span=t_span,
            turnover_per_h=turnover,
            occupancy=occ,
            head_curb=False,
            **_row_kw(bg, None, 0.15),
        )
        FD = F.compose(0.0, half + 2 * 5.5 + 0.3, 0.0)
        perpendicular_row(
            L,
            FD,
            rng,
            prefix + "D",
            n_b,
            stall_w,
            choose_occupied(rng, n_b, occ),
            t_span=t_span,
            turnover_per_h=turnover,
            occupancy=occ,
            head_curb=False,
            **_row_kw(bg, None, 0.15),
        )
    x_end = max(n_a, n_b) * stall_w
    # Landscaped end islands with lamp posts, their curbs facing the aisle.
    for side in (-1, 1):
        y_mid = side * (half + 2.75)
        L.reflector(F, KIND_POLE, -1.5, y_mid, rng)
        L.reflector(F, KIND_POLE, x_end + 1.5, y_mid, rng)
        L.curb(F, -0.6, side * (half + 0.3), -0.6, side * (half + 5.5))
        L.curb(F, x_end + 0.6, side * (half + 0.3), x_end + 0.6, side * (half + 5.5))
    if bg:
        # (the old --back-rows laid rows C and D itself: nothing more stands behind them)
        behind = ((FA, bd_a, "C", n_a, neighbours[0]), (FB, bd_b, "D", n_b, neighbours[1]))
        for F_row, bd, name, n, laid in behind:
            if bd is not None and not laid:
                _lay_backdrop(
                    L, F_row, bg, bd, prefix + name, n, stall_w, t_span=t_span,
                    turnover_per_h=turnover,
                )  # fmt: skip
        for side in (-1, 1):
            y_lo, y_hi = sorted((side * (half + 0.5), side * (half + 5.3)))
            for x_lo, x_hi, x_pole in ((-3.2, -0.8, -1.5), (x_end + 0.8, x_end + 3.2, x_end + 1.5)):
                lay_island(
                    L, F, bg.rng, x_lo, x_hi, y_lo, y_hi, False, [(x_pole, side * (half + 2.75))]
                )
    return x_end


END_ZONE_PERIMETER = 0.6  # a lot's end zone backs onto a hedge, fence or wall more often than not


def _bulb_uturn(b: PathBuilder, y_offset: float, radius: float, speed: float) -> None:
    """A U-turn from a line at lateral offset -y_offset back onto +y_offset (keeping right
    both ways) with three tangent arcs of one radius: right alpha, left 180 + 2 alpha,
    right alpha, where cos(alpha) = (1 + y_offset / radius) / 2."""
    alpha = math.degrees(math.acos((1.0 + y_offset / radius) / 2.0))
    b.arc(radius, -alpha, speed).arc(radius, 180.0 + 2 * alpha, speed).arc(radius, -alpha, speed)


def build_lot(opt: SceneOptions) -> Scene:
    """An off-street lot: two rows of 20-25 perpendicular stalls facing a 7.3 m aisle; the
    probe drives down the aisle, U-turns in the end zone and drives back (two segments)."""
    rng = np.random.default_rng([opt.seed, 2])
    lat0, lon0 = 42.29352, -83.71256  # North Campus, NC-27
    proj = UtmProjection.for_point(lat0, lon0)
    x0, y0 = proj.forward(lat0, lon0)
    F = Frame(float(x0), float(y0), math.radians(-8.0))
    n_a = opt.stalls or int(rng.integers(20, 26))
    n_b = opt.stalls or int(rng.integers(20, 26))
    stall_w = float(rng.uniform(2.6, 2.75))
    occ = opt.occupancy if opt.occupancy is not None else float(rng.uniform(0.60, 0.75))
    aisle_w = 7.3
    v1 = (opt.speed_mph or float(rng.uniform(5.0, 10.0))) * MPH
    v2 = (opt.speed_mph or float(rng.uniform(5.0, 10.0))) * MPH
    L = _Layout()
    t0 = opt.start_utc
    bg = Background.for_scene(opt.background, opt.seed, 2, street=False)
    # The time span only matters with turnover; a lot pass takes under 3 minutes.
    x_end = _lot_rows(L, F, rng, opt, n_a, n_b, stall_w, occ, aisle_w, (t0, t0 + 600.0), bg=bg)
    # The end zone's far curb and its lamp posts.
    L.curb(F, x_end + 21.0, -aisle_w, x_end + 21.0, aisle_w)
    L.reflector(F, KIND_POLE, x_end + 21.5, -4.0, rng)
    L.reflector(F, KIND_POLE, x_end + 21.5, 4.0, rng)
    if bg and bg.rng.random() < END_ZONE_PERIMETER:
        bd = draw_backdrop(bg.rng, occ)
        kind = bd.reflector if bd.kind == "perimeter" else KIND_HEDGE
        gap = float(bg.rng.uniform(*PERIMETER_GAP_M))
        F_end = F.compose(x_end + 21.0, 0.0, np.pi / 2)
        lay_perimeter(L, F_end, bg.rng, -(aisle_w / 2 + 6.0), aisle_w / 2 + 6.0, -gap, kind)
        bg.note("end_zone", {"kind": KIND_NAMES[kind], "gap_m": round(gap, 2)})
    lane = 0.9  # the probe keeps a little right of the aisle's centre
    sx, sy = F.xy(-25.0, -lane)
    b = PathBuilder(float(sx), float(sy), float(F.heading(0.0)), v1)
    passes = []
    if opt.pass_style == "normal":
        b.straight(25.0 + x_end + 4.0, v1)
        _bulb_uturn(b, lane, 5.5, 2.2)
        b.straight(25.0 + x_end + 4.0, v2)
    else:
        b.straight(20.0, v1)
        passes.append(_lay_pass(b, 5.0 + x_end + 4.0, v1, opt, 21))
        _bulb_uturn(b, lane, 5.5, 2.2)
        passes.append(_lay_pass(b, 5.0 + x_end + 4.0, v2, opt, 22))
        b.straight(20.0, v2)
    traj = build_trajectory(b, t0, rng, wander_m=opt.wander_m)
    # An oncoming car on the first pass, timed to meet the probe mid-aisle.
    if rng.random() < 0.5:
        v = float(rng.uniform(2.5, 4.0))
        xs, ys = F.xy(x_end + 8.0, 1.9)
        path = straight_path(float(xs), float(ys), float(F.heading(np.pi)), x_end + 40.0)
        t_meet = _time_of(traj, 25.0 + x_end / 2)
        t_a = t_meet - (x_end + 8.0 - x_end / 2) / v
        L.movers.append(
            _traffic_car(
                path,
                np.array([t_a, t_a + (x_end + 40.0) / v]),
                np.array([0.0, x_end + 40.0]),
                "oncoming",
                rng,
            )
        )
    # Sometimes someone walks down the aisle's edge while the probe is in the lot.
    if rng.random() < 0.5:
        fwd = bool(rng.random() < 0.5)
        t_a = traj.t_start + float(rng.uniform(0.0, 20.0))
        lx0 = -5.0 if fwd else x_end + 5.0
        L.movers.append(
            _pedestrian(
                F,
                lx0,
                float(rng.choice([-1, 1])) * (aisle_w / 2 - 0.9),
                fwd,
                x_end + 10.0,
                t_a,
                rng,
            )
        )
    return _scene(
        "lot",
        _doc(build_lot),
        proj,
        L,
        traj,
        probe_vehicle(opt.vehicle_id),
        {
            "stalls_per_row": [n_a, n_b],
            "stall_width_m": round(stall_w, 3),
            "aisle_m": aisle_w,
            "occupancy": round(occ, 3),
            "back_rows": opt.back_rows,
            "speed_mph": [round(v1 / MPH, 2), round(v2 / MPH, 2)],
            **({"pass": passes} if passes else {}),
            **({"background": bg.summary()} if bg else {}),
        },
        habits=bg.habits if bg else None,
    )


# ----------------------------------------------------------------------- angled

# An angled lot off one-way aisles (US practice): stalls at 45-70 degrees to the aisle, 2.6-
# 2.75 m wide across the cars' axis, their slanted sides as long as a 5.8 x 2.1 m design car
# needs (agent.lab.sim.rows.angled_side_m) and a little more; one-way aisles 13-18 ft.
ANGLED_DEG = (45.0, 70.0)
ANGLED_AISLE_M = (4.0, 5.5)
ANGLED_SIDE_SLACK = (1.0, 1.05)


def build_angled(opt: SceneOptions) -> Scene:
    """An off-street lot of angled stalls (45-70 degrees, parallelograms in the map) on both
    sides of a one-way aisle, 14-20 a row; the probe drives the aisle once at 5-10 mph."""
    rng = np.random.default_rng([opt.seed, 5])
    lat0, lon0 = 42.28075, -83.74330  # a downtown surface lot
    proj = UtmProjection.for_point(lat0, lon0)
    x0, y0 = proj.forward(lat0, lon0)
    F = Frame(float(x0), float(y0), math.radians(23.0))
    theta = float(rng.uniform(*ANGLED_DEG))
    n_r = opt.stalls or int(rng.integers(14, 21))
    n_l = opt.stalls or int(rng.integers(14, 21))
    stall_w = float(rng.uniform(2.6, 2.75))
    side_len = angled_side_m(theta) * float(rng.uniform(*ANGLED_SIDE_SLACK))
    aisle_w = float(rng.uniform(*ANGLED_AISLE_M))
    occ = opt.occupancy if opt.occupancy is not None else float(rng.uniform(0.55, 0.8))
    speed = (opt.speed_mph or float(rng.uniform(5.0, 10.0))) * MPH
    t0 = opt.start_utc
    t_span = (t0, t0 + 600.0)
    half = aisle_w / 2
    t = math.radians(theta)
    pitch = stall_w / math.sin(t)
    depth = row_depth_m(side_len, theta)
    shift = depth / math.tan(t)
    # What may stand out into the one-way aisle past the stall ends: the probe drives its
    # middle, with 0.4 m to spare for its wander.
    aisle_room = half - PROBE_WIDTH_M / 2 - 0.4
    bg = Background.for_scene(opt.background, opt.seed, 5, street=False)
    bd_r = draw_backdrop(bg.rng, occ) if bg else None
    bd_l = draw_backdrop(bg.rng, occ) if bg else None
    L = _Layout()
    # Both rows lean with the one-way traffic (+x): the right row at theta, the left one
    # built from a frame turned round at 180 - theta (its R-/L-001 where the probe enters
    # and leaves, as in the lot).
    FR = F.compose(0.0, -half, 0.0)
    nose_in_row(
        L,
        FR,
        rng,
        "R",
        n_r,
        stall_w,
        choose_occupied(rng, n_r, occ),
        stall_len=side_len,
        t_span=t_span,
        turnover_per_h=opt.turnover_per_h,
        occupancy=occ,
        theta_deg=theta,
        aisle_room_m=aisle_room,
        **_row_kw(bg, bd_r),
    )
    x_l = n_l * pitch + shift
    FL = F.compose(x_l, half, np.pi)
    nose_in_row(
        L,
        FL,
        rng,
        "L",
        n_l,
        stall_w,
        choose_occupied(rng, n_l, occ),
        stall_len=side_len,
        t_span=t_span,
        turnover_per_h=opt.turnover_per_h,
        occupancy=occ,
        theta_deg=180.0 - theta,
        aisle_room_m=aisle_room,
        **_row_kw(bg, bd_l),
    )
    x_end = max(n_r * pitch + shift, x_l)
    # End islands with a light pole, curbs facing the aisle.
    for side in (-1, 1):
        y_mid = side * (half + depth / 2)
        L.reflector(F, KIND_POLE, -1.8, y_mid, rng)
        L.reflector(F, KIND_POLE, x_end + 1.8, y_mid, rng)
        L.curb(F, -0.6, side * (half + 0.3), -0.6, side * (half + depth))
        L.curb(F, x_end + 0.6, side * (half + 0.3), x_end + 0.6, side * (half + depth))
    if bg:
        _lay_backdrop(
            L, FR, bg, bd_r, "RX", n_r, stall_w, theta, side_len, t_span, opt.turnover_per_h
        )
        _lay_backdrop(
            L, FL, bg, bd_l, "LX", n_l, stall_w, 180.0 - theta, side_len, t_span, opt.turnover_per_h
        )
        for side in (-1, 1):
            y_lo, y_hi = sorted((side * (half + 0.5), side * (half + depth - 0.3)))
            for x_lo, x_hi, x_pole in ((-3.4, -0.8, -1.8), (x_end + 0.8, x_end + 3.4, x_end + 1.8)):
                lay_island(
                    L,
                    F,
                    bg.rng,
                    x_lo,
                    x_hi,
                    y_lo,
                    y_hi,
                    False,
                    [(x_pole, side * (half + depth / 2))],
                )
    lane = 0.0  # a one-way aisle is driven down its middle
    sx, sy = F.xy(-25.0, lane)
    b = PathBuilder(float(sx), float(sy), float(F.heading(0.0)), speed)
    if opt.pass_style == "normal":
        b.straight(25.0 + x_end + 20.0)
        passes = {}
    else:
        b.straight(20.0)
        passes = _lay_pass(b, 5.0 + x_end, speed, opt, 51)
        b.straight(20.0)
    traj = build_trajectory(b, t0, rng, wander_m=opt.wander_m)
    # Sometimes someone walks along the aisle's edge while the probe is in the lot.
    if rng.random() < 0.4:
        fwd = bool(rng.random() < 0.5)
        t_a = traj.t_start + float(rng.uniform(0.0, 15.0))
        lx0 = -5.0 if fwd else x_end + 5.0
        y_walk = float(rng.choice([-1, 1])) * (half - 0.5)
        L.movers.append(_pedestrian(F, lx0, y_walk, fwd, x_end + 10.0, t_a, rng))
    return _scene(
        "angled",
        _doc(build_angled),
        proj,
        L,
        traj,
        probe_vehicle(opt.vehicle_id),
        {
            "stalls_per_row": [n_r, n_l],
            "angle_deg": round(theta, 2),
            "stall_width_m": round(stall_w, 3),
            "stall_side_m": round(side_len, 3),
            "aisle_m": round(aisle_w, 3),
            "occupancy": round(occ, 3),
            "speed_mph": round(speed / MPH, 2),
            **({"pass": passes} if passes else {}),
            **({"background": bg.summary()} if bg else {}),
        },
        habits=bg.habits if bg else None,
    )


# ----------------------------------------------------------------------- street

LANE_W = 3.3
PARK_W = 2.4
PROBE_LANE_Y = -LANE_W / 2 + 0.25  # drivers keep a little away from the parked cars
# Where the pedestrians walk, behind the right and the left curb (their line, below, +-0.75 m).
SIDEWALK_R_M = (1.45, 2.95)
SIDEWALK_L_M = (1.35, 2.85)


@dataclass
class _StreetInfo:
    length_m: float
    x_intersection: float
    stop_x: float  # where the probe's front stops at the all-way stop (local x)


def _street_layout(
    L: _Layout,
    F: Frame,
    rng,
    opt: SceneOptions,
    n_stalls: int,
    occ: float,
    t_span: tuple[float, float],
    prefix: str = "",
    bg: Background | None = None,
) -> _StreetInfo:
    """A two-way street along local +x, centreline y = 0, parallel parking on the right
    (south) side in groups between driveways, hydrant zones and a cross street with an
    all-way stop; trees, poles and signs in the tree lawns; curbs as clutter lines; with
    background the frontages behind both tree lawns and the place's parking habits."""
    curb_r = -(LANE_W + PARK_W)  # right curb line
    curb_l = LANE_W  # left curb (no parking on that side)
    stall_len = float(rng.uniform(6.1, 7.0))
    occupied = choose_occupied(rng, n_stalls, occ)
    x = 25.0  # no parking in the first 25 m (a bus stop / the corner)
    placed = 0
    gaps_r: list[tuple[float, float]] = []  # curb cuts on the right
    x_int = None
    parked: list[tuple[Curbside, int]] = []
    stall_group: list[int] = []
    while placed < n_stalls:
        size = min(int(rng.integers(3, 8)), n_stalls - placed)
        group = len(set(stall_group))
        for _ in range(size):
            i = placed
            lx = np.array([x, x + stall_len, x + stall_len, x])
            ly = np.array([curb_r, curb_r, curb_r + PARK_W, curb_r + PARK_W])
            px, py = F.xy(lx, ly)
            st = Stall(f"{prefix}S-{i + 1:03d}", "parallel", np.stack([px, py], -1))
            st.occupied = occupancy_intervals(
                rng, bool(occupied[i]), occ, *t_span, opt.turnover_per_h
            )
            idx = len(L.stalls)
            L.stalls.append(st)
            for t_on, t_off in st.occupied:
                length, width, rcs = draw_car(rng)
                room = max(stall_len - length, 0.0)
                cx_l = x + stall_len / 2 + rng.uniform(-0.4, 0.4) * room
                cy_l = curb_r + rng.uniform(0.12, 0.45) + width / 2
                yaw = float(np.clip(rng.normal(0.0, np.radians(1.5)), -0.06, 0.06))
                c = Curbside(
                    i,
                    group,
                    x,
                    stall_len,
                    KIND_CAR,
                    length,
                    width,
                    rcs,
                    cx_l,
                    cy_l,
                    yaw,
                    t_on,
                    t_off,
                )
                if bg:
                    curbside_habits(c, bg.habits, bg.rng, curb_r)
                parked.append((c, idx))
            stall_group.append(group)
            x += stall_len
            placed += 1
        if placed >= n_stalls:
            break
        if x_int is None and placed >= n_stalls // 2:
            # The cross street: no parking within 6 m of it, 12 m wide, curbs turn the corner.
            x_int = x + 6.0 + 6.0
            gaps_r.append((x + 6.0, x + 18.0))
            x += 24.0
            continue
        r = rng.random()
        if r < 0.65:  # a driveway: a curb cut, no stalls
            w = float(rng.uniform(3.5, 7.0))
            gaps_r.append((x + 0.8, x + 0.8 + w))
            x += w + 1.6
        elif r < 0.9:  # a hydrant: no parking 4.6 m (15 ft) either side
            L.reflector(F, KIND_HYDRANT, x + 4.6, curb_r - 0.6, rng)
            x += 9.2
        else:  # a signed no-parking stretch
            L.reflector(F, KIND_SIGN, x + 0.5, curb_r - 0.4, rng)
            x += float(rng.uniform(5.0, 10.0))
    if bg:
        settle_curbside([c for c, _ in parked], stall_group, bg.rng)
    for c, idx in parked:
        cx, cy = F.xy(c.cx, c.cy)
        L.vehicle(
            c.kind, cx, cy, float(F.heading(c.yaw)), c.length, c.width, c.rcs, c.t_on, c.t_off, idx
        )
    length = x + 30.0
    if x_int is None:
        x_int = length + 20.0  # too few stalls for a cross street: it lies past the end
        length = x_int + 30.0
        gaps_r.append((x_int - 6.0, x_int + 6.0))
    # Curbs, broken at the curb cuts and the cross street.
    edges = [-20.0]
    for a, c in sorted(gaps_r):
        edges += [a, c]
    edges.append(length + 20.0)
    for a, c in zip(edges[0::2], edges[1::2], strict=True):
        L.curb(F, a, curb_r, c, curb_r)
    L.curb(F, -20.0, curb_l, x_int - 6.0, curb_l)
    L.curb(F, x_int + 6.0, curb_l, length + 20.0, curb_l)
    for cx_ in (x_int - 6.0, x_int + 6.0):  # the cross street's curbs
        L.curb(F, cx_, curb_r, cx_, curb_r - 25.0)
        L.curb(F, cx_, curb_l, cx_, curb_l + 25.0)
    # Tree lawns: street trees every 9-15 m, utility poles every 35-50 m, off the corners.
    for y_tree, y_pole in ((curb_r - 0.8, curb_r - 0.5), (curb_l + 0.9, curb_l + 0.6)):
        t = float(rng.uniform(2, 10))
        while t < length:
            if abs(t - x_int) > 9.0:
                L.reflector(F, KIND_TREE, t, y_tree + rng.normal(0, 0.1), rng)
            t += float(rng.uniform(9.0, 15.0))
        t = float(rng.uniform(5, 30))
        while t < length:
            if abs(t - x_int) > 9.0:
                L.reflector(F, KIND_POLE, t, y_pole, rng)
            t += float(rng.uniform(35.0, 50.0))
    # Stop signs on the near corners.
    L.reflector(F, KIND_SIGN, x_int - 7.0, curb_r - 0.4, rng)
    L.reflector(F, KIND_SIGN, x_int + 7.0, curb_l + 0.4, rng)
    if bg:
        # The frontages behind both tree lawns, clear of the sidewalks where the pedestrians
        # walk (SIDEWALK_*: their line +-0.75 m) and broken at the curb cuts.
        right = lay_frontage(
            L, F, bg.rng, curb_r, -1.0, -20.0, length + 20.0, sorted(gaps_r), SIDEWALK_R_M
        )
        left = lay_frontage(
            L,
            F,
            bg.rng,
            curb_l,
            1.0,
            -20.0,
            length + 20.0,
            [(x_int - 6.0, x_int + 6.0)],
            SIDEWALK_L_M,
        )
        bg.note("frontage_m", {"right": _rounded(right), "left": _rounded(left)})
        kinds = [c.kind for c, _ in parked]
        bg.note("vehicles", {str(k): kinds.count(k) for k in sorted(set(kinds))})
    return _StreetInfo(length, x_int, x_int - 7.5)


def _rounded(d: dict) -> dict:
    return {k: round(v, 1) for k, v in d.items()}


def _street_traffic(
    L: _Layout, F: Frame, rng, info: _StreetInfo, t_from: float, t_to: float, per_min: float
) -> None:
    """Oncoming cars in the other lane (they stop at the all-way stop too) and people on
    both sidewalks, over [t_from, t_to]."""
    length = info.length_m + 120.0
    xs, ys = F.xy(info.length_m + 60.0, LANE_W / 2)
    path = straight_path(float(xs), float(ys), float(F.heading(np.pi)), length)
    s_stop = (info.length_m + 60.0) - (info.x_intersection + 7.5) - 2.4
    t = t_from - 30.0 + float(rng.exponential(60.0 / per_min)) if per_min > 0 else t_to
    while t < t_to:
        v = float(rng.uniform(9.5, 13.5))
        t_k, s_k = _stop_and_go(t, v, length, s_stop, float(rng.uniform(0.5, 1.5)))
        L.movers.append(_traffic_car(path, t_k, s_k, "oncoming", rng))
        # At least 4 s apart, so that two cars never share the stop line.
        t += max(4.0, float(rng.exponential(60.0 / per_min)))
    # Pedestrians: about one a minute on each side, walking 60-200 m.
    for y in (-(LANE_W + PARK_W) - 2.2, LANE_W + 2.1):
        t = t_from + float(rng.exponential(60.0))
        while t < t_to:
            fwd = bool(rng.random() < 0.5)
            walk = float(rng.uniform(60.0, 200.0))
            lx0 = float(rng.uniform(0.0, info.length_m))
            L.movers.append(_pedestrian(F, lx0, y, fwd, walk, t, rng))
            t += float(rng.exponential(60.0))


def _crossing_cars(
    L: _Layout, F: Frame, rng, info: _StreetInfo, t_stop: float, dwell: float
) -> None:
    """Cars on the cross street that go through while the probe waits at the stop."""
    n = int(rng.integers(1, 3))
    for k in range(n):
        north = bool(rng.random() < 0.5)
        lane_x = info.x_intersection + (LANE_W / 2 if north else -LANE_W / 2)
        y_from = -40.0 if north else 40.0
        xs, ys = F.xy(lane_x, y_from)
        path = straight_path(
            float(xs), float(ys), float(F.heading(np.pi / 2 if north else -np.pi / 2)), 80.0
        )
        v = float(rng.uniform(5.0, 8.0))
        # Through the intersection centre around the middle of the probe's wait.
        t_mid = t_stop + dwell * (0.35 + 0.3 * k)
        t_a = t_mid - 40.0 / v
        L.movers.append(
            _traffic_car(
                path, np.array([t_a, t_a + 80.0 / v]), np.array([0.0, 80.0]), "crossing", rng
            )
        )


def build_street(opt: SceneOptions) -> Scene:
    """A two-way street with parallel parking on the right, driveways, trees, poles and
    hydrants, oncoming and same-direction traffic, pedestrians, an all-way stop; 10-25 mph."""
    rng = np.random.default_rng([opt.seed, 3])
    lat0, lon0 = 42.29182, -83.71852  # Bonisteel Blvd
    proj = UtmProjection.for_point(lat0, lon0)
    x0, y0 = proj.forward(lat0, lon0)
    F = Frame(float(x0), float(y0), math.radians(-17.0))
    n = opt.stalls or int(rng.integers(36, 46))
    occ = opt.occupancy if opt.occupancy is not None else float(rng.uniform(0.55, 0.85))
    speed = (opt.speed_mph or float(rng.uniform(13.0, 20.0))) * MPH
    L = _Layout()
    t0 = opt.start_utc
    bg = Background.for_scene(opt.background, opt.seed, 3, street=True)
    info = _street_layout(L, F, rng, opt, n, occ, (t0, t0 + 600.0), bg=bg)
    leader = rng.random() < 0.45
    follower = rng.random() < 0.45
    # The leader keeps the probe's motion tau seconds ahead plus a gap of centres: stopped,
    # the leader waits at the stop line and the probe lead_gap behind it, and the probe
    # waits tau + 1-3 s so that it sees the leader stand and then pull away.
    lead_gap = float(rng.uniform(8.5, 11.0))
    tau = float(rng.uniform(2.0, 3.5))
    sx, sy = F.xy(-15.0, PROBE_LANE_Y)
    b = PathBuilder(float(sx), float(sy), float(F.heading(0.0)), speed)
    stop_front = info.stop_x - (lead_gap if leader else 0.0)
    b.straight(15.0 + stop_front - PROBE_LENGTH_M / 2)
    s_stop = b.length_m
    crossing = (not leader) and rng.random() < 0.6
    if leader:
        dwell = tau + float(rng.uniform(1.0, 3.0))
    else:
        dwell = float(rng.uniform(4.0, 7.0) if crossing else rng.uniform(1.0, 3.0))
    b.stop(dwell)
    b.straight(info.length_m + 10.0 - (stop_front - PROBE_LENGTH_M / 2))
    traj = build_trajectory(b, t0, rng, wander_m=opt.wander_m)
    per_min = opt.traffic_per_min if opt.traffic_per_min is not None else float(rng.uniform(4, 8))
    _street_traffic(L, F, rng, info, traj.t_start, traj.t_end, per_min)
    if leader:
        L.movers.append(_leader(traj, True, tau, lead_gap, traj.t_start, traj.t_end, rng))
    if follower:
        L.movers.append(
            _leader(
                traj,
                False,
                float(rng.uniform(1.5, 3.0)),
                float(rng.uniform(8.0, 11.0)),
                traj.t_start,
                traj.t_end,
                rng,
            )
        )
    if crossing:
        _crossing_cars(L, F, rng, info, _time_of(traj, s_stop), dwell)
    return _scene(
        "street",
        _doc(build_street),
        proj,
        L,
        traj,
        probe_vehicle(opt.vehicle_id),
        {
            "stalls": n,
            "occupancy": round(occ, 3),
            "speed_mph": round(speed / MPH, 2),
            "street_length_m": round(info.length_m, 1),
            "oncoming_per_min": round(per_min, 2),
            "leader": leader,
            "follower": follower,
            "crossing_traffic": crossing,
            "stop_s": round(dwell, 2),
            "frame": [F.x0_m, F.y0_m, -17.0],
            **({"background": bg.summary()} if bg else {}),
        },
        habits=bg.habits if bg else None,
    )


# ------------------------------------------------------------------------- long


def build_long(opt: SceneOptions) -> Scene:
    """A long trip for benchmarks: laps of a loop that takes the street (eastbound, parking
    on the right) and a lot's aisle (westbound), >= 30 minutes of driving by default."""
    rng = np.random.default_rng([opt.seed, 4])
    lat0, lon0 = 42.29182, -83.71852
    proj = UtmProjection.for_point(lat0, lon0)
    x0, y0 = proj.forward(lat0, lon0)
    F = Frame(float(x0), float(y0), math.radians(-17.0))
    duration = opt.duration_s if opt.duration_s is not None else 1800.0
    t0 = opt.start_utc
    t_span = (t0, t0 + duration + 600.0)
    L = _Layout()
    n_street = opt.stalls or 40
    occ_s = opt.occupancy if opt.occupancy is not None else float(rng.uniform(0.55, 0.85))
    occ_l = opt.occupancy if opt.occupancy is not None else float(rng.uniform(0.60, 0.75))
    bg_street = Background.for_scene(opt.background, opt.seed, 41, street=True)
    bg_lot = Background.for_scene(opt.background, opt.seed, 42, street=False)
    info = _street_layout(L, F, rng, opt, n_street, occ_s, t_span, bg=bg_street)
    Ls = info.length_m + 10.0  # the street straight from x = -10
    R = 9.0
    conn = 40.0
    # The bottom road runs west at y_b; the lot's aisle is a stretch of it.
    y_b = PROBE_LANE_Y - 2 * R - conn
    n_row = 22
    stall_w = float(rng.uniform(2.6, 2.75))
    lot_x_start = 0.5 * (Ls - n_row * stall_w) - 10.0  # the aisle's entry end (east side)
    lot_lane = 0.9
    # Lot frame: local +x along the probe's westbound travel, aisle centre lot_lane left.
    F_lot = F.compose(Ls - 10.0 - lot_x_start, y_b - lot_lane, np.pi)
    _lot_rows(L, F_lot, rng, opt, n_row, n_row, stall_w, occ_l, 7.3, t_span, prefix="L", bg=bg_lot)
    laps: list[tuple] = []
    sx, sy = F.xy(-10.0, PROBE_LANE_Y)
    b = PathBuilder(float(sx), float(sy), float(F.heading(0.0)), 6.0)
    lot_len = n_row * stall_w + 20.0

    def add_lap() -> float:
        """Lays one lap down; returns a rough estimate of its driving time."""
        v_street = (opt.speed_mph or float(rng.uniform(13.0, 20.0))) * MPH
        v_lot = (opt.speed_mph or float(rng.uniform(5.0, 10.0))) * MPH
        leader = rng.random() < 0.3
        gap = float(rng.uniform(8.5, 11.0))
        tau = float(rng.uniform(2.0, 3.5))
        stop_front = info.stop_x - (gap if leader else 0.0)
        first = 10.0 + stop_front - PROBE_LENGTH_M / 2
        s_lap0 = b.length_m
        b.straight(first, v_street)
        dwell = (tau if leader else 0.0) + float(rng.uniform(1.0, 3.0))
        b.stop(dwell)
        b.straight(Ls - first, v_street)
        s_street_end = b.length_m
        b.arc(R, -90.0, 5.0).straight(conn, 8.0).arc(R, -90.0, 5.0)
        b.straight(lot_x_start - 10.0, 6.0).straight(lot_len, v_lot)
        b.straight(Ls - lot_x_start + 10.0 - lot_len, 6.0)
        b.arc(R, -90.0, 5.0).straight(conn, 8.0).arc(R, -90.0, 5.0)
        laps.append((s_lap0, s_street_end, leader, gap, tau))
        return (
            Ls / v_street
            + dwell
            + 6.0
            + lot_len / v_lot
            + (Ls - lot_len) / 6.0
            + 2 * conn / 8.0
            + 4 * (R * np.pi / 2) / 4.0
        )

    t_est = 0.0
    while t_est < duration or not laps:
        t_est += add_lap()
    traj = build_trajectory(b, t0, rng, wander_m=opt.wander_m)
    while traj.t_end - traj.t_start < duration:  # the estimate was short: one more lap
        add_lap()
        traj = build_trajectory(b, t0, rng, wander_m=opt.wander_m)
    per_min = opt.traffic_per_min if opt.traffic_per_min is not None else 5.0
    _street_traffic(L, F, rng, info, traj.t_start, traj.t_end, per_min)
    for s_lap0, s_end, leader, gap, tau in laps:
        if leader:  # only while the probe is on the street; it turns off out of range
            t_on = _time_of(traj, s_lap0)
            t_off = _time_of(traj, s_end) - 4.0
            L.movers.append(_leader(traj, True, tau, gap, t_on, t_off, rng))
    return _scene(
        "long",
        _doc(build_long),
        proj,
        L,
        traj,
        probe_vehicle(opt.vehicle_id),
        {
            "laps": len(laps),
            "street_stalls": n_street,
            "lot_stalls_per_row": n_row,
            "street_occupancy": round(occ_s, 3),
            "lot_occupancy": round(occ_l, 3),
            "duration_s": round(traj.t_end - traj.t_start, 1),
            "turnover_per_h": opt.turnover_per_h,
            "oncoming_per_min": per_min,
            **(
                {"background": {"street": bg_street.summary(), "lot": bg_lot.summary()}}
                if bg_street and bg_lot
                else {}
            ),
        },
    )


# ------------------------------------------------------------------------ dense

# Issue 14's dense trip: a big surface lot (a mall's) in two blocks of aisles, driven as a
# serpentine so that every row is passed once, ~20 minutes and ~2,000 stalls by default.
DENSE_STALLS = 2000  # stalls passed (SceneOptions.stalls overrides)
DENSE_ROW_MAX = 27  # stalls a row at most: lots break their rows with islands and cross aisles
DENSE_OCCUPANCY = (0.75, 0.9)  # a busy lot on a weekday afternoon
DENSE_END_ZONE_M = 6.15  # a row's end to the cross aisle's centre: a 2.5 m island, half an aisle
DENSE_TURN_R_M = 5.5  # the probe's turns between the aisles and the cross aisles
DENSE_LANE_M = 0.9  # the probe keeps this far right of an aisle's centre
DENSE_ONCOMING = 0.3  # share of aisles with a car coming the other way
DENSE_PEDESTRIAN = 0.3  # share of aisles with someone walking along it
DENSE_SIGN = 0.5  # share of a row's ends with a sign (stop, one way, no parking)
# What its sensors report in such a lot (agent.lab.sim.radar_model.RadarParams): each body
# resolved into objects every 0.5 m of the outline it shows, the pavement's and curbs'
# clutter of a busy lot, 64 objects a cycle (the DBC's NofObjects holds 255, an ARS408's
# object list up to 100; 64 objects with their quality and extended frames take ~46 ms of
# a 60-72 ms cycle on a 500 kbit/s bus: each sensor is on its own bus, see probe_vehicle).
DENSE_RADAR = {
    "scatter_spacing_m": 0.18,
    "scatter_max": 30,
    "max_objects": 64,
    "ground_clutter_per_cycle": 8.0,
    "curb_clutter_per_m": 0.2,
}


def build_dense(opt: SceneOptions) -> Scene:
    """A dense lot for the benchmarks: two blocks of 2 x N aisles with rows of up to 27
    perpendicular stalls on both sides (75-90 % occupied), the rows back to back, hedges,
    walls or fences at the edges, islands with poles, shrubs and signs, oncoming cars and
    pedestrians; the probe drives a serpentine through every aisle at 5-10 mph, ~2,000
    stalls in ~20 minutes, its radars reporting 30-60 objects a cycle each (DENSE_RADAR)."""
    rng = np.random.default_rng([opt.seed, 6])
    lat0, lon0 = 42.24170, -83.74400  # Briarwood Mall's lot
    proj = UtmProjection.for_point(lat0, lon0)
    x0, y0 = proj.forward(lat0, lon0)
    F = Frame(float(x0), float(y0), math.radians(4.0))
    target = opt.stalls or DENSE_STALLS
    # N aisles per block (odd: the last aisle of the first block runs on into the second's)
    n_aisle = max(1, math.ceil(target / (4 * DENSE_ROW_MAX)))
    n_aisle += 1 - n_aisle % 2
    n = max(3, math.ceil(target / (4 * n_aisle)))
    stall_w = float(rng.uniform(2.6, 2.75))
    aisle_w = 7.3
    half = aisle_w / 2
    occ = opt.occupancy if opt.occupancy is not None else float(rng.uniform(*DENSE_OCCUPANCY))
    t0 = opt.start_utc
    t_span = (t0, t0 + 3600.0)
    bg = Background.for_scene(opt.background, opt.seed, 6, street=False)
    gaps = rng.uniform(*BACK_TO_BACK_GAP_M, max(n_aisle - 1, 0))
    y_k = np.concatenate([[0.0], np.cumsum(2 * (half + 5.5) + gaps)])
    row_len = n * stall_w
    xa = [0.0, row_len + 4 * DENSE_END_ZONE_M]  # each block's rows start here
    x_w, x_m = -DENSE_END_ZONE_M, row_len + DENSE_END_ZONE_M  # cross aisles' centres
    x_e = xa[1] + row_len + DENSE_END_ZONE_M
    L = _Layout()
    for c in (0, 1):
        for k in range(n_aisle):
            # Behind an inner row stands the next aisle's row (laid by that aisle), behind an
            # outer one what stands at a lot's edge (drawn: a hedge, wall or fence, open
            # ground, a neighbour's unmapped row).
            bds, laid = [], []
            for k_next in (k - 1, k + 1):
                if 0 <= k_next < n_aisle:
                    gap = float(gaps[min(k, k_next)])
                    bds.append(Backdrop("row", gap, True, occupancy=occ))
                    laid.append(True)
                else:
                    bd = draw_backdrop(bg.rng, occ) if bg else Backdrop("open", 0.0)
                    bds.append(replace(bd, mapped=False))
                    laid.append(False)
            F_aisle = F.compose(xa[c], float(y_k[k]), 0.0)
            _lot_rows(
                L, F_aisle, rng, opt, n, n, stall_w, occ, aisle_w, t_span,
                prefix=f"{'WE'[c]}{k + 1:02d}", bg=bg, backdrops=(bds[0], bds[1]),
                neighbours=(laid[0], laid[1]),
            )  # fmt: skip
            for x_sign in (-2.0, row_len + 2.0):
                if rng.random() < DENSE_SIGN:
                    L.reflector(F_aisle, KIND_SIGN, x_sign, -(half + 0.4), rng)
    # The lot's outer edges beyond the outer cross aisles: a curb, a hedge, wall or fence.
    y_lo, y_hi = -(half + 5.5 + 4.0), float(y_k[-1]) + half + 5.5 + 4.0
    for x_edge, heading in ((x_w - half, -np.pi / 2), (x_e + half, np.pi / 2)):
        start = y_hi if heading < 0 else y_lo
        F_edge = F.compose(x_edge, start, heading)
        L.curb(F_edge, 0.0, 0.0, y_hi - y_lo, 0.0)
        if bg:
            kind = (KIND_HEDGE, KIND_FENCE, KIND_WALL)[int(bg.rng.integers(0, 3))]
            gap = float(bg.rng.uniform(*PERIMETER_GAP_M))
            lay_perimeter(L, F_edge, bg.rng, 0.0, y_hi - y_lo, -gap, kind)
    # The route: in at the first aisle, a serpentine north through the first block, the
    # last aisle on into the second block, a serpentine south through it, out.
    R, lane = DENSE_TURN_R_M, DENSE_LANE_M
    v_turn, v_cross = 2.4, 3.0
    sx, sy = F.xy(x_w - 20.0, -lane)
    b = PathBuilder(float(sx), float(sy), float(F.heading(0.0)), v_cross)
    passes = []  # (aisle frame, eastbound, s where the probe passes the block's middle, speed)

    def aisle(c: int, k: int, east: bool, length: float, x_from: float) -> None:
        v = (opt.speed_mph or float(rng.uniform(5.0, 10.0))) * MPH
        s_mid = b.length_m + abs(xa[c] + row_len / 2 - x_from)
        passes.append((F.compose(xa[c], float(y_k[k]), 0.0), east, s_mid, v))
        b.straight(length, v)

    def turn(left: bool, dy: float) -> None:
        sign = 1.0 if left else -1.0
        b.arc(R, sign * 90.0, v_turn).straight(dy - 2 * R, v_cross).arc(R, sign * 90.0, v_turn)

    last = n_aisle - 1
    if n_aisle == 1:
        aisle(0, 0, True, x_e - x_w + 40.0, x_w - 20.0)
    else:
        aisle(0, 0, True, x_m + lane - R - (x_w - 20.0), x_w - 20.0)
        for k in range(1, last):
            east = k % 2 == 0  # odd aisles westbound: a left turn at the east end
            turn(not east, float(y_k[k] - y_k[k - 1]) + (-2 * lane if east else 2 * lane))
            x_from = x_w + lane + R if east else x_m + lane - R
            aisle(0, k, east, x_m - x_w - 2 * R, x_from)
        turn(False, float(y_k[last] - y_k[last - 1]) - 2 * lane)
        aisle(0, last, True, x_e - x_w - 2 * lane - 2 * R, x_w + lane + R)
        for k in range(last - 1, -1, -1):
            east = (last - k) % 2 == 0  # going south: right at the east end, left mid-lot
            turn(east, float(y_k[k + 1] - y_k[k]) + (2 * lane if east else -2 * lane))
            x_from = x_m - lane + R if east else x_e - lane - R
            length = x_e - x_m - 2 * R if k > 0 else x_e + 20.0 - x_from
            aisle(1, k, east, length, x_from)
    traj = build_trajectory(b, t0, rng, wander_m=opt.wander_m)
    mid = row_len / 2
    for F_a, east, s_mid, _v in passes:
        # A car coming the other way, timed to meet the probe mid-block; someone walking.
        sgn = 1.0 if east else -1.0
        t_mid = _time_of(traj, s_mid)
        if rng.random() < DENSE_ONCOMING:
            v = float(rng.uniform(2.5, 4.0))
            xs, ys = F_a.xy(mid + sgn * 45.0, sgn * 1.9)
            path = straight_path(float(xs), float(ys), float(F_a.heading(np.pi * east)), 90.0)
            t_a = t_mid - 45.0 / v
            t_k, s_k = np.array([t_a, t_a + 90.0 / v]), np.array([0.0, 90.0])
            L.movers.append(_traffic_car(path, t_k, s_k, "oncoming", rng))
        if rng.random() < DENSE_PEDESTRIAN:
            fwd = bool(rng.random() < 0.5)
            t_a = t_mid - float(rng.uniform(5.0, 25.0))
            y_walk = float(rng.choice([-1, 1])) * (half - 0.9)
            L.movers.append(
                _pedestrian(F_a, mid - 30.0 if fwd else mid + 30.0, y_walk, fwd, 60.0, t_a, rng)
            )
    return _scene(
        "dense",
        _doc(build_dense),
        proj,
        L,
        traj,
        probe_vehicle(opt.vehicle_id, own_buses=True),
        {
            "aisles_per_block": n_aisle,
            "stalls_per_row": n,
            "stall_width_m": round(stall_w, 3),
            "occupancy": round(occ, 3),
            "speed_mph": [round(p[3] / MPH, 2) for p in passes],
            "duration_s": round(traj.t_end - traj.t_start, 1),
            **({"background": bg.summary()} if bg else {}),
        },
        habits=bg.habits if bg else None,
        radar=dict(DENSE_RADAR),
    )


SCENES: dict[str, Callable[[SceneOptions], Scene]] = {
    "pilot": build_pilot,
    "lot": build_lot,
    "angled": build_angled,
    "street": build_street,
    "long": build_long,
    "dense": build_dense,
}


def scene_descriptions() -> dict[str, str]:
    return {k: " ".join((f.__doc__ or "").split()) for k, f in SCENES.items()}


def build_scene(name: str, opt: SceneOptions) -> Scene:
    if name not in SCENES:
        raise KeyError(name)
    scene = SCENES[name](opt)
    # Which stall a vehicle over a line or past an end takes (agent.lab.sim.stall_truth).
    taken = settle_truth(scene.stalls, scene.objects)
    if taken:
        scene.params["stalls_taken_by_a_neighbour"] = [scene.stalls[k].id for k in taken]
    scene.params = {"scene": name, "options": asdict(opt), "resolved": scene.params}
    return scene


def scene_from_parts(
    name: str,
    route: Callable[[Frame], PathBuilder],
    cars: list[tuple[float, float, float, float, float]] = (),
    reflectors: list[tuple[int, float, float]] = (),
    movers: Callable[[Frame, Trajectory, np.random.Generator], list[Mover]] | None = None,
    curbs: list[tuple[float, float, float, float]] = (),
    opt: SceneOptions | None = None,
    lat0: float = 42.2900,
    lon0: float = -83.7200,
    theta_deg: float = 0.0,
    extended: list[tuple[int, float, float, float, float]] = (),
    vehicles: list[tuple[int, float, float, float, float, float, float]] = (),
    stalls: list[tuple[str, str, list[tuple[float, float]]]] = (),
) -> tuple[Scene, Frame]:
    """A hand-made scene in a local frame at (lat0, lon0) turned by theta: ``route(F)`` lays
    the probe's path, ``cars`` are (x, y, heading_rad, length, width) in the local frame,
    ``reflectors`` (kind, x, y), ``extended`` hedges, walls and fences (kind, x0, y0, x1, y1)
    along their centre lines, ``vehicles`` (kind, x, y, heading_rad, length, width, rcs),
    ``stalls`` (id, kind, local corners), ``movers(F, trajectory, rng)`` the traffic. For
    tests and experiments; the truth of the stalls follows agent.lab.sim.stall_truth."""
    opt = opt or SceneOptions()
    rng = np.random.default_rng([opt.seed, 99])
    proj = UtmProjection.for_point(lat0, lon0)
    x0, y0 = proj.forward(lat0, lon0)
    F = Frame(float(x0), float(y0), math.radians(theta_deg))
    L = _Layout()
    for x, y, h, length, width in cars:
        wx, wy = F.xy(x, y)
        L.car(wx, wy, float(F.heading(h)), length, width, 10.0)
    for kind, x, y in reflectors:
        L.reflector(F, kind, x, y, rng)
    for kind, x0, y0, x1, y1 in extended:
        L.extended(F, kind, x0, y0, x1, y1, rng)
    for kind, x, y, h, length, width, rcs in vehicles:
        wx, wy = F.xy(x, y)
        L.vehicle(kind, wx, wy, float(F.heading(h)), length, width, rcs)
    for sid, skind, corners in stalls:
        cx, cy = F.xy([c[0] for c in corners], [c[1] for c in corners])
        L.stalls.append(Stall(sid, skind, np.stack([cx, cy], -1)))
    for c in curbs:
        L.curb(F, *c)
    traj = build_trajectory(route(F), opt.start_utc, rng, wander_m=opt.wander_m)
    if movers is not None:
        L.movers.extend(movers(F, traj, rng))
    scene = _scene(
        name,
        name,
        proj,
        L,
        traj,
        probe_vehicle(opt.vehicle_id),
        {"scene": name},
    )
    settle_truth(scene.stalls, scene.objects)
    return scene, F
