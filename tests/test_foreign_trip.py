"""A trip directory written by another program: the pipeline must read it and get the
occupancy right (issue 2: "another sensor mounting and count, plain NMEA logs, other stall
sizes").

The trip is written here, by a small writer that shares nothing with agent.lab.sim: its own
geometry (pyproj directly, another UTM zone and a true course), four radars with ids 2, 3,
6 and 7 mounted unlike the simulator's six (front corners at +-60 degrees, side radars at
+-90 with a 120 degree field of view and 15 m range), a 20 Hz radar cycle, cars as
rectangles reporting the point of their outline nearest the sensor (hidden when another car
is in the way) with noise, a 5 Hz receiver writing plain RMC + GGA (no host-time prefix),
a vehicle.toml and a map.geojson written by hand. Only the CAN encoding goes through the
project's own encoder and candump writer, since those are the formats under test anyway.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from pyproj import Geod, Transformer

from agent.car.io.candump import write_candump
from agent.car.radar.profile import load_profile
from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.lab.evaluate import evaluate_messages
from agent.lab.truth import load_truth
from agent.model.vehicle import RadarProfileConfig

T0 = 1718000000.0  # 2024-06-10 06:13:20 UTC
LAT0, LON0 = 48.1372, 11.5756  # Munich: UTM zone 32, far from the simulator's Ann Arbor
EPSG = 32632
GRID_HEADING_DEG = 33.0  # the path's direction, counter-clockwise from grid east
SPEED_MPS = 3.6
ANTENNA_X_M = 0.6  # the antenna sits ahead of the reference point
GPS_BIAS_XY_M = (0.7, -0.5)  # a constant receiver bias (east, north)

# id, x, y, yaw, fov, range: front corners and sides, another layout than the simulator's
SENSORS = (
    (2, 3.5, 0.8, 60.0, 90.0, 25.0),
    (3, 3.5, -0.8, -60.0, 90.0, 25.0),
    (6, 0.4, 0.95, 90.0, 120.0, 15.0),
    (7, 0.4, -0.95, -90.0, 120.0, 15.0),
)
CYCLE_S = 0.05


@dataclass
class Layout:
    kind: str
    n: int
    pitch_m: float  # stall extent along the row
    depth_m: float  # stall extent away from the aisle
    front_m: float  # distance of the row's front line from the path (right side)
    x0_m: float  # where the row starts along the path
    occupied: list[bool]


def _rot(h: float) -> np.ndarray:
    return np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])


def _scene(layout: Layout, rng: np.random.Generator):
    """Stall corners and car rectangles in the path's local frame (x along, y left)."""
    stalls, cars = [], []
    for i in range(layout.n):
        xa = layout.x0_m + i * layout.pitch_m
        ya = -layout.front_m
        corners = np.array(
            [
                [xa, ya],
                [xa, ya - layout.depth_m],
                [xa + layout.pitch_m, ya - layout.depth_m],
                [xa + layout.pitch_m, ya],
            ]
        )
        stalls.append(corners)
        if layout.occupied[i]:
            if layout.kind == "perpendicular":
                length, width = rng.uniform(4.2, 5.1), rng.uniform(1.75, 1.95)
                cx = xa + layout.pitch_m / 2 + rng.normal(0, 0.12)
                cy = ya - layout.depth_m + rng.uniform(0.1, 0.5) + length / 2
                ext = np.array([width / 2, length / 2])  # x half, y half
            else:
                length, width = rng.uniform(4.2, 5.0), rng.uniform(1.75, 1.9)
                cx = xa + layout.pitch_m / 2 + rng.uniform(-0.5, 0.5)
                cy = ya - layout.depth_m + rng.uniform(0.15, 0.4) + width / 2
                ext = np.array([length / 2, width / 2])
            cars.append((cx, cy, ext[0], ext[1]))
    return stalls, np.array(cars, float).reshape(-1, 4)


def _nearest_on_rect(px, py, cars):
    """Nearest point of each axis-aligned car rectangle (local frame) to (px, py)."""
    nx = np.clip(px, cars[:, 0] - cars[:, 2], cars[:, 0] + cars[:, 2])
    ny = np.clip(py, cars[:, 1] - cars[:, 3], cars[:, 1] + cars[:, 3])
    return nx, ny


def _blocked(px, py, qx, qy, cars, own):
    """Whether the segment from the sensor to each target point crosses another car
    (slab test against each rectangle, shrunk a little so that touching is not hiding)."""
    out = np.zeros(qx.size, bool)
    for k in range(cars.shape[0]):
        lo = cars[k, :2] - cars[k, 2:] + 0.05
        hi = cars[k, :2] + cars[k, 2:] - 0.05
        d = np.stack([qx - px, qy - py], 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - [px, py]) / d
            t2 = (hi - [px, py]) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= np.maximum(tmin, 0)) & (tmin < 0.98) & (own != k)
        out |= hit
    return out


def _nmea(body: str) -> str:
    ck = 0
    for ch in body:
        ck ^= ord(ch)
    return f"${body}*{ck:02X}"


def _lat_lon_fields(lat: float, lon: float) -> tuple[str, str, str, str]:
    la, lo = abs(lat), abs(lon)
    lat_s = f"{int(la):02d}{(la - int(la)) * 60:07.4f}"
    lon_s = f"{int(lo):03d}{(lo - int(lo)) * 60:07.4f}"
    return lat_s, "N" if lat >= 0 else "S", lon_s, "E" if lon >= 0 else "W"


def write_trip(d: Path, layout: Layout, seed: int = 0) -> dict[str, bool]:
    rng = np.random.default_rng(seed)
    d.mkdir(parents=True, exist_ok=True)
    to_ll = Transformer.from_crs(EPSG, 4326, always_xy=True)
    to_xy = Transformer.from_crs(4326, EPSG, always_xy=True)
    x0, y0 = to_xy.transform(LON0, LAT0)
    h = np.radians(GRID_HEADING_DEG)
    R = _rot(h)

    def world(lx, ly):
        p = R @ np.vstack([np.ravel(lx), np.ravel(ly)])
        return p[0] + x0, p[1] + y0

    stalls, cars = _scene(layout, rng)
    length = layout.x0_m * 2 + layout.n * layout.pitch_m
    duration = length / SPEED_MPS

    # --- map and truth ---------------------------------------------------------------
    feats, truth = [], {}
    for i, c in enumerate(stalls):
        wx, wy = world(c[:, 0], c[:, 1])
        lon, lat = to_ll.transform(wx, wy)
        ring = [[float(a), float(b)] for a, b in zip(lon, lat, strict=True)]
        ring.append(ring[0])
        sid = f"R{i + 1:02d}"
        feats.append(
            {
                "type": "Feature",
                "properties": {"id": sid, "kind": layout.kind},
                "geometry": {"type": "Polygon", "coordinates": [ring]},
            }
        )
        truth[sid] = bool(layout.occupied[i])
    (d / "map.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    (d / "truth.json").write_text(
        json.dumps({"stalls": [{"id": k, "occupied": v} for k, v in truth.items()]})
    )

    # --- vehicle file --------------------------------------------------------------------
    lines = [
        "[vehicle]",
        'id = "foreign-probe"',
        "",
        "[gps]",
        f"antenna_x = {ANTENNA_X_M}",
        "antenna_y = 0.0",
        "",
        "[radar]",
        'profile = "conti-ars-srr"',
    ]
    for sid, sx, sy, yaw, fov, rng_m in SENSORS:
        lines += [
            "",
            "[[radar.sensors]]",
            f"id = {sid}",
            f"x = {sx}",
            f"y = {sy}",
            f"yaw_deg = {yaw}",
            f"fov_deg = {fov}",
            f"range_m = {rng_m}",
        ]
    (d / "vehicle.toml").write_text("\n".join(lines) + "\n")

    # --- GPS: 5 Hz, plain RMC + GGA ------------------------------------------------------
    geod = Geod(ellps="WGS84")
    tg = np.arange(0.0, duration, 0.2)
    ax, ay = world(tg * SPEED_MPS + ANTENNA_X_M, np.zeros_like(tg))
    ax = ax + GPS_BIAS_XY_M[0] + rng.normal(0, 0.08, tg.size)
    ay = ay + GPS_BIAS_XY_M[1] + rng.normal(0, 0.08, tg.size)
    lon, lat = to_ll.transform(ax, ay)
    # the true course from the track itself (clockwise from true north)
    ex, ey = world(np.array([0.0, 100.0]), np.zeros(2))
    elon, elat = to_ll.transform(ex, ey)
    course = geod.inv(elon[0], elat[0], elon[1], elat[1])[0] % 360.0
    nmea = []
    for k in range(tg.size):
        t = datetime.fromtimestamp(T0 + tg[k], UTC)
        hms = t.strftime("%H%M%S") + f".{t.microsecond // 10000:02d}"
        dmy = t.strftime("%d%m%y")
        la, ns, lo, ew = _lat_lon_fields(float(lat[k]), float(lon[k]))
        kn = SPEED_MPS / 0.514444 + rng.normal(0, 0.05)
        nmea.append(_nmea(f"GNRMC,{hms},A,{la},{ns},{lo},{ew},{kn:.2f},{course:.1f},{dmy},,,A"))
        nmea.append(_nmea(f"GNGGA,{hms},{la},{ns},{lo},{ew},1,11,0.8,519.4,M,47.0,M,,"))
    (d / "gps.nmea").write_text("\n".join(nmea) + "\n")

    # --- radar: nearest point of each visible car, per sensor cycle -----------------------
    profile = load_profile(RadarProfileConfig(), [s[0] for s in SENSORS])
    frames_t, frames_id, frames_data = [], [], []
    for sid, sx, sy, yaw_deg, fov, rng_m in SENSORS:
        yaw = np.radians(yaw_deg)
        phase = rng.uniform(0, CYCLE_S)
        for c, tc in enumerate(np.arange(phase, duration, CYCLE_S)):
            px, py = tc * SPEED_MPS + sx, sy  # the sensor in the local frame
            qx, qy = _nearest_on_rect(px, py, cars)
            # the reported point wanders along the face from cycle to cycle
            qx = qx + rng.normal(0, 0.2, qx.size) * (np.abs(qx - px) < 1e-9)
            dx, dy = qx - px, qy - py
            r = np.hypot(dx, dy)
            az = (np.arctan2(dy, dx) - yaw + np.pi) % (2 * np.pi) - np.pi
            vis = (r <= rng_m) & (np.abs(az) <= np.radians(fov) / 2) & (rng.random(r.size) < 0.9)
            vis &= ~_blocked(px, py, qx, qy, cars, np.arange(cars.shape[0]))
            idx = np.flatnonzero(vis)
            rr = r[idx] + rng.normal(0, 0.08, idx.size)
            aa = az[idx] + np.radians(rng.normal(0, 0.6, idx.size))
            # the probe's own velocity, seen by the sensor: a stationary target moves at
            # minus that in the sensor's frame
            v_long = -SPEED_MPS * np.cos(yaw) + rng.normal(0, 0.1, idx.size)
            v_lat = SPEED_MPS * np.sin(yaw) + rng.normal(0, 0.1, idx.size)
            objs = {
                "dist_long_m": rr * np.cos(aa),
                "dist_lat_m": rr * np.sin(aa),
                "vrel_long_mps": v_long,
                "vrel_lat_mps": v_lat,
                "dyn_prop": np.ones(idx.size, int),
                "rcs_dbsm": rng.normal(10.0, 2.0, idx.size),
                "prob_exist": np.full(idx.size, 0.99),
            }
            fr = profile.encode_cycle(sid, c % 65536, objs)
            t_rx = T0 + tc + 0.004  # on the bus a few ms after the measurement
            for k, (can_id, data) in enumerate(fr):
                frames_t.append(t_rx + k * 0.0002)
                frames_id.append(can_id)
                frames_data.append(bytes(data))
    order = np.argsort(np.array(frames_t), kind="stable")
    write_candump(
        d / "radar.log",
        np.array(frames_t)[order],
        np.array(frames_id)[order],
        [frames_data[i] for i in order],
    )
    return truth


def _evaluate(d: Path):
    trip = find_trip(d)
    r = replay_trip(trip, keep_results=True)
    ev = evaluate_messages(r.messages, load_truth(trip.truth))
    return r, ev


@pytest.mark.parametrize(
    "layout",
    [
        Layout(
            "perpendicular",
            14,
            2.9,
            5.5,
            2.4,
            20.0,
            [
                True,
                True,
                False,
                True,
                True,
                True,
                False,
                False,
                True,
                True,
                False,
                True,
                True,
                True,
            ],
        ),
        Layout(
            "parallel",
            8,
            7.0,
            2.4,
            1.6,
            20.0,
            [True, False, True, True, False, True, True, True],
        ),
    ],
    ids=["perpendicular-2.9m", "parallel-7m"],
)
def test_a_trip_written_by_another_program(tmp_path, layout):
    truth = write_trip(tmp_path / "trip", layout, seed=3)
    r, ev = _evaluate(tmp_path / "trip")
    # every fix and nearly every detection was used: 5 Hz plain NMEA, ids 2/3/6/7
    assert r.fixes > 0.9 * (2 * layout.x0_m + layout.n * layout.pitch_m) / SPEED_MPS * 5
    assert r.projected > 0.95 * r.detections > 0
    c = ev.total
    reported = {s["id"] for m in r.messages for s in m["stalls"]}
    assert len(reported) >= len(truth) - 1  # the whole row was seen (an end may be cut)
    assert c.occupied_judged_free + c.free_judged_occupied <= 1, ev.total
    # the registration found the receiver's bias along the row: within half a pitch
    seg_res = [res for _, res, _ in r.pipeline.results if res.stalls]
    assert seg_res
    reg = seg_res[0].diagnostics["registration"]
    along = GPS_BIAS_XY_M[0] * np.cos(np.radians(GRID_HEADING_DEG)) + GPS_BIAS_XY_M[1] * np.sin(
        np.radians(GRID_HEADING_DEG)
    )
    assert abs(reg["shift_along_m"] - along) < 0.5 * layout.pitch_m
