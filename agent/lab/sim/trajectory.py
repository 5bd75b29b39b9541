"""The probe car's true motion: a smooth path of straights and arcs with a speed profile.

A scene lays the path down piece by piece (``PathBuilder.straight / arc / stop``); the path
is sampled finely by arc length, a driver's small lateral wander is added, and a speed
profile is built on it the way a driver drives: a target speed per piece, slower where the
path curves (lateral acceleration limit), bounded acceleration and braking, and full stops
with a dwell time. ``Trajectory.at(t)`` then gives the reference point (the vehicle's
centroid, as in the vehicle file) in the world (UTM metres), the heading counter-clockwise
from the grid's east axis, the speed and the yaw rate, vectorized over times.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Comfortable driving limits of a human driver in a lot or on a city street: lateral
# acceleration in turns about 2 m/s^2, gentle acceleration and braking.
A_LAT_MAX_MPS2 = 2.0
A_ACCEL_MPS2 = 1.2
A_BRAKE_MPS2 = 1.6
MIN_CRAWL_MPS = 0.05  # keeps time finite between two samples that are both almost at rest


@dataclass
class _Piece:
    length_m: float
    curvature_per_m: float  # signed, positive = turning left
    speed_mps: float


@dataclass
class PathBuilder:
    """Lays a path down from a start pose: ``straight``, ``arc`` and ``stop`` in order."""

    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float = 3.0  # the target speed of the pieces that name none
    pieces: list[_Piece] = field(default_factory=list)
    stops: list[tuple[float, float]] = field(default_factory=list)  # (s_m, dwell_s)

    @property
    def length_m(self) -> float:
        return float(sum(p.length_m for p in self.pieces))

    def straight(self, length_m: float, speed_mps: float | None = None) -> PathBuilder:
        if length_m > 0:
            self.pieces.append(_Piece(float(length_m), 0.0, speed_mps or self.speed_mps))
        return self

    def arc(self, radius_m: float, angle_deg: float, speed_mps: float | None = None) -> PathBuilder:
        """An arc of ``radius_m``; ``angle_deg`` > 0 turns left (counter-clockwise)."""
        if angle_deg != 0:
            k = np.sign(angle_deg) / radius_m
            length = abs(np.radians(angle_deg)) * radius_m
            self.pieces.append(_Piece(float(length), float(k), speed_mps or self.speed_mps))
        return self

    def stop(self, dwell_s: float) -> PathBuilder:
        """A full stop at the current end of the path (a stop sign, a red light, a U-turn)."""
        self.stops.append((self.length_m, float(dwell_s)))
        return self

    def end_pose(self) -> tuple[float, float, float]:
        x, y, h = self.x_m, self.y_m, self.heading_rad
        for p in self.pieces:
            x, y, h = _advance(x, y, h, p.curvature_per_m, p.length_m)
        return x, y, h


def _advance(x: float, y: float, h: float, k: float, s: float) -> tuple[float, float, float]:
    if k == 0.0:
        return x + s * np.cos(h), y + s * np.sin(h), h
    h1 = h + k * s
    return x + (np.sin(h1) - np.sin(h)) / k, y - (np.cos(h1) - np.cos(h)) / k, h1


@dataclass(frozen=True)
class PathSamples:
    s_m: np.ndarray  # arc length of the samples
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray  # unwrapped
    curvature_per_m: np.ndarray
    target_mps: np.ndarray  # the driver's wanted speed at each sample (before the limits)
    s_nominal_m: np.ndarray  # arc length on the laid-down path (before the wander)

    def actual_s(self, s_nominal_m) -> np.ndarray:
        """Arc length on the driven line of a point named by its laid-down arc length."""
        return np.interp(s_nominal_m, self.s_nominal_m, self.s_m)


def sample_path(
    b: PathBuilder, ds_m: float = 0.1, wander_m: float = 0.0, rng: np.random.Generator | None = None
) -> PathSamples:
    """Samples the path every ``ds_m`` and adds a smooth lateral wander of rms ``wander_m``.

    A human never holds a line exactly: the wander is a low-pass random offset along the
    path's normal with a correlation length of about 15 m, which also bends the heading a
    little (by atan of its slope), as a real drive does.
    """
    xs, ys, hs, ks, vs = [], [], [], [], []
    x, y, h = b.x_m, b.y_m, b.heading_rad
    for p in b.pieces:
        n = max(1, int(np.ceil(p.length_m / ds_m)))
        s = np.linspace(0.0, p.length_m, n + 1)[:-1]
        if p.curvature_per_m == 0.0:
            px = x + s * np.cos(h)
            py = y + s * np.sin(h)
            ph = np.full_like(s, h)
        else:
            k = p.curvature_per_m
            ph = h + k * s
            px = x + (np.sin(ph) - np.sin(h)) / k
            py = y - (np.cos(ph) - np.cos(h)) / k
        xs.append(px)
        ys.append(py)
        hs.append(ph)
        ks.append(np.full_like(s, p.curvature_per_m))
        vs.append(np.full_like(s, p.speed_mps))
        x, y, h = _advance(x, y, h, p.curvature_per_m, p.length_m)
    xs.append(np.array([x]))
    ys.append(np.array([y]))
    hs.append(np.array([h]))
    ks.append(np.array([0.0]))
    vs.append(np.array([vs[-1][-1] if vs else b.speed_mps]))
    px, py, ph = np.concatenate(xs), np.concatenate(ys), np.concatenate(hs)
    pk, pv = np.concatenate(ks), np.concatenate(vs)
    s_nom = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(px), np.diff(py)))])
    if wander_m > 0 and len(px) > 4:
        rng = rng or np.random.default_rng(0)
        knots = np.arange(0.0, s_nom[-1] + 15.0, 15.0)
        d_knots = rng.normal(0.0, wander_m, knots.size)
        d_knots[0] = 0.0  # the car starts where the scene puts it
        # Cosine interpolation between knots: smooth (C1) and bounded by the knot values.
        j = np.clip(np.searchsorted(knots, s_nom, side="right") - 1, 0, knots.size - 2)
        f = (s_nom - knots[j]) / (knots[j + 1] - knots[j])
        w = 0.5 - 0.5 * np.cos(np.pi * f)
        d = d_knots[j] * (1 - w) + d_knots[j + 1] * w
        px = px - np.sin(ph) * d
        py = py + np.cos(ph) * d
        # Heading and curvature of the displaced line, from its own geometry.
        ph = np.unwrap(np.arctan2(np.gradient(py), np.gradient(px)))
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(px), np.diff(py)))])
    if wander_m > 0 and len(px) > 4:
        pk = np.gradient(ph, s, edge_order=1)
    return PathSamples(s, px, py, ph, pk, pv, s_nom)


@dataclass(frozen=True)
class Trajectory:
    """The true motion: knots of (t, s, v) on a sampled path."""

    path: PathSamples
    t_knots: np.ndarray  # seconds since the epoch (UTC), non-decreasing
    s_knots: np.ndarray
    v_knots: np.ndarray

    @property
    def t_start(self) -> float:
        return float(self.t_knots[0])

    @property
    def t_end(self) -> float:
        return float(self.t_knots[-1])

    @property
    def length_m(self) -> float:
        return float(self.path.s_m[-1])

    def s_at(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self.t_knots, self.s_knots)

    def time_at_nominal_s(self, s_nominal_m) -> np.ndarray:
        """When the car first reaches a point named by its laid-down arc length."""
        s = self.path.actual_s(s_nominal_m)
        # s_knots repeat during stops; searchsorted on the left finds the first arrival.
        k = np.clip(np.searchsorted(self.s_knots, s, side="left"), 1, self.s_knots.size - 1)
        s0, s1 = self.s_knots[k - 1], self.s_knots[k]
        t0, t1 = self.t_knots[k - 1], self.t_knots[k]
        f = np.where(s1 > s0, (s - s0) / np.where(s1 > s0, s1 - s0, 1.0), 1.0)
        return t0 + f * (t1 - t0)

    def at(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x_m, y_m, heading_rad, speed_mps, yaw_rate_rps) of the reference point at ``t``."""
        t = np.asarray(t, float)
        s = self.s_at(t)
        v = np.interp(t, self.t_knots, self.v_knots)
        return (*self.pose_at_s(s), v, np.interp(s, self.path.s_m, self.path.curvature_per_m) * v)

    def pose_at_s(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.path
        return (
            np.interp(s, p.s_m, p.x_m),
            np.interp(s, p.s_m, p.y_m),
            np.interp(s, p.s_m, p.heading_rad),
        )


def speed_profile(
    path: PathSamples,
    stops: list[tuple[float, float]],
    t0: float,
    start_dwell_s: float = 2.0,
    end_dwell_s: float = 2.0,
    speed_jitter: float = 0.0,
    rng: np.random.Generator | None = None,
) -> Trajectory:
    """Builds the time law on a sampled path: a driver's speed with physical limits.

    ``speed_jitter`` (a fraction) lets the driver's speed breathe slowly around the target
    (correlation length ~40 m), as nobody holds 7 mph exactly.
    """
    s = path.s_m
    n = s.size
    v = path.target_mps.astype(float).copy()
    if speed_jitter > 0:
        rng = rng or np.random.default_rng(0)
        knots = np.arange(0.0, s[-1] + 40.0, 40.0)
        v *= 1.0 + np.interp(s, knots, rng.normal(0.0, speed_jitter, knots.size))
    # A car cannot take a curve faster than its lateral acceleration allows.
    k = np.abs(path.curvature_per_m)
    v = np.minimum(v, np.sqrt(A_LAT_MAX_MPS2 / np.maximum(k, 1e-9)))
    stop_s = path.actual_s(np.array([ss for ss, _ in stops], float))
    stop_idx = [int(np.clip(np.searchsorted(s, ss), 0, n - 1)) for ss in stop_s]
    v[0] = 0.0
    v[-1] = 0.0
    v[stop_idx] = 0.0
    ds = np.diff(s)
    # Forward pass: bounded acceleration; backward pass: bounded braking. The loops run once
    # over ~1e5 samples for a 30-minute trip, which is fast enough and exact.
    v = v.tolist()
    dsl = ds.tolist()
    for i in range(n - 1):
        lim = (v[i] * v[i] + 2.0 * A_ACCEL_MPS2 * dsl[i]) ** 0.5
        if v[i + 1] > lim:
            v[i + 1] = lim
    for i in range(n - 2, -1, -1):
        lim = (v[i + 1] * v[i + 1] + 2.0 * A_BRAKE_MPS2 * dsl[i]) ** 0.5
        if v[i] > lim:
            v[i] = lim
    v = np.asarray(v)
    dt = 2.0 * ds / np.maximum(v[:-1] + v[1:], MIN_CRAWL_MPS)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    # Dwell times: the car sits still at a stop; knots (t, s) repeat s with a later t.
    dwell = np.zeros(n)
    for (_, d), j in zip(stops, stop_idx, strict=True):
        dwell[j] += d
    t_arr = t + np.concatenate([[0.0], np.cumsum(dwell)[:-1]]) + start_dwell_s
    stopped = np.flatnonzero(dwell > 0)
    t_k = np.insert(t_arr, stopped + 1, t_arr[stopped] + dwell[stopped])
    s_k = np.insert(s, stopped + 1, s[stopped])
    v_k = np.insert(v, stopped + 1, 0.0)
    t_k = np.concatenate([[0.0], t_k, [t_k[-1] + end_dwell_s]])
    s_k = np.concatenate([[0.0], s_k, [s[-1]]])
    v_k = np.concatenate([[0.0], v_k, [0.0]])
    return Trajectory(path, t_k + t0, s_k, v_k)


def build_trajectory(
    b: PathBuilder,
    t0: float,
    rng: np.random.Generator,
    wander_m: float = 0.12,
    speed_jitter: float = 0.06,
    start_dwell_s: float = 2.0,
    end_dwell_s: float = 2.0,
    ds_m: float = 0.1,
) -> Trajectory:
    path = sample_path(b, ds_m=ds_m, wander_m=wander_m, rng=rng)
    return speed_profile(path, b.stops, t0, start_dwell_s, end_dwell_s, speed_jitter, rng)
