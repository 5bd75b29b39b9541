"""What a simulated world holds: stalls, reflecting objects (static and moving) and curbs.

Every reflecting object is an oriented rectangle in the world plane (UTM metres): parked and
moving vehicles are their footprints; a pole, a hydrant or a tree trunk is a small square,
which is all a radar at bumper height sees of it; a bush is its crown's footprint. A long
reflector (a hedge, a wall, a fence) is a chain of pieces a few metres long, one object
each, because an SRR's tracker reports such a face as several objects along it. Arrays, not
objects per car, because the radar model tests every sensor cycle against every object near
it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Object kinds. The radar model keys RCS, detection probability and the object class on it.
KIND_CAR = 0
KIND_POLE = 1  # light or utility pole (metal, strong reflector)
KIND_HYDRANT = 2
KIND_TREE = 3  # trunk
KIND_SIGN = 4  # sign post
KIND_PEDESTRIAN = 5
KIND_MOTORCYCLE = 6
KIND_TRUCK = 7  # a box truck (vans and long pickups are cars: the same body, longer)
KIND_HEDGE = 8  # one piece of a hedge
KIND_WALL = 9  # one piece of a masonry or concrete wall
KIND_FENCE = 10  # one piece of a board or metal-panel fence
KIND_BUSH = 11  # a shrub on an island or in a tree lawn
KIND_NAMES = (
    "car",
    "pole",
    "hydrant",
    "tree",
    "sign",
    "pedestrian",
    "motorcycle",
    "truck",
    "hedge",
    "wall",
    "fence",
    "bush",
)
# What can be parked in a stall (and so makes it occupied).
VEHICLE_KINDS = (KIND_CAR, KIND_MOTORCYCLE, KIND_TRUCK)
# Long reflectors laid down as chains of pieces.
EXTENDED_KINDS = (KIND_HEDGE, KIND_WALL, KIND_FENCE)
# What hides what stands behind it from a radar at bumper height: bodies, foliage, walls.
# Poles, trunks, posts and people are too thin to cast a shadow worth modelling.
OCCLUDER_KINDS = (
    KIND_CAR,
    KIND_MOTORCYCLE,
    KIND_TRUCK,
    KIND_HEDGE,
    KIND_WALL,
    KIND_FENCE,
    KIND_BUSH,
)


def is_vehicle(kind) -> np.ndarray:
    """Elementwise: can this object be parked in a stall?"""
    return np.isin(np.asarray(kind), VEHICLE_KINDS)


@dataclass(frozen=True)
class Frame:
    """A scene's local frame placed in the world: local (x forward, y left) -> UTM."""

    x0_m: float
    y0_m: float
    theta_rad: float

    def xy(self, lx, ly) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.theta_rad), np.sin(self.theta_rad)
        lx = np.asarray(lx, float)
        ly = np.asarray(ly, float)
        return self.x0_m + c * lx - s * ly, self.y0_m + s * lx + c * ly

    def heading(self, lh) -> np.ndarray:
        return np.asarray(lh, float) + self.theta_rad

    def compose(self, lx: float, ly: float, ltheta: float) -> Frame:
        """A frame placed at (lx, ly, ltheta) inside this one."""
        x, y = self.xy(lx, ly)
        return Frame(float(x), float(y), self.theta_rad + ltheta)


@dataclass
class Stall:
    id: str
    kind: str  # "perpendicular", "parallel", "angled"
    polygon_m: np.ndarray  # (4, 2) UTM corners, counter-clockwise
    occupied: list[tuple[float, float]] = field(default_factory=list)  # UTC intervals

    def occupied_at(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.occupied)


@dataclass
class StaticObjects:
    """Objects that do not move, as columns; a parked car may come or go (t_on, t_off)."""

    cx_m: np.ndarray
    cy_m: np.ndarray
    heading_rad: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    kind: np.ndarray  # int8, KIND_*
    rcs_dbsm: np.ndarray  # the object's mean RCS
    t_on: np.ndarray  # present from (UTC s) ...
    t_off: np.ndarray  # ... until
    stall: np.ndarray  # int32, index of the stall the car is parked in, -1 if none

    def __len__(self) -> int:
        return int(self.cx_m.shape[0])

    @staticmethod
    def from_rows(rows: list[tuple]) -> StaticObjects:
        """rows of (cx, cy, heading, length, width, kind, rcs, t_on, t_off, stall)."""
        if not rows:
            cols = [np.empty(0)] * 10
        else:
            cols = [np.array(c, float) for c in zip(*rows, strict=True)]
        return StaticObjects(
            cols[0],
            cols[1],
            cols[2],
            cols[3],
            cols[4],
            cols[5].astype(np.int8),
            cols[6],
            cols[7],
            cols[8],
            cols[9].astype(np.int32),
        )


@dataclass
class Mover:
    """A moving object that follows a path: s(t) from knots, pose from the sampled path."""

    path_s_m: np.ndarray
    path_x_m: np.ndarray
    path_y_m: np.ndarray
    path_heading_rad: np.ndarray
    t_knots: np.ndarray
    s_knots: np.ndarray
    t_on: float
    t_off: float
    length_m: float
    width_m: float
    kind: int
    rcs_dbsm: float
    label: str = ""  # "oncoming", "leader", "follower", "crossing", "pedestrian", ...

    def at(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """(x, y, heading, vx, vy) at times ``t`` (the velocity by central differences)."""
        t = np.asarray(t, float)
        dt = 0.05
        s = np.interp(t, self.t_knots, self.s_knots)
        s_a = np.interp(t - dt, self.t_knots, self.s_knots)
        s_b = np.interp(t + dt, self.t_knots, self.s_knots)
        p = self.path_s_m
        x = np.interp(s, p, self.path_x_m)
        y = np.interp(s, p, self.path_y_m)
        h = np.interp(s, p, self.path_heading_rad)
        speed = (s_b - s_a) / (2 * dt)
        return x, y, h, speed * np.cos(h), speed * np.sin(h)


def straight_path(x0: float, y0: float, heading_rad: float, length_m: float, ds_m: float = 1.0):
    """(s, x, y, heading) samples of a straight line, for traffic lanes and sidewalks."""
    n = max(2, int(np.ceil(length_m / ds_m)) + 1)
    s = np.linspace(0.0, length_m, n)
    return s, x0 + s * np.cos(heading_rad), y0 + s * np.sin(heading_rad), np.full(n, heading_rad)


def rect_corners(cx, cy, heading, length, width) -> np.ndarray:
    """(..., 4, 2) corners of oriented rectangles, counter-clockwise."""
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = np.asarray(length) / 2, np.asarray(width) / 2
    lx = np.stack([hl, -hl, -hl, hl], -1)
    ly = np.stack([hw, hw, -hw, -hw], -1)
    c, s = np.asarray(c)[..., None], np.asarray(s)[..., None]
    x = np.asarray(cx)[..., None] + c * lx - s * ly
    y = np.asarray(cy)[..., None] + s * lx + c * ly
    return np.stack([x, y], -1)
