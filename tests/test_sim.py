"""The simulator: determinism, file formats, physical sanity of the radar, timing."""

from __future__ import annotations

import json
import math
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from agent.cli import simulate as cli
from agent.radar.detections import (
    DYNPROP_MOVING,
    DYNPROP_ONCOMING,
    DYNPROP_STATIONARY,
)
from agent.radar.profile import default_dbc_path, load_profile
from agent.sim.radar_model import RadarSimulator
from agent.sim.scenes import (
    SceneOptions,
    build_scene,
    scene_from_parts,
)
from agent.sim.trajectory import PathBuilder
from agent.sim.trip import simulate, simulate_to_dir
from agent.sim.world import KIND_CAR, KIND_POLE, Mover, straight_path
from agent.vehicle import load_vehicle

# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def pilot_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pilot")
    simulate_to_dir("pilot", d, SceneOptions(seed=7))
    return d


@pytest.fixture(scope="module")
def pilot_res():
    return simulate("pilot", SceneOptions(seed=7))


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(default_dbc_path()))


def _rect_distance(px, py, cx, cy, h, length, width):
    """Distance of points to rectangles' outlines (0 on the outline)."""
    c, s = np.cos(h), np.sin(h)
    dx, dy = px - cx, py - cy
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    ex = np.abs(lx) - length / 2
    ey = np.abs(ly) - width / 2
    outside = np.hypot(np.maximum(ex, 0), np.maximum(ey, 0))
    inside = -np.maximum(ex, ey)
    return np.where((ex > 0) | (ey > 0), outside, inside)


def _world_points(scene, cycles, reports):
    """Reported (DistLong, DistLat) placed in the world with the TRUE pose."""
    t = cycles.t_meas[reports.cycle]
    sid = cycles.sensor[reports.cycle]
    x, y, h, _, _ = scene.trajectory.at(t)
    m = {s.id: s for s in scene.vehicle.sensors}
    mx = np.array([m[i].x_m for i in sid])
    my = np.array([m[i].y_m for i in sid])
    yaw = np.radians([m[i].yaw_deg for i in sid])
    fx = mx + np.cos(yaw) * reports.dist_long_m - np.sin(yaw) * reports.dist_lat_m
    fy = my + np.sin(yaw) * reports.dist_long_m + np.cos(yaw) * reports.dist_lat_m
    return x + np.cos(h) * fx - np.sin(h) * fy, y + np.sin(h) * fx + np.cos(h) * fy


def _standing(F, dwell_s=12.0):
    """A probe that stands still at the local origin, heading +x, for dwell_s."""
    x, y = F.xy(0.0, 0.0)
    b = PathBuilder(float(x), float(y), float(F.heading(0.0)), 0.5)
    b.straight(0.05)
    b.stop(dwell_s)
    return b


# ------------------------------------------------------------------------- determinism


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path, pilot_dir):
    again = tmp_path / "again"
    simulate_to_dir("pilot", again, SceneOptions(seed=7))
    for f in ("radar.log", "gps.nmea", "vehicle.toml", "map.geojson", "truth.json"):
        assert (again / f).read_bytes() == (pilot_dir / f).read_bytes(), f
    other = tmp_path / "other"
    simulate_to_dir("pilot", other, SceneOptions(seed=8))
    assert (other / "radar.log").read_bytes() != (pilot_dir / "radar.log").read_bytes()
    assert (other / "truth.json").read_bytes() != (pilot_dir / "truth.json").read_bytes()


# ------------------------------------------------------------------------- file formats


def test_radar_log_parses_with_python_can_and_decodes_with_the_dbc(pilot_dir, db, pilot_res):
    lines = (pilot_dir / "radar.log").read_text().splitlines()
    msgs = list(can.LogReader(str(pilot_dir / "radar.log")))
    assert len(msgs) == len(lines) == len(pilot_res.frames)
    t = np.array([m.timestamp for m in msgs])
    assert (np.diff(t) >= 0).all()
    known = {m.frame_id: m for m in db.messages}
    counts = {}
    for m in msgs:
        assert m.channel == "can0" and not m.is_extended_id
        msg = known[m.arbitration_id]  # every frame is a DBC message
        assert m.dlc == msg.length
        counts[msg.name.rsplit("_S", 1)[0]] = counts.get(msg.name.rsplit("_S", 1)[0], 0) + 1
        db.decode_message(m.arbitration_id, m.data)  # raises on a bad payload
    n_obj = len(pilot_res.reports)
    assert counts["Obj_0_Status"] == pilot_res.cycles.t_meas.size
    assert counts["Obj_1_General"] == counts["Obj_2_Quality"] == counts["Obj_3_Extended"] == n_obj
    dur = pilot_res.scene.trajectory.t_end - pilot_res.scene.trajectory.t_start
    # 20 Hz vehicle inputs to each of the 6 sensors, 1 Hz RadarState.
    assert abs(counts["SpeedInformation"] / 6 / dur - 20.0) < 0.5
    assert abs(counts["RadarState"] / 6 / dur - 1.0) < 0.1


def test_general_frames_carry_the_reports(pilot_res, db):
    """The Obj_1_General payloads decode (cantools) to the model's values within the DBC's
    resolution, in the cycle's order (nearest first)."""
    fr, rep, cyc = pilot_res.frames, pilot_res.reports, pilot_res.cycles
    gen_ids = {0x60B + 0x10 * s for s in range(6)}
    sel = np.flatnonzero(np.isin(fr.can_id, list(gen_ids)))
    assert sel.size == len(rep)
    # Frames are in time order, reports in cycle order: match them by sensor and order.
    for s in range(6):
        fs = sel[fr.can_id[sel] == 0x60B + 0x10 * s][:200]
        rs = np.flatnonzero(cyc.sensor[rep.cycle] == s)[:200]
        for i, j in zip(fs, rs, strict=False):
            d = db.decode_message(
                int(fr.can_id[i]), bytes(fr.data[i, : fr.dlc[i]]), decode_choices=False
            )
            assert d["ID"] == rep.obj_id[j]
            assert abs(d["DistLong"] - rep.dist_long_m[j]) <= 0.1 + 1e-9
            assert abs(d["DistLat"] - rep.dist_lat_m[j]) <= 0.1 + 1e-9
            assert d["DynProp"] == rep.dyn_prop[j]
            assert abs(d["VrelLong"] - rep.vrel_long_mps[j]) <= 0.125 + 1e-9


def test_frames_match_the_radar_profiles_encoder(pilot_res):
    """One cycle's frames equal what agent.radar.profile.encode_cycle makes of the same
    objects (the simulator packs the whole trip at once through the same bit layouts)."""
    veh = pilot_res.scene.vehicle
    prof = load_profile(veh.radar, [s.id for s in veh.sensors])
    cyc, rep, fr = pilot_res.cycles, pilot_res.reports, pilot_res.frames
    c = int(np.flatnonzero(cyc.n_objects >= 2)[0])
    s = int(cyc.sensor[c])
    r = np.flatnonzero(rep.cycle == c)
    objects = {
        "ID": rep.obj_id[r],
        "DistLong": rep.dist_long_m[r],
        "DistLat": rep.dist_lat_m[r],
        "VrelLong": rep.vrel_long_mps[r],
        "VrelLat": rep.vrel_lat_mps[r],
        "DynProp": rep.dyn_prop[r],
        "RCS": rep.rcs_dbsm[r],
        "DistLong_rms": rep.dist_long_rms[r],
        "DistLat_rms": rep.dist_lat_rms[r],
        "VrelLong_rms": rep.vrel_long_rms[r],
        "VrelLat_rms": rep.vrel_lat_rms[r],
        "ArelLong_rms": rep.arel_long_rms[r],
        "ArelLat_rms": rep.arel_lat_rms[r],
        "Orientation_rms": rep.orientation_rms[r],
        "MeasState": rep.meas_state[r],
        "ProbOfExist": rep.prob_exist[r],
        "ArelLong": rep.arel_long_mps2[r],
        "ArelLat": rep.arel_lat_mps2[r],
        "Class": rep.obj_class[r],
        "OrientationAngle": rep.orientation_deg[r],
        "Length": rep.length_m[r],
        "Width": rep.width_m[r],
    }
    want = prof.encode_cycle(s, int(cyc.meas_counter[c]), objects)
    # This sensor's object frames after the cycle's status frame, in bus order.
    ids = {0x60A + 0x10 * s, 0x60B + 0x10 * s, 0x60C + 0x10 * s, 0x60D + 0x10 * s}
    mine = np.flatnonzero(np.isin(fr.can_id, list(ids)))
    status = [i for i in mine if fr.can_id[i] == 0x60A + 0x10 * s]
    k = int(np.sum(cyc.sensor[:c] == s))  # this cycle's place among the sensor's cycles
    first = mine.tolist().index(status[k])
    got = [
        (int(fr.can_id[i]), bytes(fr.data[i, : fr.dlc[i]])) for i in mine[first : first + len(want)]
    ]
    assert got == want


def test_nmea_lines_have_host_prefix_and_valid_checksums(pilot_dir, pilot_res):
    lines = (pilot_dir / "gps.nmea").read_text().splitlines()
    bad = set(pilot_res.gps.corrupted_lines)
    n_ok = 0
    for i, ln in enumerate(lines):
        assert ln.startswith("(") and ") $" in ln[:22], ln
        sentence = ln.split(") ", 1)[1]
        ok = False
        if "*" in sentence:
            body, cs = sentence[1:].rsplit("*", 1)
            x = 0
            for ch in body.encode():
                x ^= ch
            ok = len(cs) == 2 and f"{x:02X}" == cs and "$" not in body
        assert ok == (i not in bad), (i, ln)
        n_ok += ok
    assert n_ok == len(lines) - len(bad)


def test_nmea_parser_of_the_project_reads_10hz_fixes(pilot_dir, pilot_res):
    from agent.errors import SkipCounter
    from agent.io.nmealog import read_nmea_log

    skips = SkipCounter()
    fixes = read_nmea_log(pilot_dir / "gps.nmea", skips)
    g = pilot_res.gps
    assert skips.total() <= len(g.corrupted_lines)
    assert len(fixes) >= g.t_utc.size - len(g.corrupted_lines)
    assert np.allclose(np.diff(g.t_utc), 0.1)
    assert np.median(np.diff(fixes.t_utc)) == pytest.approx(0.1, abs=1e-6)
    # Host time = fix time + 30..80 ms latency (+ serial time) + the host clock's offset.
    lag = fixes.t_host - fixes.t_utc - pilot_res.host_offset_s
    assert lag.min() >= 0.030 and lag.max() <= 0.095


def test_gps_course_is_true_north_with_the_meridian_convergence(pilot_res):
    g, scene = pilot_res.gps, pilot_res.scene
    x, y, h, v, _ = scene.trajectory.at(g.t_utc)
    moving = g.valid & (v > 1.5)
    grid_az = (90.0 - np.degrees(h[moving])) % 360.0
    conv = scene.proj.convergence_deg(g.lat_deg[moving], g.lon_deg[moving])
    assert np.all((conv > -2.2) & (conv < -1.4))  # Ann Arbor, UTM 17N: about -1.8 degrees
    diff = (g.course_deg[moving] - grid_az - conv + 180.0) % 360.0 - 180.0
    assert abs(np.median(diff)) < 0.3
    # And the reported positions scatter around the antenna by the modelled errors.
    ex, ey = scene.proj.forward(g.lat_deg[g.valid], g.lon_deg[g.valid])
    c, s = np.cos(h[g.valid]), np.sin(h[g.valid])
    ax = x[g.valid] + c * scene.vehicle.antenna_x_m
    ay = y[g.valid] + s * scene.vehicle.antenna_x_m
    err = np.hypot(ex - ax, ey - ay)
    assert 0.1 < np.median(err) < 3.0


def test_truth_and_map(pilot_dir):
    truth = json.loads((pilot_dir / "truth.json").read_text())
    gj = json.loads((pilot_dir / "map.geojson").read_text())
    ids = [f["properties"]["id"] for f in gj["features"]]
    assert gj["type"] == "FeatureCollection" and len(ids) == len(set(ids)) == 17
    assert [s["id"] for s in truth["stalls"]] == ids
    assert sum(s["occupied"] for s in truth["stalls"]) == 13  # the paper's pilot
    assert set(truth["passed"]) <= set(ids) and len(truth["passed"]) >= 15
    for f in gj["features"]:
        assert f["geometry"]["type"] == "Polygon"
        assert f["properties"]["kind"] == "perpendicular"
        ring = np.array(f["geometry"]["coordinates"][0])
        assert ring.shape == (5, 2) and (ring[0] == ring[-1]).all()
        assert np.all(np.abs(ring[:, 0] + 83.72) < 0.1) and np.all(np.abs(ring[:, 1] - 42.29) < 0.1)
        # counter-clockwise (positive shoelace area) and ~2.6-2.75 x 5.5 m
        lat0 = math.radians(ring[0, 1])
        xm = (ring[:, 0] - ring[0, 0]) * 111320.0 * math.cos(lat0)
        ym = (ring[:, 1] - ring[0, 1]) * 110540.0
        area = 0.5 * np.sum(xm[:-1] * ym[1:] - xm[1:] * ym[:-1])
        assert 2.6 * 5.5 * 0.97 < area < 2.75 * 5.5 * 1.03
    veh = load_vehicle(pilot_dir / "vehicle.toml")
    assert [s.id for s in veh.sensors] == [0, 1, 2, 3, 4, 5]
    assert sorted(s.yaw_deg for s in veh.sensors) == [-135.0, -90.0, -45.0, 45.0, 90.0, 135.0]
    meta = json.loads((pilot_dir / "simulation.json").read_text())
    assert meta["simulated"] is True and meta["seed"] == 7


# ------------------------------------------------------------------------- physics


def test_parked_car_points_fall_on_the_cars(pilot_res):
    scene, cyc, rep = pilot_res.scene, pilot_res.cycles, pilot_res.reports
    o = scene.objects
    on_obj = (rep.truth >= 0) & (rep.truth < len(o))
    k = rep.truth[on_obj]
    cars = o.kind[k] == KIND_CAR
    assert cars.sum() > 500
    # The true reflecting points lie on the outline of their own car ...
    d_true = _rect_distance(
        rep.true_x_m[on_obj],
        rep.true_y_m[on_obj],
        o.cx_m[k],
        o.cy_m[k],
        o.heading_rad[k],
        o.length_m[k],
        o.width_m[k],
    )
    assert np.abs(d_true).max() < 1e-6
    # ... and the measured points, placed with the true pose, within the radar's noise.
    wx, wy = _world_points(scene, cyc, rep)
    d = np.abs(
        _rect_distance(
            wx[on_obj],
            wy[on_obj],
            o.cx_m[k],
            o.cy_m[k],
            o.heading_rad[k],
            o.length_m[k],
            o.width_m[k],
        )
    )[cars]
    assert np.median(d) < 0.2 and np.percentile(d, 90) < 0.4
    # Only the right-hand sensors (1, 3, 5) see the row on the right.
    sid = cyc.sensor[rep.cycle][on_obj][cars]
    assert set(np.unique(sid)) <= {1, 3, 5}
    # Every car parked in the row was seen, many times; the cars of the unmapped row
    # parked back to back behind it (this seed's background) only through its empty stalls.
    parked = np.flatnonzero((o.kind == KIND_CAR) & (o.stall >= 0))
    counts = np.bincount(k[cars], minlength=len(o))
    assert counts[parked].min() >= 20
    behind = np.flatnonzero((o.kind == KIND_CAR) & (o.stall < 0))
    assert behind.size >= 10 and counts[behind].sum() > 0
    assert np.median(counts[behind]) < 0.5 * np.median(counts[parked])


def test_occlusion_hides_a_car_behind_a_car():
    def scene(with_front_car: bool):
        cars = [(0.2, -8.0, 0.0, 4.5, 1.8)]  # the car behind, 7 m right of the side radar
        if with_front_car:
            cars.append((0.2, -4.0, 0.0, 4.8, 1.85))  # broadside, 3 m right of the radar
        sc, _ = scene_from_parts("occ", _standing, cars=cars, opt=SceneOptions(wander_m=0.0))
        return sc

    def reports_of(sc, obj_index):
        cyc, rep = RadarSimulator(sc).run(np.random.default_rng(3))
        side = cyc.sensor[rep.cycle] == 3  # the right side radar, looking at both
        n_cycles = int(np.sum(cyc.sensor == 3))
        return int(np.sum(side & (rep.truth == obj_index))), n_cycles

    behind_alone, n = reports_of(scene(False), 0)
    assert behind_alone > 0.5 * n
    behind_hidden, n2 = reports_of(scene(True), 0)
    front, _ = reports_of(scene(True), 1)
    assert behind_hidden == 0
    assert front > 0.8 * n2


def test_at_most_32_objects_per_cycle_and_the_nearest_kept():
    poles = [
        (KIND_POLE, 0.2 + dx, -2.5 - dy)
        for dx in np.linspace(-3, 3, 9)
        for dy in np.linspace(0, 6, 9)
    ]
    sc, _ = scene_from_parts("poles", _standing, reflectors=poles, opt=SceneOptions(wander_m=0))
    cyc, rep = RadarSimulator(sc).run(np.random.default_rng(4))
    assert cyc.n_objects.max() == 32
    side = cyc.sensor == 3
    assert np.mean(cyc.n_objects[side] == 32) > 0.8
    assert np.array_equal(np.bincount(rep.cycle, minlength=cyc.t_meas.size), cyc.n_objects)
    # Reports of a cycle are sorted by range (the sensor keeps the nearest).
    r = np.hypot(rep.dist_long_m, rep.dist_lat_m)
    same = rep.cycle[1:] == rep.cycle[:-1]
    assert np.all(r[1:][same] >= r[:-1][same])
    # Track ids are unique within every cycle.
    key = rep.cycle.astype(np.int64) * 256 + rep.obj_id
    assert np.unique(key).size == key.size


def test_moving_objects_get_moving_dynprop_and_relative_velocity():
    v_probe = 4.0

    def route(F):
        x, y = F.xy(-30.0, 0.0)
        return PathBuilder(float(x), float(y), float(F.heading(0.0)), v_probe).straight(70.0)

    def movers(F, traj, rng):
        # An oncoming car in the other lane, meeting the probe at about x = 0.
        x0, y0 = F.xy(60.0, 3.4)
        path = straight_path(float(x0), float(y0), float(F.heading(np.pi)), 140.0)
        t_meet = traj.t_start + 2.0 + 30.0 / v_probe
        t_a = t_meet - 60.0 / 10.0
        onc = Mover(
            *path,
            np.array([t_a, t_a + 14.0]),
            np.array([0.0, 140.0]),
            t_a,
            t_a + 14.0,
            4.7,
            1.85,
            KIND_CAR,
            10.0,
            "oncoming",
        )
        # A car in the lane to the left going the same way a little faster: it overtakes.
        # (Straight ahead the +-45 degree corner radars with 80 degree beams are blind.)
        x1, y1 = F.xy(-40.0, 3.4)
        path = straight_path(float(x1), float(y1), float(F.heading(0.0)), 120.0)
        t_b = traj.t_start + 2.0
        over = Mover(
            *path,
            np.array([t_b, t_b + 24.0]),
            np.array([0.0, 120.0]),
            t_b,
            t_b + 24.0,
            4.5,
            1.8,
            KIND_CAR,
            10.0,
            "overtaking",
        )
        return [onc, over]

    sc, _ = scene_from_parts(
        "traffic",
        route,
        cars=[(0.0, -3.6, 0.0, 4.6, 1.8)],
        movers=movers,
        opt=SceneOptions(wander_m=0.0),
    )
    cyc, rep = RadarSimulator(sc).run(np.random.default_rng(5))
    n_static = len(sc.objects)
    parked = rep.truth == 0
    oncoming = rep.truth == n_static
    same_way = rep.truth == n_static + 1
    assert parked.sum() > 50 and oncoming.sum() > 10 and same_way.sum() > 30
    assert np.mean(rep.dyn_prop[parked] == DYNPROP_STATIONARY) > 0.8
    assert np.mean(rep.dyn_prop[oncoming] == DYNPROP_ONCOMING) > 0.8
    assert np.mean(rep.dyn_prop[same_way] == DYNPROP_MOVING) > 0.8
    # Vrel: object minus sensor velocity, in the sensor frame. The right side radar (yaw
    # -90) has DistLat pointing forward along the car, so a parked car passing it at the
    # probe's speed v shows VrelLat = -v and VrelLong = 0.
    cruise = parked & (cyc.sensor[rep.cycle] == 3)
    _, _, _, v, _ = sc.trajectory.at(cyc.t_meas[rep.cycle[cruise]])
    assert np.median(rep.vrel_lat_mps[cruise] + v) == pytest.approx(0.0, abs=0.15)
    assert np.median(rep.vrel_long_mps[cruise]) == pytest.approx(0.0, abs=0.15)
    # The oncoming car closes at about v_probe + 10 m/s.
    front = oncoming & (cyc.sensor[rep.cycle] == 0)
    rel = np.hypot(rep.vrel_long_mps[front], rep.vrel_lat_mps[front])
    assert np.median(rel) == pytest.approx(14.0, abs=1.0)


# ------------------------------------------------------------------------- timing


def test_radar_cycles_are_free_running_at_60_to_72_ms(pilot_res):
    cyc, fr = pilot_res.cycles, pilot_res.frames
    for s in range(6):
        t = cyc.t_meas[cyc.sensor == s]
        period = np.median(np.diff(t))
        assert 0.060 <= period <= 0.072
        mc = cyc.meas_counter[cyc.sensor == s]
        assert np.all(np.diff(mc) % 65536 == 1)
        # The Obj_0_Status frames on the bus come ~1 ms after the measurement (+ host offset).
        ts = fr.t[fr.can_id == 0x60A + 0x10 * s]
        assert ts.size == t.size
        lag = ts - t - pilot_res.host_offset_s
        assert 0.0008 < np.median(lag) < 0.003 and lag.min() > 0
    periods = [np.median(np.diff(cyc.t_meas[cyc.sensor == s])) for s in range(6)]
    assert len({round(p, 4) for p in periods}) > 1  # not synchronous
    # Frames on one bus: never two at once (>= the shortest frame's time apart).
    assert np.diff(fr.t).min() >= 0.0
    assert np.percentile(np.diff(fr.t), 5) > 0.00015


# ------------------------------------------------------------------------- scenes


def test_scene_dimensions_and_randomisation():
    # The plain world's dimensions: its cars are the US fleet's (no long vehicles).
    lot = build_scene("lot", SceneOptions(seed=2, background=False))
    occ = [bool(s.occupied) for s in lot.stalls]
    rows = {s.id[0] for s in lot.stalls}
    assert rows == {"A", "B"} and 40 <= len(lot.stalls) <= 50
    assert 0.55 <= np.mean(occ) <= 0.8
    for s in lot.stalls:
        e = np.linalg.norm(np.diff(np.vstack([s.polygon_m, s.polygon_m[:1]]), axis=0), axis=1)
        assert 2.6 <= min(e) <= 2.75 and max(e) == pytest.approx(5.5)
    cars = lot.objects.kind == KIND_CAR
    assert lot.objects.length_m[cars].min() >= 3.9 and lot.objects.length_m[cars].max() <= 5.95
    assert np.std(lot.objects.length_m[cars]) > 0.2  # compacts to pickups
    street = build_scene("street", SceneOptions(seed=2))
    for s in street.stalls:
        e = np.linalg.norm(np.diff(np.vstack([s.polygon_m, s.polygon_m[:1]]), axis=0), axis=1)
        assert 6.1 <= max(e) <= 7.0 and min(e) == pytest.approx(2.4)
    labels = {m.label for m in street.movers}
    assert "oncoming" in labels and "pedestrian" in labels
    assert build_scene("lot", SceneOptions(seed=3)).params != lot.params
    # The lot is driven there and back: the heading turns by 180 degrees.
    h = lot.trajectory.path.heading_rad
    assert abs(abs(h[-1] - h[0]) - np.pi) < 0.2


def test_long_scene_loops_for_the_duration_with_turnover(tmp_path):
    res = simulate_to_dir(
        "long", tmp_path, SceneOptions(seed=1, duration_s=200.0, turnover_per_h=20.0)
    )
    assert res.meta["driving_s"] >= 200.0
    assert res.meta["parameters"]["resolved"]["laps"] >= 2
    truth = json.loads((tmp_path / "truth.json").read_text())
    assert truth.get("intervals"), "turnover makes stalls change"
    t0, t1 = res.meta["t_start_utc"], res.meta["t_end_utc"]
    for item in truth["intervals"]:
        for a, b in item["occupied"]:
            assert t0 <= a < b <= t1


def test_cli(tmp_path, capsys):
    assert cli.main(["--list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in ("pilot", "lot", "street", "long"))
    assert cli.main(["nowhere", "--out", str(tmp_path / "x")]) == 2
    assert cli.main(["pilot"]) == 2
    assert cli.main(["pilot", "--out", str(tmp_path / "p"), "--occupancy", "1.5"]) == 2
    assert (
        cli.main(
            [
                "pilot",
                "--out",
                str(tmp_path / "p"),
                "--seed",
                "3",
                "--stalls",
                "9",
                "--occupancy",
                "0.5",
                "--speed-mph",
                "6",
                "-q",
            ]
        )
        == 0
    )
    truth = json.loads((tmp_path / "p" / "truth.json").read_text())
    assert len(truth["stalls"]) == 9 and sum(s["occupied"] for s in truth["stalls"]) == 4
    meta = json.loads((tmp_path / "p" / "simulation.json").read_text())
    assert meta["parameters"]["resolved"]["speed_mph"] == 6.0
    assert meta["parameters"]["options"]["background"] is True  # the default
    assert "background" in meta["parameters"]["resolved"]
    plain = tmp_path / "plain"
    args = ["pilot", "--out", str(plain), "--seed", "3", "--no-background", "--pass", "slow", "-q"]
    assert cli.main(args) == 0
    meta = json.loads((plain / "simulation.json").read_text())
    assert meta["parameters"]["options"]["background"] is False
    assert meta["parameters"]["options"]["pass_style"] == "slow"
    assert "background" not in meta["parameters"]["resolved"]
    assert 0.5 <= meta["parameters"]["resolved"]["pass"]["speed_mps"] <= 1.0
    with pytest.raises(SystemExit) as e:  # argparse's own usage error
        cli.main(["pilot", "--out", str(plain), "--pass", "fast"])
    assert e.value.code == 2
