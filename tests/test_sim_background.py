"""The simulator's background (agent.sim.background, rows, stall_truth): what real places
have behind and around their stalls, the radar physics of it, and the truth it implies."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.sim.gps_model import GpsParams, simulate_gps
from agent.sim.radar_model import TRUTH_GHOST, RadarSimulator
from agent.sim.scenes import SceneOptions, build_scene, scene_from_parts
from agent.sim.stall_truth import ROOM_M, settle_truth, stall_axes
from agent.sim.trajectory import PathBuilder
from agent.sim.trip import simulate
from agent.sim.world import (
    EXTENDED_KINDS,
    KIND_CAR,
    KIND_HEDGE,
    KIND_MOTORCYCLE,
    KIND_POLE,
    KIND_TRUCK,
    KIND_WALL,
    Stall,
    StaticObjects,
    is_vehicle,
    rect_corners,
)
from agent.sim.writer import stall_map_geojson, truth_doc

RIGHT_SIDE = 3  # the probe's right side radar: yaw -90, 80 degrees, 10 m


def _standing(F, dwell_s=12.0):
    """A probe that stands still at the local origin, heading +x, for dwell_s."""
    x, y = F.xy(0.0, 0.0)
    b = PathBuilder(float(x), float(y), float(F.heading(0.0)), 0.5)
    b.straight(0.05)
    b.stop(dwell_s)
    return b


def _run(scene, seed=3):
    return RadarSimulator(scene).run(np.random.default_rng(seed))


# ------------------------------------------------------------------- radar physics


@pytest.mark.parametrize("between", ["hedge", "wall", "pole", "nothing"])
def test_a_hedge_or_a_wall_hides_what_stands_behind_it_a_pole_does_not(between):
    car = (KIND_CAR, 0.2, -8.0, 0.0, 4.5, 1.8, 10.0)  # broadside, 7 m right of the radar
    extended, reflectors = [], []
    if between in ("hedge", "wall"):
        kind = KIND_HEDGE if between == "hedge" else KIND_WALL
        extended = [(kind, -6.0, -5.0, 6.0, -5.0)]  # 4 m right of the radar
    elif between == "pole":
        reflectors = [(KIND_POLE, 0.2, -5.0)]
    sc, _ = scene_from_parts(
        "occ",
        _standing,
        vehicles=[car],
        extended=extended,
        reflectors=reflectors,
        opt=SceneOptions(wander_m=0.0),
    )
    cyc, rep = _run(sc)
    side = cyc.sensor[rep.cycle] == RIGHT_SIDE
    n = int(np.sum(cyc.sensor == RIGHT_SIDE))
    car_index = int(np.flatnonzero(sc.objects.kind == KIND_CAR)[0])
    seen = int(np.sum(side & (rep.truth == car_index)))
    if between in ("hedge", "wall"):
        assert seen == 0
        # The long reflector is reported as several objects along its face, each on it.
        pieces = np.flatnonzero(np.isin(sc.objects.kind, EXTENDED_KINDS))
        reported = set(np.unique(rep.truth[np.isin(rep.truth, pieces)]).tolist())
        assert len(pieces) >= 4 and len(reported) >= 3
        on = np.isin(rep.truth, pieces)
        k = rep.truth[on]
        o = sc.objects
        c, s = np.cos(o.heading_rad[k]), np.sin(o.heading_rad[k])
        dx, dy = rep.true_x_m[on] - o.cx_m[k], rep.true_y_m[on] - o.cy_m[k]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        on_outline = (np.abs(np.abs(lx) - o.length_m[k] / 2) < 1e-6) | (
            np.abs(np.abs(ly) - o.width_m[k] / 2) < 1e-6
        )
        assert on_outline.all()
    else:
        assert seen > 0.5 * n


def _face_returns(kind, seed=5):
    """Reports of the piece straight in front of the right side radar, standing 12 s."""
    sc, F = scene_from_parts(
        "face",
        _standing,
        extended=[(kind, -8.0, -4.0, 8.0, -4.0)],
        opt=SceneOptions(wander_m=0.0, seed=seed),
    )
    cyc, rep = _run(sc, seed)
    o = sc.objects
    sx, sy = F.xy(0.2, -4.0)
    front = int(np.argmin(np.hypot(o.cx_m - sx, o.cy_m - sy)))
    mine = (rep.truth == front) & (cyc.sensor[rep.cycle] == RIGHT_SIDE)
    return rep.rcs_dbsm[mine], int(np.sum(cyc.sensor == RIGHT_SIDE)), sc, cyc, rep


def test_a_hedge_returns_weakly_and_fluctuates_a_wall_strongly_and_steadily():
    hedge_rcs, n, *_ = _face_returns(KIND_HEDGE)
    wall_rcs, n2, *_ = _face_returns(KIND_WALL)
    assert wall_rcs.size > 0.8 * n2  # a wall's face nearly every cycle
    assert 0.1 * n < hedge_rcs.size < 0.7 * n  # foliage about half of them
    assert np.median(wall_rcs) > np.median(hedge_rcs) + 8.0

    def spread(a):  # the interquartile range: a flat face's few grazing points aside
        return float(np.subtract(*np.percentile(a, [75, 25])))

    assert spread(hedge_rcs) > 2.0 * spread(wall_rcs)


def test_a_wall_makes_more_multipath_ghosts_than_a_car_and_behind_itself():
    _, _, sc, cyc, rep = _face_returns(KIND_WALL, seed=6)
    car_sc, _ = scene_from_parts(
        "car",
        _standing,
        cars=[(0.2, -4.9, 0.0, 4.8, 1.8)],  # its near flank where the wall's face is
        opt=SceneOptions(wander_m=0.0, seed=6),
    )
    c_cyc, c_rep = _run(car_sc, 6)
    wall_ghosts = rep.truth == TRUTH_GHOST
    car_ghosts = c_rep.truth == TRUTH_GHOST
    assert wall_ghosts.sum() > 2 * max(car_ghosts.sum(), 1)
    # Ghosts stand behind the wall: farther than its face from the sensor that saw them.
    side = wall_ghosts & (cyc.sensor[rep.cycle] == RIGHT_SIDE)
    r = np.hypot(rep.dist_long_m[side], rep.dist_lat_m[side])
    assert side.sum() > 3 and np.all(r > 3.08 * 1.2)


# ----------------------------------------------------------------- the truth rule


def _rect_stall(sid, kind, x0, y0, w, d):
    """An axis-aligned stall of width w (x) and depth d (y), counter-clockwise."""
    return Stall(sid, kind, np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + d], [x0, y0 + d]]))


def _objects(rows):
    """rows of (kind, cx, cy, heading, length, width)."""
    return StaticObjects.from_rows(
        [(x, y, h, ln, w, k, 10.0, -1e12, 1e12, -1) for k, x, y, h, ln, w in rows]
    )


def _perp_row(n=3, w=2.6):
    return [_rect_stall(f"A-{i + 1}", "perpendicular", i * w, 0.0, w, 5.5) for i in range(n)]


@pytest.mark.parametrize("over_m, taken", [(0.3, False), (0.7, True)])
def test_a_car_over_a_line_takes_its_neighbour_only_when_it_leaves_no_room(over_m, taken):
    stalls = _perp_row()
    width = 1.85
    cx = 2.6 + 2.6 / 2 + (2.6 - width) / 2 + over_m  # stall 2's car, its side over_m into 3
    objs = _objects([(KIND_CAR, cx, 2.75, math.pi / 2, 4.8, width)])
    got = settle_truth(stalls, objs)
    assert objs.stall[0] == 1  # it is parked in the stall holding most of it
    assert bool(stalls[1].occupied) and not stalls[0].occupied
    assert bool(stalls[2].occupied) is taken
    assert got == ([2] if taken else [])


def test_two_cars_each_a_little_over_squeeze_the_stall_between_them():
    stalls = _perp_row()
    w = 1.85
    left = 2.6 / 2 + (2.6 - w) / 2 + 0.25  # stall 1's car, 0.25 m into stall 2
    right = 2 * 2.6 + 2.6 / 2 - (2.6 - w) / 2 - 0.25  # stall 3's car, 0.25 m into stall 2
    objs = _objects(
        [(KIND_CAR, left, 2.75, math.pi / 2, 4.6, w), (KIND_CAR, right, 2.75, math.pi / 2, 4.6, w)]
    )
    assert settle_truth(stalls, objs) == [1]  # 2.6 - 0.5 = 2.1 m < the 2.2 m a car needs
    assert all(bool(s.occupied) for s in stalls)
    assert ROOM_M["perpendicular"][1] > 2.1


def test_a_motorcycle_occupies_its_stall_and_a_box_truck_two_kerbside_stalls():
    stalls = _perp_row(2)
    objs = _objects([(KIND_MOTORCYCLE, 1.3, 4.2, -math.pi / 2, 2.2, 0.8)])
    assert settle_truth(stalls, objs) == []
    assert bool(stalls[0].occupied) and not stalls[1].occupied and objs.stall[0] == 0
    kerb = [_rect_stall(f"S-{i}", "parallel", i * 6.4, 0.0, 6.4, 2.4) for i in range(3)]
    truck = _objects([(KIND_TRUCK, 0.3 + 8.8 / 2, 1.3, 0.0, 8.8, 2.4)])  # 8.8 m from x = 0.3
    assert settle_truth(kerb, truck) == [1]
    assert [bool(s.occupied) for s in kerb] == [True, True, False]
    assert truck.stall[0] == 0  # 6.1 m of it in the first stall, 2.7 m in the second


def test_a_car_of_an_unmapped_row_holds_no_stall_but_fills_one_it_reaches_into():
    stalls = _perp_row(1)
    nose_in = _objects([(KIND_CAR, 1.3, 5.5 + 2.4 - 0.5, math.pi / 2, 4.8, 1.8)])  # 0.5 m in
    assert settle_truth(stalls, nose_in) == [] and nose_in.stall[0] == -1
    assert not stalls[0].occupied  # 5.0 m of depth left: room for a car
    deep = _objects([(KIND_CAR, 1.3, 5.5 + 2.4 - 1.6, math.pi / 2, 4.8, 1.8)])  # 1.6 m in
    assert settle_truth(stalls, deep) == [0] and bool(stalls[0].occupied)


# ------------------------------------------------------------------------ scenes


def test_background_off_is_the_plain_world_on_adds_to_the_same_world():
    plain = build_scene("lot", SceneOptions(seed=2, background=False))
    rich = build_scene("lot", SceneOptions(seed=2))
    assert [s.id for s in plain.stalls] == [s.id for s in rich.stalls]
    for a, b in zip(plain.stalls, rich.stalls, strict=True):
        assert np.array_equal(a.polygon_m, b.polygon_m)
    # The scene's own draws are the same: the route and the parked cars' stalls.
    assert np.array_equal(plain.trajectory.path.x_m, rich.trajectory.path.x_m)
    po, ro = plain.objects, rich.objects
    assert set(po.kind.tolist()) == {KIND_CAR, KIND_POLE}
    assert np.all(po.stall[po.kind == KIND_CAR] >= 0)
    assert "stalls_taken_by_a_neighbour" not in plain.params["resolved"]
    assert np.isin(ro.kind, EXTENDED_KINDS).any() or np.any(is_vehicle(ro.kind) & (ro.stall < 0))
    assert len(ro) > len(po) + 20


def test_the_next_aisles_row_is_in_the_world_not_in_the_map_and_shows_through_empty_stalls():
    res = simulate("lot", SceneOptions(seed=2))
    sc, rep = res.scene, res.reports
    backdrops = sc.params["resolved"]["background"]["backdrops"]
    behind_a = next(b for b in backdrops if b["row"] == "C")
    assert behind_a["kind"] == "row" and behind_a["mapped"] is False
    o = sc.objects
    unmapped = np.flatnonzero(is_vehicle(o.kind) & (o.stall < 0))
    assert unmapped.size >= 8
    ids = {f["properties"]["id"] for f in stall_map_geojson(sc)["features"]}
    assert ids == {s.id for s in sc.stalls} and {i[0] for i in ids} == {"A", "B"}
    # Row A's head line (the stalls' back edge): the far edge of its stalls' outlines.
    a_rows = [s for s in sc.stalls if s.id.startswith("A-")]
    head = np.array([s.polygon_m[:2] for s in a_rows]).reshape(-1, 2)
    d = np.min(
        np.hypot(
            rect_corners(
                o.cx_m[unmapped],
                o.cy_m[unmapped],
                o.heading_rad[unmapped],
                o.length_m[unmapped],
                o.width_m[unmapped],
            )[:, :, None, 0]
            - head[None, None, :, 0],
            rect_corners(
                o.cx_m[unmapped],
                o.cy_m[unmapped],
                o.heading_rad[unmapped],
                o.length_m[unmapped],
                o.width_m[unmapped],
            )[:, :, None, 1]
            - head[None, None, :, 1],
        ).reshape(unmapped.size, -1),
        axis=1,
    )
    assert np.median(d) < behind_a["gap_m"] + 2.0  # noses / tails at the back edge
    # The radar sees them through row A's empty stalls.
    seen = np.isin(rep.truth, unmapped)
    assert seen.sum() > 50 and len(set(rep.truth[seen].tolist())) >= 3


def test_motorcycles_are_parked_and_are_occupied_in_truth():
    found = 0
    for seed in range(1, 13):
        sc = build_scene("lot", SceneOptions(seed=seed))
        o = sc.objects
        for i in np.flatnonzero((o.kind == KIND_MOTORCYCLE) & (o.stall >= 0)):
            st = sc.stalls[o.stall[i]]
            assert st.occupied and 2.0 <= o.length_m[i] <= 2.3 and o.width_m[i] < 1.0
            doc = {s["id"]: s["occupied"] for s in truth_doc(sc, [])["stalls"]}
            assert doc[st.id] is True
            found += 1
    assert found >= 3


def test_a_car_over_a_line_in_a_scene_takes_the_empty_stall_beside_it():
    sc = build_scene("lot", SceneOptions(seed=2))
    taken = sc.params["resolved"]["stalls_taken_by_a_neighbour"]
    assert taken
    o = sc.objects
    by_id = {s.id: k for k, s in enumerate(sc.stalls)}
    for sid in taken:
        k = by_id[sid]
        assert sc.stalls[k].occupied and not np.any(is_vehicle(o.kind) & (o.stall == k))


def test_angled_stalls_are_parallelograms_at_45_to_70_degrees_and_their_cars_follow():
    for seed in (1, 2, 3):
        sc = build_scene("angled", SceneOptions(seed=seed))
        theta = sc.params["resolved"]["angle_deg"]
        assert 45.0 <= theta <= 70.0
        h0 = sc.trajectory.path.heading_rad[0]
        aisle = np.array([np.cos(h0), np.sin(h0)])
        o = sc.objects
        for k, st in enumerate(sc.stalls):
            assert st.kind == "angled"
            p = st.polygon_m
            e = np.roll(p, -1, axis=0) - p
            assert np.allclose(e[0], -e[2], atol=1e-6) and np.allclose(e[1], -e[3], atol=1e-6)
            _, axis, _ = stall_axes(p)
            ang = math.degrees(math.acos(abs(float(axis @ aisle))))
            assert abs(ang - theta) < 2.0  # the wander bends the path's first heading a little
            for i in np.flatnonzero(is_vehicle(o.kind) & (o.stall == k)):
                u = np.array([np.cos(o.heading_rad[i]), np.sin(o.heading_rad[i])])
                assert abs(float(u @ axis)) > math.cos(math.radians(12.0))


def test_backgrounds_vary_with_the_seed_within_their_ranges():
    kinds, gaps, shares = set(), [], set()
    for seed in range(1, 9):
        sc = build_scene("lot", SceneOptions(seed=seed))
        bg = sc.params["resolved"]["background"]
        for b in bg["backdrops"]:
            kinds.add(b["kind"])
            if b["kind"] == "perimeter":
                assert 1.0 <= b["gap_m"] <= 4.0
                gaps.append(b["gap_m"])
            if b["kind"] == "row":
                assert 0.0 <= b["gap_m"] <= 0.6
        h = bg["habits"]
        assert 0.01 <= h["motorcycle_share"] <= 0.06 and 0.03 <= h["over_line_share"] <= 0.10
        shares.add(h["long_vehicle_share"])
    assert kinds == {"row", "perimeter", "open"}
    assert len(set(gaps)) >= 3 and len(shares) == 8
    assert (
        build_scene("lot", SceneOptions(seed=3)).params
        == build_scene("lot", SceneOptions(seed=3)).params
    )


def test_a_street_has_frontages_behind_its_curb_and_never_on_the_sidewalk():
    from agent.sim.scenes import SIDEWALK_L_M, SIDEWALK_R_M

    sc = build_scene("street", SceneOptions(seed=4))
    o = sc.objects
    ext = np.flatnonzero(np.isin(o.kind, EXTENDED_KINDS))
    assert ext.size > 20
    x0, y0, th = sc.params["resolved"]["frame"]  # the street's local frame in the world
    c, s = math.cos(math.radians(th)), math.sin(math.radians(th))
    ly = -s * (o.cx_m[ext] - x0) + c * (o.cy_m[ext] - y0)
    for curb, away, walk in ((-5.7, -1.0, SIDEWALK_R_M), (3.3, 1.0, SIDEWALK_L_M)):
        side = (ly - curb) * away > 0
        near = (ly[side] - curb) * away - o.width_m[ext][side] / 2  # the face's distance
        far = near + o.width_m[ext][side]
        assert side.sum() > 5
        assert np.all(near >= 1.0 - 1e-6) and np.all(near <= 4.0 + 1e-6)
        assert not np.any((near < walk[1] - 1e-6) & (far > walk[0] + 1e-6))


# ------------------------------------------------------------- slow passes, GPS


@pytest.mark.parametrize("style", ["slow", "creep"])
def test_slow_passes_along_the_stalls(style):
    sc = build_scene("lot", SceneOptions(seed=3, pass_style=style))
    tr = sc.trajectory
    t = np.arange(tr.t_start, tr.t_end, 0.1)
    x, y, _, v, _ = tr.at(t)
    centres = np.array([s.polygon_m.mean(0) for s in sc.stalls])
    near = np.min(np.hypot(centres[None, :, 0] - x[:, None], centres[None, :, 1] - y[:, None]), 1)
    beside = near < 6.0  # a stall's centre is 5.5 m from the probe's side of the aisle
    assert beside.sum() > 0
    assert np.percentile(v[beside], 95) <= 1.1
    assert tr.t_end - tr.t_start > 100.0  # two passes of ~60 m at walking pace
    stopped = beside & (v < 0.01)
    if style == "creep":
        assert stopped.sum() * 0.1 >= 2 * 3.0  # a stop of 3 s or more on each pass
        assert np.mean(v[beside] < 0.4) > 0.03  # and stretches at a crawl
    else:
        assert np.median(v[beside]) >= 0.45


def test_a_held_gps_bias_stays_two_to_three_metres_and_drifts_slowly():
    sc = build_scene("lot", SceneOptions(seed=2, background=False))
    p = GpsParams(bias_m=(2.0, 3.0), bias_tau_s=(60.0, 60.0), white_sigma_m=0.0, corrupt_prob=0.0)
    g = simulate_gps(sc.trajectory, 0.0, 0.0, sc.proj, 0.0, np.random.default_rng(1), p)
    ex, ey = sc.proj.forward(g.lat_deg, g.lon_deg)
    x, y, *_ = sc.trajectory.at(g.t_utc)
    err = np.hypot(ex - x, ey - y)
    assert err.min() >= 1.99 and err.max() <= 3.01
    step = np.hypot(np.diff(ex - x), np.diff(ey - y))
    assert step.max() < 0.35 and np.median(step) < 0.1  # 0.1 s apart: correlated, not white
    dx, dy = ex - x, ey - y
    turn = abs(math.atan2(dy[-1], dx[-1]) - math.atan2(dy[0], dx[0]))
    assert turn > 0.02  # it drifts over the trip


@pytest.mark.parametrize("name", ["pilot", "lot", "angled", "street"])
def test_the_probe_drives_through_no_body_and_no_two_parked_bodies_overlap(name):
    from agent.sim.stall_truth import _in_rect

    for seed in range(1, 11):  # seeds 8 and 10 once put a van in the aisle, a nose on a nose
        sc = build_scene(name, SceneOptions(seed=seed))
        o, tr = sc.objects, sc.trajectory
        x, y, h, _, _ = tr.at(np.arange(tr.t_start, tr.t_end, 0.2))
        u = np.linspace(-0.5, 0.5, 9)
        pu = np.concatenate([u, u, np.full(9, 0.5), np.full(9, -0.5)]) * sc.ego_length_m
        pv = np.concatenate([np.full(9, 0.5), np.full(9, -0.5), u, u]) * sc.ego_width_m
        c, s = np.cos(h)[:, None], np.sin(h)[:, None]
        px = (x[:, None] + c * pu - s * pv).ravel()
        py = (y[:, None] + s * pu + c * pv).ravel()
        near = np.flatnonzero(
            np.min(np.hypot(o.cx_m[:, None] - x[None, :], o.cy_m[:, None] - y[None, :]), 1) < 8
        )
        assert near.size > 10
        for i in near:
            inside = _in_rect(
                px, py, o.cx_m[i], o.cy_m[i], o.heading_rad[i], o.length_m[i], o.width_m[i]
            )
            assert not inside.any(), (seed, i)
        v = np.flatnonzero(is_vehicle(o.kind))
        corners = rect_corners(  # a little inside each body: touching is no overlap
            o.cx_m[v], o.cy_m[v], o.heading_rad[v], o.length_m[v] * 0.96, o.width_m[v] * 0.9
        )
        for a, ca in zip(v, corners, strict=True):
            for b in v[np.hypot(o.cx_m[v] - o.cx_m[a], o.cy_m[v] - o.cy_m[a]) < 7]:
                if b == a or o.t_on[a] >= o.t_off[b] or o.t_on[b] >= o.t_off[a]:
                    continue
                hit = _in_rect(
                    ca[:, 0],
                    ca[:, 1],
                    o.cx_m[b],
                    o.cy_m[b],
                    o.heading_rad[b],
                    o.length_m[b],
                    o.width_m[b],
                )
                assert not hit.any(), (seed, a, b)
