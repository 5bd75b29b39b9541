"""Small synthetic passes along rows of stalls, with known answers, for the detector's tests
and studies (the full simulator with CAN and NMEA is agent.lab.sim).

The probe drives along +x at y = 0. Stalls lie on either side; an occupied stall holds a
car centred across the stall, its aisle end a little inside the stall's front line. Each
sensor reports, every cycle and for each car inside its wedge, one point near the car's
outline point nearest to it (a radar object's reference point wanders along the face as
the aspect changes), with Gaussian noise. Clutter, poles and moving cars can be added.
The GPS bias shifts the poses and therefore every projected point, not the map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.car.geo.transform import vehicle_to_world
from agent.car.points import Poses, ProjectedPoints, Segment
from agent.car.radar.detections import DYNPROP_ONCOMING, DYNPROP_STATIONARY
from agent.model.stallmap import StallMapUtm
from agent.model.vehicle import RadarProfileConfig, SensorMount, VehicleConfig


def six_srr_vehicle() -> VehicleConfig:
    """Six 80-degree, 10 m short-range radars, as on the seed paper's probe: four corners
    and one on each side."""
    mounts = [
        SensorMount(0, 1.9, 0.8, 45.0),
        SensorMount(1, 1.9, -0.8, -45.0),
        SensorMount(2, 0.0, 0.9, 90.0),
        SensorMount(3, 0.0, -0.9, -90.0),
        SensorMount(4, -2.0, 0.8, 135.0),
        SensorMount(5, -2.0, -0.8, -135.0),
    ]
    return VehicleConfig("synthetic", 0.0, 0.0, RadarProfileConfig(), tuple(mounts))


@dataclass
class Row:
    side: int  # +1 left, -1 right
    kind: str  # "perpendicular" | "parallel"
    x0: float  # where the row starts along the path
    n: int
    front_m: float  # distance of the stalls' front line from the path
    occupied: list[bool]
    prefix: str = "A"
    pitch_m: float | None = None  # stall extent along the row
    depth_m: float | None = None

    def __post_init__(self) -> None:
        if self.pitch_m is None:
            self.pitch_m = 2.6 if self.kind == "perpendicular" else 6.5
        if self.depth_m is None:
            self.depth_m = 5.0 if self.kind == "perpendicular" else 2.4

    def stalls(self) -> list[tuple[str, np.ndarray]]:
        out = []
        for i in range(self.n):
            xa = self.x0 + i * self.pitch_m
            xb = xa + self.pitch_m
            ya = self.side * self.front_m
            yb = self.side * (self.front_m + self.depth_m)
            poly = np.array([[xa, ya], [xb, ya], [xb, yb], [xa, yb]])
            if self.side < 0:
                poly = poly[::-1]  # counter-clockwise
            out.append((f"{self.prefix}-{i + 1:03d}", poly))
        return out

    def cars(self, rng: np.random.Generator) -> list[np.ndarray]:
        """Rectangles (4, 2) of the parked cars, with a little parking scatter."""
        out = []
        if self.kind == "perpendicular":
            along, across, inset = 1.8, 4.6, 0.3
        else:
            along, across, inset = 4.5, 1.8, 0.3
        for i, occ in enumerate(self.occupied):
            if not occ:
                continue
            cx = self.x0 + (i + 0.5) * self.pitch_m + rng.normal(0, 0.1)
            y_near = self.front_m + inset + abs(rng.normal(0, 0.1))
            ya, yb = self.side * y_near, self.side * (y_near + across)
            xa, xb = cx - along / 2, cx + along / 2
            out.append(np.array([[xa, ya], [xb, ya], [xb, yb], [xa, yb]]))
        return out


def stall_map(rows: list[Row]) -> tuple[StallMapUtm, dict[str, bool]]:
    ids, kinds, polys, truth = [], [], [], {}
    for r in rows:
        for (sid, poly), occ in zip(r.stalls(), r.occupied, strict=True):
            ids.append(sid)
            kinds.append(r.kind)
            polys.append(poly)
            truth[sid] = bool(occ)
    return StallMapUtm.from_polygons(ids, kinds, polys), truth


def _nearest_on_rect(rect: np.ndarray, p: np.ndarray) -> np.ndarray:
    lo, hi = rect.min(axis=0), rect.max(axis=0)
    return np.clip(p, lo, hi)


def synth_segment(
    rows: list[Row],
    x_start: float,
    x_end: float,
    speed_mps: float = 3.0,
    cycle_hz: float = 15.0,
    noise_m: float = 0.12,
    p_detect: float = 0.85,
    clutter_per_s: float = 2.0,
    poles: list[tuple[float, float]] | None = None,
    movers: list[tuple[float, float, float, bool]] | None = None,
    gps_bias_xy: tuple[float, float] = (0.0, 0.0),
    vehicle: VehicleConfig | None = None,
    seed: int = 0,
    t0: float = 1_700_000_000.0,
) -> Segment:
    """One pass. ``movers``: (x at t0, lateral y, speed along x, flagged_moving) for cars
    driving by; ``flagged_moving`` False gives a mover the radar mislabels stationary."""
    rng = np.random.default_rng(seed)
    vehicle = vehicle or six_srr_vehicle()
    cars = [c for r in rows for c in r.cars(rng)]
    poles = poles or []
    movers = movers or []
    dur = (x_end - x_start) / speed_mps
    tp = t0 + np.arange(0.0, dur + 1e-9, 0.1)
    true_x = x_start + (tp - t0) * speed_mps
    bx, by = gps_bias_xy
    poses = Poses(
        t=tp,
        x_m=true_x + bx,
        y_m=np.full(tp.size, by),
        heading_rad=np.zeros(tp.size),
        speed_mps=np.full(tp.size, speed_mps),
    )
    cols: dict[str, list] = {k: [] for k in ("t", "fwd", "left", "sensor", "dyn", "gs")}

    def emit(t, sensor, fwd, left, dyn, gs):
        cols["t"].append(t)
        cols["sensor"].append(sensor)
        cols["fwd"].append(fwd)
        cols["left"].append(left)
        cols["dyn"].append(dyn)
        cols["gs"].append(gs)

    tc = t0 + np.arange(0.0, dur, 1.0 / cycle_hz)
    for s in vehicle.sensors:
        yaw = np.radians(s.yaw_deg)
        half = np.radians(s.fov_deg) / 2
        for t in tc + rng.uniform(0, 1.0 / cycle_hz):
            px = x_start + (t - t0) * speed_mps
            sensor_w = np.array([px + s.x_m, s.y_m])  # heading 0: vehicle axes = world axes

            def visible(q, sensor_w=sensor_w, yaw=yaw, reach=s.range_m, half=half) -> bool:
                d = q - sensor_w
                r = np.hypot(d[0], d[1])
                az = (np.arctan2(d[1], d[0]) - yaw + np.pi) % (2 * np.pi) - np.pi
                return r <= reach and abs(az) <= half

            targets = []
            for rect in cars:
                q = _nearest_on_rect(rect, sensor_w)
                if not visible(q):
                    continue
                # The reference point wanders along the face seen: half the time anywhere
                # on it (the bumper, the plate, the wheels), else near the nearest corner.
                lo, hi = rect.min(axis=0), rect.max(axis=0)
                k = 0 if q[1] in (lo[1], hi[1]) else 1  # the face runs along x (k=0) or y
                if rng.random() < 0.5:
                    q[k] = rng.uniform(lo[k], hi[k])
                else:
                    q[k] = np.clip(q[k] + rng.uniform(-0.6, 0.6), lo[k], hi[k])
                targets.append((q, DYNPROP_STATIONARY, 0.0))
            for pole in poles:
                q = np.asarray(pole, float)
                if visible(q) and rng.random() < 0.3:
                    targets.append((q, DYNPROP_STATIONARY, 0.0))
            for mx, my, mv, flagged in movers:
                q = np.array([mx + mv * (t - t0), my])
                if visible(q):
                    targets.append(
                        (q, DYNPROP_ONCOMING if flagged else DYNPROP_STATIONARY, abs(mv))
                    )
            for q, dyn, gs in targets:
                if rng.random() > p_detect:
                    continue
                q = q + rng.normal(0, noise_m, 2)
                emit(t, s.id, q[0] - px, q[1], dyn, gs)
            if rng.random() < clutter_per_s / cycle_hz:
                r = rng.uniform(1.0, s.range_m)
                a = yaw + rng.uniform(-half, half)
                emit(t, s.id, s.x_m + r * np.cos(a), s.y_m + r * np.sin(a), DYNPROP_STATIONARY, 0.0)
    t = np.asarray(cols["t"], float)
    order = np.argsort(t, kind="stable")
    t = t[order]
    fwd = np.asarray(cols["fwd"], float)[order]
    left = np.asarray(cols["left"], float)[order]
    # projected with the (biased) pose at the detection's time
    xw, yw = vehicle_to_world(
        fwd, left, np.interp(t, poses.t, poses.x_m), np.interp(t, poses.t, poses.y_m), 0.0
    )
    n = t.size
    points = ProjectedPoints(
        t=t,
        x_m=np.asarray(xw, float),
        y_m=np.asarray(yw, float),
        fwd_m=fwd,
        left_m=left,
        sensor=np.asarray(cols["sensor"], np.int16)[order],
        dyn_prop=np.asarray(cols["dyn"], np.int8)[order],
        ground_speed_mps=np.asarray(cols["gs"], float)[order],
        rcs_dbsm=np.full(n, np.nan),
        prob_exist=np.full(n, np.nan),
    )
    return Segment(0, points, poses, "end")
