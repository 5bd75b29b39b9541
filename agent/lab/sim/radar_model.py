"""Six short-range radars looking at a simulated world: what their object lists report.

The model follows what an ADAS SRR's object interface (Continental ARS/SRR) does, not what a
raw radar sees:

* Each sensor runs its own measurement cycle (60-72 ms, free-running: the six are not
  synchronous and drift against each other), with a little cycle-to-cycle jitter.
* The object list holds one entry per tracked object, not every reflection: a car is one
  point, on the part of its outline nearest the sensor or the dominant scatterer on the
  face it shows (so the points wander along a bumper or a flank from cycle to cycle).
  Now and then a large vehicle is split into two objects, as real trackers do.
* Only what the sensor can see: inside its field of view and range, and not hidden behind
  another body (rays are tested against the rectangles of every vehicle, parked or moving,
  and of every hedge, wall, fence and bush piece; when the nearest point is hidden, the
  visible part of the silhouette is reported instead). A long reflector is a chain of
  pieces (agent.lab.sim.world), so its face returns several objects along it.
* Detection is not certain: the probability falls off towards the edge of the beam and, by
  the radar equation (softened by the tracker's thresholds), with range the sooner the
  smaller the RCS: a pole, a motorcycle or a pedestrian fades before a car does. The RCS a
  target shows fluctuates from cycle to cycle by its kind (foliage ~5 dB, a car's body not
  beyond the measurement's noise), and a flat face (a wall, a fence, a box truck's side)
  loses by its incidence: strong where the ray meets it square, weak at a graze.
* Noise in range (0.10 m + 1.2 %) and azimuth (~0.9 deg, worse at the edge of the beam),
  in the relative velocities; the measured RCS has ~2 dB of noise.
* False objects: ground clutter, curb returns (curbs are the typical stationary clutter of
  a parking scene) and multipath ghosts behind real reflectors at 1.4-2x their range, the
  more the flatter the mirror (a wall three times a car's rate).
* At most 32 objects per sensor and cycle (``max_objects``): the nearest are kept, as the
  sensor sorts by range.
* Optionally (``scatter_spacing_m``, the dense scene's setting) a body is resolved into
  several objects, one per so many metres of the outline it shows (bumper corners, wheel
  houses, mirrors, a hedge's clumps), each detected, occluded and tracked on its own: what
  a near-range sensor reports in a crowded lot when its tracker does not merge them.
* DynProp from the object's own motion relative to the probe's direction (stationary /
  moving / oncoming / crossing / stopped), with a few mislabels and "stationary candidate"
  for young tracks; ProbOfExist grows with the track's age; IDs are track ids, stable while
  the track lives and unique within a cycle.
* VrelLong/VrelLat: the object's velocity minus the sensor's own (the probe's velocity plus
  yaw rate x mount lever arm), in the sensor's frame.

All of it is vectorized over (cycle, object) pairs, processed in time chunks.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, fields

import numpy as np

from agent.car.radar.detections import (
    DYNPROP_CROSSING_MOVING,
    DYNPROP_MOVING,
    DYNPROP_ONCOMING,
    DYNPROP_STATIONARY,
    DYNPROP_STATIONARY_CANDIDATE,
    DYNPROP_STOPPED,
    DYNPROP_UNKNOWN,
)
from agent.lab.sim.world import (
    KIND_BUSH,
    KIND_CAR,
    KIND_FENCE,
    KIND_HEDGE,
    KIND_HYDRANT,
    KIND_MOTORCYCLE,
    KIND_PEDESTRIAN,
    KIND_POLE,
    KIND_SIGN,
    KIND_TREE,
    KIND_TRUCK,
    KIND_WALL,
    OCCLUDER_KINDS,
)

# Truth codes of reports that are no object.
TRUTH_GROUND = -1
TRUTH_GHOST = -2
TRUTH_CURB = -3

# ARS object classes (Obj_3_Extended.Class).
CLASS_POINT, CLASS_CAR, CLASS_TRUCK, CLASS_PEDESTRIAN, CLASS_MOTORCYCLE = 0, 1, 2, 3, 4
CLASS_WIDE = 6  # what a tracker calls a wide stationary structure: walls, hedges, fences


@dataclass
class RadarParams:
    cycle_s: tuple[float, float] = (0.060, 0.072)  # each sensor's period is drawn from this
    cycle_jitter_s: float = 0.0004
    range_sigma_m: float = 0.10
    range_sigma_per_m: float = 0.012
    az_sigma_deg: float = 0.9
    vrel_long_sigma_mps: float = 0.12
    vrel_lat_sigma_mps: float = 0.35
    rcs_sigma_db: float = 2.0
    face_jitter_m: float = 0.30  # rms wander of the reported point along the face
    dominant_prob: float = 0.20  # share of cycles that report another scatterer on the face
    split_prob: float = 0.03  # a second object on the same car (0.08 for long ones)
    ghost_prob: float = 0.015
    ground_clutter_per_cycle: float = 0.20
    curb_clutter_per_m: float = 0.012  # per metre of curb within range, per cycle
    max_objects: int = 32
    # A body resolved into several objects along the outline it shows: one per this many
    # metres (0: one object per body, the tracker's usual), at most scatter_max more.
    scatter_spacing_m: float = 0.0
    scatter_max: int = 12
    coast_cycles: int = 3  # a track survives this many cycles without a detection
    chunk_s: float = 8.0


# kind -> base detection probability (at close range, mid-beam). Foliage returns are
# diffuse and weak: a hedge piece or a bush is found in about half the cycles; a wall's
# face nearly always; a motorcycle's sparse frame less often than a car's body.
_KIND_P0 = {
    KIND_CAR: 0.95,
    KIND_POLE: 0.80,
    KIND_HYDRANT: 0.55,
    KIND_TREE: 0.60,
    KIND_SIGN: 0.45,
    KIND_PEDESTRIAN: 0.70,
    KIND_MOTORCYCLE: 0.75,
    KIND_TRUCK: 0.97,
    KIND_HEDGE: 0.50,
    KIND_WALL: 0.92,
    KIND_FENCE: 0.75,
    KIND_BUSH: 0.50,
}
_KIND_CLASS = {
    KIND_CAR: CLASS_CAR,
    KIND_PEDESTRIAN: CLASS_PEDESTRIAN,
    KIND_MOTORCYCLE: CLASS_MOTORCYCLE,
    KIND_TRUCK: CLASS_TRUCK,
    KIND_HEDGE: CLASS_WIDE,
    KIND_WALL: CLASS_WIDE,
    KIND_FENCE: CLASS_WIDE,
}
# Cycle-to-cycle fluctuation of the RCS a target presents (dB rms), on top of the
# measurement's own noise: foliage is many small scatterers that move in the wind and add
# up differently every cycle (Swerling-like); a flat wall or a car body hardly changes.
_KIND_FLUCT_DB = {KIND_HEDGE: 5.0, KIND_BUSH: 5.0, KIND_FENCE: 2.5, KIND_MOTORCYCLE: 3.0}
# A flat face returns most where the ray meets it square and less the more obliquely
# (specular): loss in dB at grazing incidence, scaled by 1 - cos(incidence). A hedge is
# rough at the wavelength: no such loss.
_KIND_SPECULAR_DB = {KIND_WALL: 14.0, KIND_FENCE: 8.0, KIND_TRUCK: 6.0}
# Multipath ghosts per reflector, as a multiple of RadarParams.ghost_prob: a double bounce
# needs a good mirror; a wall is the best, a box truck's flat side next, a car's curved body
# the reference, a motorcycle's frame a poor one.
_KIND_GHOST = {
    KIND_CAR: 1.0,
    KIND_TRUCK: 1.5,
    KIND_WALL: 3.0,
    KIND_FENCE: 1.0,
    KIND_MOTORCYCLE: 0.5,
}
_OCCLUDER_MIN_HALF_M = 0.25  # an object narrower than 0.5 m casts no shadow worth modelling
# What RadarParams.scatter_spacing_m resolves into several objects: bodies with an outline
# (poles, signs, people stay one point).
_SCATTER_KINDS = (
    KIND_CAR, KIND_TRUCK, KIND_MOTORCYCLE, KIND_HEDGE, KIND_WALL, KIND_FENCE, KIND_BUSH,
)  # fmt: skip
# A report's place on its body in the track key (truth * stride + sub): 0 the nearest point,
# 1 a split track, 2.. the scatterers; scatter_max stays below it.
_SUB_STRIDE = 64


@dataclass
class RadarCycles:
    """One row per sensor measurement cycle, in time order."""

    t_meas: np.ndarray  # float64, UTC: when the cycle's measurement ended
    sensor: np.ndarray  # int16, sensor id
    meas_counter: np.ndarray  # int64, 0..65535
    n_objects: np.ndarray  # int32, objects reported


@dataclass
class RadarReports:
    """One row per reported object, grouped by cycle (index into RadarCycles), nearest first."""

    cycle: np.ndarray  # int64
    obj_id: np.ndarray  # int16, track id 0..255
    dist_long_m: np.ndarray
    dist_lat_m: np.ndarray
    vrel_long_mps: np.ndarray
    vrel_lat_mps: np.ndarray
    arel_long_mps2: np.ndarray
    arel_lat_mps2: np.ndarray
    dyn_prop: np.ndarray  # int8
    rcs_dbsm: np.ndarray
    prob_exist: np.ndarray  # int8, the 0..7 code
    meas_state: np.ndarray  # int8
    dist_long_rms: np.ndarray  # int8 codes 0..31
    dist_lat_rms: np.ndarray
    vrel_long_rms: np.ndarray
    vrel_lat_rms: np.ndarray
    arel_long_rms: np.ndarray
    arel_lat_rms: np.ndarray
    orientation_rms: np.ndarray
    obj_class: np.ndarray  # int8
    orientation_deg: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    truth: np.ndarray  # int64: object index (static first, then movers), or TRUTH_*
    true_x_m: np.ndarray  # the true reflecting point in the world (before noise)
    true_y_m: np.ndarray

    def __len__(self) -> int:
        return int(self.cycle.shape[0])

    def take(self, idx) -> RadarReports:
        return RadarReports(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def concat(parts: list[RadarReports]) -> RadarReports:
        return RadarReports(
            **{
                f.name: np.concatenate([getattr(p, f.name) for p in parts])
                for f in fields(RadarReports)
            }
        )


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def sensor_schedule(
    sensor_ids: list[int], t_start: float, t_end: float, params: RadarParams, rng
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Free-running cycles of every sensor: (t_meas, sensor index, per-sensor cycle number,
    meas_counter), sorted by time."""
    ts, si, ks, mc = [], [], [], []
    for i, _sid in enumerate(sensor_ids):
        period = rng.uniform(*params.cycle_s)
        n = int((t_end - t_start) / period) + 1
        k = np.arange(n)
        t = t_start + rng.uniform(0, period) + k * period + rng.normal(0, params.cycle_jitter_s, n)
        keep = t < t_end
        ts.append(t[keep])
        si.append(np.full(keep.sum(), i))
        ks.append(k[keep])
        mc.append((int(rng.integers(0, 65536)) + k[keep]) % 65536)
    t = np.concatenate(ts)
    order = np.argsort(t, kind="stable")
    return t[order], np.concatenate(si)[order], np.concatenate(ks)[order], np.concatenate(mc)[order]


def _ray_rect(ux, uy, cx, cy, ca, sa, hl, hw):
    """A ray from the origin along (ux, uy) against rectangles (centre, axis cos/sin, half
    sizes): (t_enter, t_exit) along the ray; empty when t_enter > t_exit."""
    # Into each rectangle's own frame: the origin is at q, the direction is d.
    qx = -(cx * ca + cy * sa)
    qy = cx * sa - cy * ca
    dx = ux * ca + uy * sa
    dy = -ux * sa + uy * ca
    with np.errstate(divide="ignore", invalid="ignore"):
        ix = 1.0 / dx
        iy = 1.0 / dy
        t1, t2 = (-hl - qx) * ix, (hl - qx) * ix
        t3, t4 = (-hw - qy) * iy, (hw - qy) * iy
    # A direction parallel to a slab: inside it for all t, or never.
    big = 1e18
    par_x = dx == 0
    in_x = np.abs(qx) <= hl
    t1 = np.where(par_x, np.where(in_x, -big, big), t1)
    t2 = np.where(par_x, np.where(in_x, big, big), t2)
    par_y = dy == 0
    in_y = np.abs(qy) <= hw
    t3 = np.where(par_y, np.where(in_y, -big, big), t3)
    t4 = np.where(par_y, np.where(in_y, big, big), t4)
    t_enter = np.maximum(np.minimum(t1, t2), np.minimum(t3, t4))
    t_exit = np.minimum(np.maximum(t1, t2), np.maximum(t3, t4))
    return t_enter, t_exit


def _same_group_pairs(a_group: np.ndarray, b_group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (i, j) with a_group[i] == b_group[j]; both arrays sorted."""
    lo = np.searchsorted(b_group, a_group, "left")
    hi = np.searchsorted(b_group, a_group, "right")
    cnt = hi - lo
    i = np.repeat(np.arange(a_group.size), cnt)
    start = np.repeat(lo - (np.cumsum(cnt) - cnt), cnt)
    j = start + np.arange(cnt.sum())
    return i, j


@dataclass
class _Pairs:
    """(cycle, object) pairs of one chunk, everything in the cycle's sensor frame."""

    cyc: np.ndarray  # global cycle index
    obj: np.ndarray  # object index
    cx: np.ndarray  # object centre, sensor frame
    cy: np.ndarray
    ca: np.ndarray  # cos/sin of the object's heading in the sensor frame
    sa: np.ndarray
    hl: np.ndarray
    hw: np.ndarray
    vx: np.ndarray  # object velocity minus sensor velocity, sensor frame
    vy: np.ndarray
    vgx: np.ndarray  # the object's own ground velocity, in the probe's frame (fwd, left)
    vgy: np.ndarray
    kind: np.ndarray
    rcs: np.ndarray
    moving: np.ndarray  # bool: a mover (traffic, pedestrian)

    def take(self, idx) -> _Pairs:
        return _Pairs(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})


def _in_view(x, y, half_fov, rmax, margin_rad=0.0):
    r = np.hypot(x, y)
    return (r <= rmax) & (np.abs(np.arctan2(y, x)) <= half_fov + margin_rad) & (r > 0.05)


def _occluded(pc, px, py, pobj, pairs: _Pairs, occl_mask: np.ndarray) -> np.ndarray:
    """Is the segment from the sensor to each point (sorted by cycle) blocked by a car of
    the same cycle other than the point's own object?"""
    occ_idx = np.flatnonzero(occl_mask)
    i, j = _same_group_pairs(pc, pairs.cyc[occ_idx])
    j = occ_idx[j]
    keep = pairs.obj[j] != pobj[i]
    i, j = i[keep], j[keep]
    te, tx = _ray_rect(
        px[i], py[i], pairs.cx[j], pairs.cy[j], pairs.ca[j], pairs.sa[j], pairs.hl[j], pairs.hw[j]
    )
    # Blocked when the ray crosses the other rectangle strictly before reaching the point.
    hit = (te < tx) & (te < 1.0 - 1e-4) & (tx > 1e-4)
    out = np.zeros(pc.size, bool)
    out[i[hit]] = True
    return out


def _silhouette(p: _Pairs):
    """The visible outline of each rectangle: its extreme corner a, nearest corner m, other
    extreme corner c, and the lengths |m - a|, |c - m|."""
    lx = np.stack([p.hl, -p.hl, -p.hl, p.hl], -1)
    ly = np.stack([p.hw, p.hw, -p.hw, -p.hw], -1)
    X = p.cx[:, None] + p.ca[:, None] * lx - p.sa[:, None] * ly
    Y = p.cy[:, None] + p.sa[:, None] * lx + p.ca[:, None] * ly
    b = _wrap(np.arctan2(Y, X) - np.arctan2(p.cy, p.cx)[:, None])
    n = np.arange(p.cyc.size)
    i_min, i_max = np.argmin(b, 1), np.argmax(b, 1)
    i_near = np.argmin(X * X + Y * Y, 1)
    a = np.stack([X[n, i_min], Y[n, i_min]], -1)
    m = np.stack([X[n, i_near], Y[n, i_near]], -1)
    c = np.stack([X[n, i_max], Y[n, i_max]], -1)
    return a, m, c, np.linalg.norm(m - a, axis=1), np.linalg.norm(c - m, axis=1)


def _silhouette_points(p: _Pairs, fractions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points along the visible outline (extreme corner -> nearest corner -> other extreme
    corner), at the given fractions of its length: (n, k) arrays (``fractions`` (k,), the
    same for every rectangle, or (n, k))."""
    a, m, c, l1, l2 = _silhouette(p)
    fr = fractions if fractions.ndim == 2 else fractions[None, :]
    s = fr * (l1 + l2)[:, None]
    f1 = np.clip(s / np.maximum(l1, 1e-9)[:, None], 0, 1)
    f2 = np.clip((s - l1[:, None]) / np.maximum(l2, 1e-9)[:, None], 0, 1)
    first = s <= l1[:, None]
    qx = np.where(
        first, a[:, None, 0] + f1 * (m - a)[:, None, 0], m[:, None, 0] + f2 * (c - m)[:, None, 0]
    )
    qy = np.where(
        first, a[:, None, 1] + f1 * (m - a)[:, None, 1], m[:, None, 1] + f2 * (c - m)[:, None, 1]
    )
    return qx, qy


class RadarSimulator:
    """Runs the six sensors over a scene's trajectory."""

    def __init__(self, scene, params: RadarParams | None = None):
        self.scene = scene
        self.params = params or RadarParams()
        self.sensors = list(scene.vehicle.sensors)

    # -- candidate pairs ---------------------------------------------------------------

    def _pairs(self, cyc: np.ndarray, S: dict) -> _Pairs:
        """Coarse visibility of every object in the cycles ``cyc``: bounding circle against
        the field of view's wedge (with the circle's angular half-size as margin)."""
        objs = self.scene.objects
        tc = S["t"][cyc]
        sx, sy, syaw = S["sx"][cyc], S["sy"][cyc], S["syaw"][cyc]
        half, rmax = S["half"][cyc], S["rmax"][cyc]
        out = []
        # The largest object's half-diagonal: a box truck's centre may lie beyond the range.
        r_obj = 0.5 * float(np.max(np.hypot(objs.length_m, objs.width_m))) if len(objs) else 0.0
        reach = float(rmax.max()) + max(4.0, r_obj + 1.0)
        x_lo, x_hi = sx.min() - reach, sx.max() + reach
        y_lo, y_hi = sy.min() - reach, sy.max() + reach
        t_lo, t_hi = tc.min(), tc.max()
        sel = np.flatnonzero(
            (objs.cx_m > x_lo)
            & (objs.cx_m < x_hi)
            & (objs.cy_m > y_lo)
            & (objs.cy_m < y_hi)
            & (objs.t_on <= t_hi)
            & (objs.t_off > t_lo)
        )
        states = []
        if sel.size:
            z = np.zeros(sel.size)
            states.append(
                (
                    sel,
                    objs.cx_m[sel][None, :],
                    objs.cy_m[sel][None, :],
                    objs.heading_rad[sel][None, :],
                    z[None, :],
                    z[None, :],
                    objs.t_on[sel][None, :],
                    objs.t_off[sel][None, :],
                    False,
                )
            )
        n_static = len(objs)
        for k, m in enumerate(self.scene.movers):
            if m.t_off <= t_lo or m.t_on > t_hi:
                continue
            x, y, h, vx, vy = m.at(tc)
            states.append(
                (
                    np.array([n_static + k]),
                    x[:, None],
                    y[:, None],
                    h[:, None],
                    vx[:, None],
                    vy[:, None],
                    np.array([[m.t_on]]),
                    np.array([[m.t_off]]),
                    True,
                )
            )
        for idx, X, Y, H, VX, VY, TON, TOFF, moving in states:
            if moving:
                L = np.array([self.scene.movers[idx[0] - n_static].length_m])
                W = np.array([self.scene.movers[idx[0] - n_static].width_m])
                kind = np.array([self.scene.movers[idx[0] - n_static].kind])
                rcs = np.array([self.scene.movers[idx[0] - n_static].rcs_dbsm])
            else:
                L, W = objs.length_m[idx], objs.width_m[idx]
                kind, rcs = objs.kind[idx], objs.rcs_dbsm[idx]
            dx = X - sx[:, None]
            dy = Y - sy[:, None]
            d = np.hypot(dx, dy)
            rad = 0.5 * np.hypot(L, W)[None, :]
            bearing = _wrap(np.arctan2(dy, dx) - syaw[:, None])
            margin = np.arcsin(np.clip(rad / np.maximum(d, 1e-6), 0, 1))
            ok = (d < rmax[:, None] + rad) & (np.abs(bearing) < half[:, None] + margin + 0.02)
            ok &= (tc[:, None] >= TON) & (tc[:, None] < TOFF)
            ci, oi = np.nonzero(ok)
            if ci.size == 0:
                continue
            shape = ok.shape
            H, VX, VY = (np.broadcast_to(a, shape)[ci, oi] for a in (H, VX, VY))
            c = cyc[ci]
            ys = syaw[ci]
            cs, sn = np.cos(ys), np.sin(ys)
            ddx, ddy = dx[ci, oi], dy[ci, oi]
            hh = H - ys
            rvx = VX - S["svx"][c]
            rvy = VY - S["svy"][c]
            eh = S["h"][c]
            ce, se = np.cos(eh), np.sin(eh)
            out.append(
                _Pairs(
                    cyc=c,
                    obj=idx[oi],
                    cx=cs * ddx + sn * ddy,
                    cy=-sn * ddx + cs * ddy,
                    ca=np.cos(hh),
                    sa=np.sin(hh),
                    hl=np.asarray(L, float)[oi] / 2,
                    hw=np.asarray(W, float)[oi] / 2,
                    vx=cs * rvx + sn * rvy,
                    vy=-sn * rvx + cs * rvy,
                    vgx=ce * VX + se * VY,
                    vgy=-se * VX + ce * VY,
                    kind=np.asarray(kind)[oi].astype(np.int8),
                    rcs=np.asarray(rcs, float)[oi],
                    moving=np.full(ci.size, moving),
                )
            )
        if not out:
            e = np.empty(0)
            return _Pairs(
                np.empty(0, np.int64),
                np.empty(0, np.int64),
                e,
                e,
                e,
                e,
                e,
                e,
                e,
                e,
                e,
                e,
                np.empty(0, np.int8),
                e,
                np.empty(0, bool),
            )
        allp = _Pairs(
            **{f.name: np.concatenate([getattr(p, f.name) for p in out]) for f in fields(_Pairs)}
        )
        return allp.take(np.argsort(allp.cyc, kind="stable"))

    # -- one chunk ---------------------------------------------------------------------

    def _chunk(self, cyc: np.ndarray, S: dict, rng) -> dict:
        P = self.params
        p = self._pairs(cyc, S)
        half = S["half"][p.cyc]
        rmax = S["rmax"][p.cyc]
        n = p.cyc.size
        # Nearest point of each rectangle: clamp the sensor's position in its frame.
        qx = -(p.cx * p.ca + p.cy * p.sa)
        qy = p.cx * p.sa - p.cy * p.ca
        inside = (np.abs(qx) < p.hl) & (np.abs(qy) < p.hw)
        lx0 = np.clip(qx, -p.hl, p.hl)
        ly0 = np.clip(qy, -p.hw, p.hw)
        X0 = p.cx + p.ca * lx0 - p.sa * ly0
        Y0 = p.cy + p.sa * lx0 + p.ca * ly0
        vis0 = _in_view(X0, Y0, half, rmax)
        # Nearest point outside the beam: the visible part starts where a beam edge enters.
        Xv, Yv = X0.copy(), Y0.copy()
        best = np.where(vis0, 0.0, np.inf)
        for sgn in (-1.0, 1.0):
            ux, uy = np.cos(sgn * half), np.sin(sgn * half)
            te, tx = _ray_rect(ux, uy, p.cx, p.cy, p.ca, p.sa, p.hl, p.hw)
            hit = (~vis0) & (te <= tx) & (te > 0) & (te <= rmax) & (te < best)
            best = np.where(hit, te, best)
            Xv = np.where(hit, te * ux, Xv)
            Yv = np.where(hit, te * uy, Yv)
        visible = np.isfinite(best) & ~inside
        # The face the visible point lies on: an end (local x = +-hl) or a flank (y = +-hw).
        lxv = (Xv - p.cx) * p.ca + (Yv - p.cy) * p.sa
        lyv = -(Xv - p.cx) * p.sa + (Yv - p.cy) * p.ca
        e = np.abs(lxv) / np.maximum(p.hl, 1e-9)
        f = np.abs(lyv) / np.maximum(p.hw, 1e-9)
        corner = (e > 0.999) & (f > 0.999)
        # At a corner both faces show; pick one by how much of it the sensor sees.
        w_end = p.hw * np.abs(qx)
        w_side = p.hl * np.abs(qy)
        end_face = np.where(corner, rng.random(n) * (w_end + w_side) < w_end, e >= f)
        along = np.where(end_face, lyv, lxv)
        extent = np.where(end_face, p.hw, p.hl)
        sig = np.minimum(P.face_jitter_m, 0.5 * extent)
        jit = np.clip(along + rng.normal(0, 1, n) * sig, -extent, extent)
        dom = rng.random(n) < P.dominant_prob
        jit = np.where(dom, rng.uniform(-1, 1, n) * extent, jit)
        lx1 = np.where(end_face, np.sign(lxv) * p.hl, jit)
        ly1 = np.where(end_face, jit, np.sign(lyv) * p.hw)
        X1 = p.cx + p.ca * lx1 - p.sa * ly1
        Y1 = p.cy + p.sa * lx1 + p.ca * ly1
        ok1 = _in_view(X1, Y1, half, rmax)
        X1 = np.where(ok1, X1, Xv)
        Y1 = np.where(ok1, Y1, Yv)
        # The RCS the target shows this cycle: its mean, its kind's fluctuation, and for a
        # flat face the specular loss at the incidence of the ray on the face it hit.
        r1 = np.hypot(X1, Y1)
        az1 = np.arctan2(Y1, X1)
        fluct = np.select([p.kind == k for k in _KIND_FLUCT_DB], list(_KIND_FLUCT_DB.values()), 0)
        spec = np.select(
            [p.kind == k for k in _KIND_SPECULAR_DB], list(_KIND_SPECULAR_DB.values()), 0
        )
        nx = np.where(end_face, p.ca, -p.sa)  # the face's normal, sensor frame
        ny = np.where(end_face, p.sa, p.ca)
        cos_inc = np.abs(X1 * nx + Y1 * ny) / np.maximum(r1, 1e-9)
        rcs_now = p.rcs + rng.normal(0.0, 1.0, n) * fluct - spec * (1.0 - cos_inc)
        # Detection probability: beam edge and range (radar equation, softened).
        p0 = np.select([p.kind == k for k in _KIND_P0], list(_KIND_P0.values()), 0.5)
        edge = 1.0 - 0.45 * np.clip((np.abs(az1) / half - 0.7) / 0.3, 0, 1)
        r50 = rmax * 1.25 * 10 ** ((rcs_now - 10.0) / 60.0)
        p_range = 1.0 / (1.0 + np.exp((r1 - r50) / (0.12 * r50)))
        p_det = p0 * edge * p_range
        detected = visible & (rng.random(n) < p_det)
        # A second report on the same vehicle (a split track), mostly long vehicles.
        long_body = np.isin(p.kind, (KIND_CAR, KIND_TRUCK))
        p_split = np.where(long_body, np.where(p.hl > 2.6, 2.5, 1.0) * P.split_prob, 0.0)
        split = detected & (rng.random(n) < p_split)
        # Occlusion of the chosen points by the other bodies of the cycle: vehicles (parked
        # and moving), hedges, walls, fences, bushes.
        occluder = np.isin(p.kind, OCCLUDER_KINDS) & (np.maximum(p.hl, p.hw) > _OCCLUDER_MIN_HALF_M)
        di = np.flatnonzero(detected)
        blocked = _occluded(p.cyc[di], X1[di], Y1[di], p.obj[di], p, occluder)
        PX, PY = X1[di].copy(), Y1[di].copy()
        if blocked.any():
            # Part of the car may still show: try points along its visible silhouette.
            bi = di[blocked]
            fr = np.array([0.5, 0.3, 0.7, 0.1, 0.9, 0.02, 0.98])
            sx_, sy_ = _silhouette_points(p.take(bi), fr)
            found = np.zeros(bi.size, bool)
            fx, fy = np.zeros(bi.size), np.zeros(bi.size)
            for k in range(fr.size):
                todo = np.flatnonzero(~found)
                if todo.size == 0:
                    break
                cx_, cy_ = sx_[todo, k], sy_[todo, k]
                b = bi[todo]
                ok = _in_view(cx_, cy_, half[b], rmax[b])
                okb = np.flatnonzero(ok)
                if okb.size:
                    bl = _occluded(p.cyc[b[okb]], cx_[okb], cy_[okb], p.obj[b[okb]], p, occluder)
                    good = okb[~bl]
                    found[todo[good]] = True
                    fx[todo[good]] = cx_[good]
                    fy[todo[good]] = cy_[good]
            blk = np.flatnonzero(blocked)
            PX[blk] = fx
            PY[blk] = fy
            keep = ~blocked | np.isin(np.arange(di.size), blk[found])
            di, PX, PY = di[keep], PX[keep], PY[keep]
        # Split tracks: another silhouette point, if visible and clear of the first.
        si = np.flatnonzero(split)
        si = si[np.isin(si, di)]
        SX = SY = np.empty(0)
        if si.size:
            qx_, qy_ = _silhouette_points(p.take(si), np.linspace(0.05, 0.95, 7))
            pick = rng.integers(0, 7, si.size)
            SX, SY = qx_[np.arange(si.size), pick], qy_[np.arange(si.size), pick]
            ok = _in_view(SX, SY, half[si], rmax[si])
            ok[ok] = ~_occluded(p.cyc[si[ok]], SX[ok], SY[ok], p.obj[si[ok]], p, occluder)
            first = np.searchsorted(di, si)
            far = np.hypot(SX - PX[first], SY - PY[first]) > 1.0
            ok &= far
            si, SX, SY = si[ok], SX[ok], SY[ok]
        ci_, CX, CY, c_sub = self._scatterers(p, di, p_det, half, rmax, occluder, rng)
        idx = np.concatenate([di, si, ci_])
        X = np.concatenate([PX, SX, CX])
        Y = np.concatenate([PY, SY, CY])
        sub = np.concatenate([np.zeros(di.size, np.int64), np.ones(si.size, np.int64), c_sub])
        real = {
            "cyc": p.cyc[idx],
            "x": X,
            "y": Y,
            "vx": p.vx[idx],
            "vy": p.vy[idx],
            "vgx": p.vgx[idx],
            "vgy": p.vgy[idx],
            "kind": p.kind[idx],
            "rcs": rcs_now[idx],
            "moving": p.moving[idx],
            "truth": p.obj[idx],
            "sub": sub,
            "heading": np.arctan2(p.sa[idx], p.ca[idx]),
            "len": 2 * p.hl[idx],
            "wid": 2 * p.hw[idx],
        }
        clutter = self._clutter(cyc, S, p, occluder, rng)
        return {"real": real, "clutter": clutter}

    def _scatterers(self, p: _Pairs, di, p_det, half, rmax, occluder, rng):
        """RadarParams.scatter_spacing_m: more objects along the visible outline of each
        detected body (``di``), evenly spread with a little jitter, each detected with its
        body's probability, in view and not occluded. Returns (pair index, x, y, sub)."""
        P = self.params
        none = (np.empty(0, np.int64), np.empty(0), np.empty(0), np.empty(0, np.int64))
        if P.scatter_spacing_m <= 0 or di.size == 0:
            return none
        bi = di[np.isin(p.kind[di], _SCATTER_KINDS)]
        if bi.size == 0:
            return none
        _, _, _, l1, l2 = _silhouette(p.take(bi))
        k_max = min(int(P.scatter_max), _SUB_STRIDE - 2)
        k = np.minimum(np.floor((l1 + l2) / P.scatter_spacing_m), k_max).astype(np.int64)
        rep = np.repeat(np.arange(bi.size), k)
        if rep.size == 0:
            return none
        j = np.arange(rep.size) - np.repeat(np.cumsum(k) - k, k)
        frac = (j + 0.5 + rng.uniform(-0.35, 0.35, rep.size)) / k[rep]
        rows = bi[rep]
        qx, qy = _silhouette_points(p.take(rows), frac[:, None])
        qx, qy = qx[:, 0], qy[:, 0]
        ok = _in_view(qx, qy, half[rows], rmax[rows]) & (rng.random(rows.size) < p_det[rows])
        o = np.flatnonzero(ok)
        o = o[~_occluded(p.cyc[rows[o]], qx[o], qy[o], p.obj[rows[o]], p, occluder)]
        return rows[o], qx[o], qy[o], 2 + j[o]

    def _clutter(self, cyc, S, p: _Pairs, occluder, rng) -> dict:
        """Ground and curb returns in the cycles ``cyc`` (not behind cars)."""
        P = self.params
        half, rmax = S["half"][cyc], S["rmax"][cyc]
        # Ground: uniform over the beam's area.
        k = rng.poisson(P.ground_clutter_per_cycle, cyc.size)
        gc = np.repeat(cyc, k)
        gi = np.repeat(np.arange(cyc.size), k)
        r = rmax[gi] * np.sqrt(rng.uniform(0.01, 1.0, gc.size))
        a = rng.uniform(-1, 1, gc.size) * half[gi]
        gx, gy = r * np.cos(a), r * np.sin(a)
        truth = np.full(gc.size, TRUTH_GROUND)
        # Curbs: points drawn along the stretch of each curb inside the range circle.
        cx_l, cy_l, cc_l = [gx], [gy], [gc]
        truth_l = [truth]
        curbs = self.scene.curbs_m
        if curbs.shape[0]:
            sx, sy, syaw = S["sx"][cyc], S["sy"][cyc], S["syaw"][cyc]
            a0 = curbs[:, 0, :]
            d = curbs[:, 1, :] - a0
            seg_len = np.hypot(d[:, 0], d[:, 1])
            u = d / np.maximum(seg_len, 1e-9)[:, None]
            rx = sx[:, None] - a0[None, :, 0]
            ry = sy[:, None] - a0[None, :, 1]
            along = rx * u[None, :, 0] + ry * u[None, :, 1]
            perp = np.abs(rx * u[None, :, 1] - ry * u[None, :, 0])
            R = rmax[:, None]
            half_chord = np.sqrt(np.maximum(R * R - perp * perp, 0.0))
            lo = np.clip(along - half_chord, 0, seg_len[None, :])
            hi = np.clip(along + half_chord, 0, seg_len[None, :])
            length = np.where(perp < R, hi - lo, 0.0)
            k = rng.poisson(P.curb_clutter_per_m * length)
            ci, si = np.nonzero(k)
            reps = k[ci, si]
            ci, si = np.repeat(ci, reps), np.repeat(si, reps)
            pos = lo[ci, si] + rng.random(ci.size) * (hi[ci, si] - lo[ci, si])
            wx = a0[si, 0] + pos * u[si, 0] - sx[ci]
            wy = a0[si, 1] + pos * u[si, 1] - sy[ci]
            c, s = np.cos(syaw[ci]), np.sin(syaw[ci])
            lx, ly = c * wx + s * wy, -s * wx + c * wy
            ok = _in_view(lx, ly, half[ci], rmax[ci])
            cx_l.append(lx[ok])
            cy_l.append(ly[ok])
            cc_l.append(cyc[ci[ok]])
            truth_l.append(np.full(int(ok.sum()), TRUTH_CURB))
        x = np.concatenate(cx_l)
        y = np.concatenate(cy_l)
        c = np.concatenate(cc_l)
        truth = np.concatenate(truth_l)
        order = np.argsort(c, kind="stable")
        x, y, c, truth = x[order], y[order], c[order], truth[order]
        blocked = _occluded(c, x, y, np.full(c.size, -1), p, occluder)
        x, y, c, truth = x[~blocked], y[~blocked], c[~blocked], truth[~blocked]
        svx, svy, syaw = S["svx"][c], S["svy"][c], S["syaw"][c]
        cs, sn = np.cos(syaw), np.sin(syaw)
        return {
            "cyc": c,
            "x": x,
            "y": y,
            "vx": -(cs * svx + sn * svy),
            "vy": -(-sn * svx + cs * svy),
            "truth": truth,
        }

    # -- the whole trip ----------------------------------------------------------------

    def run(self, rng: np.random.Generator) -> tuple[RadarCycles, RadarReports]:
        P = self.params
        traj = self.scene.trajectory
        ids = [s.id for s in self.sensors]
        t, si, kseq, mcount = sensor_schedule(ids, traj.t_start, traj.t_end, P, rng)
        x, y, h, v, w = traj.at(t)
        mx = np.array([s.x_m for s in self.sensors])[si]
        my = np.array([s.y_m for s in self.sensors])[si]
        myaw = np.radians(np.array([s.yaw_deg for s in self.sensors]))[si]
        c, s_ = np.cos(h), np.sin(h)
        ox, oy = c * mx - s_ * my, s_ * mx + c * my  # lever arm in the world
        S = {
            "t": t,
            "h": h,
            "sx": x + ox,
            "sy": y + oy,
            "syaw": h + myaw,
            # The sensor moves with the car plus the yaw rate's sweep of its lever arm.
            "svx": v * c - w * oy,
            "svy": v * s_ + w * ox,
            "half": np.radians(np.array([s.fov_deg for s in self.sensors]))[si] / 2,
            "rmax": np.array([s.range_m for s in self.sensors])[si],
        }
        reals, clutters = [], []
        edges = np.arange(traj.t_start, traj.t_end + P.chunk_s, P.chunk_s)
        bounds = np.searchsorted(t, edges)
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            if b <= a:
                continue
            out = self._chunk(np.arange(a, b), S, rng)
            reals.append(out["real"])
            clutters.append(out["clutter"])
        real = {k: np.concatenate([r[k] for r in reals]) for k in reals[0]}
        clut = {k: np.concatenate([r[k] for r in clutters]) for k in clutters[0]}
        return self._finish(t, si, kseq, mcount, S, real, clut, rng)

    def _finish(self, t, si, kseq, mcount, S, real, clut, rng):
        """Measurement noise, ghosts, the object cap, track ages and ids, the fields."""
        P = self.params
        half = S["half"]
        # Noise on the real targets in polar coordinates, as the radar measures.
        nr = real["cyc"].size
        r = np.hypot(real["x"], real["y"])
        az = np.arctan2(real["y"], real["x"])
        sig_r = P.range_sigma_m + P.range_sigma_per_m * r
        sig_az = np.radians(P.az_sigma_deg) * (1 + 0.8 * (az / half[real["cyc"]]) ** 2)
        rm = r + rng.normal(0, 1, nr) * sig_r
        azm = az + rng.normal(0, 1, nr) * sig_az
        # Ghosts: a double bounce between the probe and a car shows it again farther away.
        g_mult = np.select(
            [real["kind"] == k for k in _KIND_GHOST], list(_KIND_GHOST.values()), 0.0
        )
        g = np.flatnonzero(rng.random(nr) < P.ghost_prob * g_mult)
        g_r = rm[g] * rng.uniform(1.4, 2.0, g.size)
        g_ok = g_r <= S["rmax"][real["cyc"][g]]
        g = g[g_ok]
        g_r = g_r[g_ok]
        g_az = azm[g] + np.radians(rng.normal(0, 1.5, g.size))
        nc = clut["cyc"].size
        cyc = np.concatenate([real["cyc"], clut["cyc"], real["cyc"][g]])
        dl = np.concatenate([rm * np.cos(azm), clut["x"], g_r * np.cos(g_az)])
        dt = np.concatenate([rm * np.sin(azm), clut["y"], g_r * np.sin(g_az)])
        vx = np.concatenate([real["vx"], clut["vx"], real["vx"][g]])
        vy = np.concatenate([real["vy"], clut["vy"], real["vy"][g]])
        truth = np.concatenate([real["truth"], clut["truth"], np.full(g.size, TRUTH_GHOST)])
        kind = np.concatenate([real["kind"], np.full(nc, -1, np.int8), real["kind"][g]])
        is_real = np.concatenate([np.ones(nr, bool), np.zeros(nc + g.size, bool)])
        moving = np.concatenate([real["moving"], np.zeros(nc, bool), real["moving"][g]])
        vgx = np.concatenate([real["vgx"], np.zeros(nc), real["vgx"][g]])
        vgy = np.concatenate([real["vgy"], np.zeros(nc), real["vgy"][g]])
        sub = np.concatenate([real["sub"], np.zeros(nc + g.size, np.int64)])
        rcs_mean = np.concatenate(
            [real["rcs"], rng.normal(-10.0, 3.0, nc), real["rcs"][g] - rng.uniform(8, 14, g.size)]
        )
        # Where the reflection truly is (the world point before noise), for tests.
        sx, sy, syaw = S["sx"][cyc], S["sy"][cyc], S["syaw"][cyc]
        tx_s = np.concatenate([real["x"], clut["x"], real["x"][g]])
        ty_s = np.concatenate([real["y"], clut["y"], real["y"][g]])
        cs, sn = np.cos(syaw), np.sin(syaw)
        true_x = sx + cs * tx_s - sn * ty_s
        true_y = sy + sn * tx_s + cs * ty_s
        heading = np.concatenate([real["heading"], np.zeros(nc + g.size)])
        length = np.concatenate([real["len"], np.full(nc + g.size, 0.2)])
        width = np.concatenate([real["wid"], np.full(nc + g.size, 0.2)])
        # The sensor keeps its max_objects nearest objects, sorted by range.
        rng_m = np.hypot(dl, dt)
        order = np.lexsort((rng_m, cyc))
        cyc_s = cyc[order]
        start = np.searchsorted(cyc_s, cyc_s, "left")
        rank = np.arange(cyc_s.size) - start
        order = order[rank < P.max_objects]
        sel = {
            "cyc": cyc,
            "dl": dl,
            "dt": dt,
            "vx": vx,
            "vy": vy,
            "truth": truth,
            "kind": kind,
            "is_real": is_real,
            "moving": moving,
            "vgx": vgx,
            "vgy": vgy,
            "sub": sub,
            "rcs": rcs_mean,
            "tx": true_x,
            "ty": true_y,
            "heading": heading,
            "len": length,
            "wid": width,
        }
        sel = {k: a[order] for k, a in sel.items()}
        m = sel["cyc"].size
        # Tracks: the same object seen by the same sensor with at most coast_cycles gaps.
        key = np.where(sel["is_real"], sel["truth"] * _SUB_STRIDE + sel["sub"], -1 - np.arange(m))
        sens = si[sel["cyc"]]
        kk = kseq[sel["cyc"]]
        o = np.lexsort((kk, key, sens))
        new_run = np.ones(m, bool)
        if m > 1:
            same = (sens[o][1:] == sens[o][:-1]) & (key[o][1:] == key[o][:-1])
            close = (kk[o][1:] - kk[o][:-1]) <= P.coast_cycles + 1
            new_run[1:] = ~(same & close)
        run_o = np.cumsum(new_run) - 1
        run_start_k = kk[o][new_run]
        age = np.empty(m, np.int64)
        age[o] = kk[o] - run_start_k[run_o]
        run = np.empty(m, np.int64)
        run[o] = run_o
        n_runs = int(run_o[-1]) + 1 if m else 0
        run_sensor = np.empty(n_runs, np.int64)
        run_first = np.full(n_runs, np.iinfo(np.int64).max)
        run_last = np.full(n_runs, -1)
        run_sensor[run] = sens
        np.minimum.at(run_first, run, kk)
        np.maximum.at(run_last, run, kk)
        run_id = _allocate_ids(run_sensor, run_first, run_last)
        obj_id = run_id[run]
        # DynProp: what the sensor makes of the object's motion over ground.
        gs = np.hypot(sel["vgx"], sel["vgy"])
        along = sel["vgx"] / np.maximum(gs, 1e-9)
        dyn = np.full(m, DYNPROP_STATIONARY, np.int8)
        mv = sel["moving"]
        dyn[mv & (gs < 0.4)] = DYNPROP_STOPPED
        fast = mv & (gs >= 0.4)
        dyn[fast & (along > 0.5)] = DYNPROP_MOVING
        dyn[fast & (along < -0.5)] = DYNPROP_ONCOMING
        dyn[fast & (np.abs(along) <= 0.5)] = DYNPROP_CROSSING_MOVING
        u = rng.random(m)
        young = age <= 1
        dyn[~mv & young & (u < 0.3)] = DYNPROP_STATIONARY_CANDIDATE
        u2 = rng.random(m)
        dyn[u2 < 0.03] = DYNPROP_UNKNOWN
        dyn[~mv & (u2 >= 0.03) & (u2 < 0.045)] = DYNPROP_MOVING
        dyn[mv & (u2 >= 0.03) & (u2 < 0.05)] = DYNPROP_STATIONARY_CANDIDATE
        clut_m = ~sel["is_real"] & (sel["truth"] != TRUTH_GHOST)
        u3 = rng.random(m)
        dyn[clut_m] = np.where(
            u3[clut_m] < 0.7,
            DYNPROP_STATIONARY,
            np.where(u3[clut_m] < 0.9, DYNPROP_STATIONARY_CANDIDATE, DYNPROP_UNKNOWN),
        )
        # ProbOfExist from the track's age (a young track is not yet believed).
        pe = np.select([age == 0, age == 1, age == 2, age <= 4], [3, 4, 5, 6], 7).astype(np.int8)
        pe = np.maximum(pe - (rng.random(m) < 0.1), 1).astype(np.int8)
        pe[~sel["is_real"]] = rng.integers(1, 4, int((~sel["is_real"]).sum()))
        meas_state = np.where(age == 0, 1, 2).astype(np.int8)
        # Velocity and RCS measurements.
        vrl = sel["vx"] + rng.normal(0, P.vrel_long_sigma_mps, m)
        vrt = sel["vy"] + rng.normal(0, P.vrel_lat_sigma_mps, m)
        rcs = sel["rcs"] + rng.normal(0, P.rcs_sigma_db, m)
        r_sel = np.hypot(sel["dl"], sel["dt"])
        rms_r = _rms_code(P.range_sigma_m + P.range_sigma_per_m * r_sel)
        rms_lat = _rms_code(r_sel * np.radians(P.az_sigma_deg))
        ones = np.ones(m)
        obj_class = np.full(m, CLASS_POINT, np.int8)
        for k, cls in _KIND_CLASS.items():
            obj_class[sel["kind"] == k] = cls
        orient = np.degrees(_wrap(sel["heading"]))
        ln = np.maximum(sel["len"] + rng.normal(0, 0.3, m), 0.2)
        wd = np.maximum(sel["wid"] + rng.normal(0, 0.15, m), 0.2)
        point = obj_class == CLASS_POINT
        ln[point], wd[point], orient[point] = 0.2, 0.2, 0.0
        rep = RadarReports(
            cycle=sel["cyc"],
            obj_id=obj_id.astype(np.int16),
            dist_long_m=sel["dl"],
            dist_lat_m=sel["dt"],
            vrel_long_mps=vrl,
            vrel_lat_mps=vrt,
            arel_long_mps2=rng.normal(0, 0.1, m),
            arel_lat_mps2=rng.normal(0, 0.05, m),
            dyn_prop=dyn,
            rcs_dbsm=rcs,
            prob_exist=pe,
            meas_state=meas_state,
            dist_long_rms=rms_r,
            dist_lat_rms=rms_lat,
            vrel_long_rms=_rms_code(P.vrel_long_sigma_mps * ones),
            vrel_lat_rms=_rms_code(P.vrel_lat_sigma_mps * ones),
            arel_long_rms=_rms_code(0.5 * ones),
            arel_lat_rms=_rms_code(0.3 * ones),
            orientation_rms=np.where(point, 31, 18).astype(np.int8),
            obj_class=obj_class,
            orientation_deg=orient,
            length_m=ln,
            width_m=wd,
            truth=sel["truth"],
            true_x_m=sel["tx"],
            true_y_m=sel["ty"],
        )
        # Cycle order, nearest first within a cycle (the sensor's sort by range).
        o2 = np.lexsort((r_sel, rep.cycle))
        rep = rep.take(o2)
        n_obj = np.bincount(rep.cycle, minlength=t.size).astype(np.int32)
        ids = np.array([s.id for s in self.sensors], np.int16)
        cycles = RadarCycles(t, ids[si], mcount.astype(np.int64), n_obj)
        return cycles, rep


def _rms_code(sigma: np.ndarray) -> np.ndarray:
    """The ARS 5-bit rms code: steps of about x1.29 from 0.005 (code 0) to 10 (code 30)."""
    c = np.ceil(np.log(np.maximum(sigma, 0.005) / 0.005) / np.log(1.2885))
    return np.clip(c, 0, 30).astype(np.int8)


def _allocate_ids(run_sensor: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Track ids 0..255: the lowest id free when a track starts (per sensor), so that no two
    live tracks of a sensor share one. Interval colouring by a heap; runs over ~1e5 tracks."""
    out = np.zeros(run_sensor.size, np.int64)
    for s in np.unique(run_sensor):
        idx = np.flatnonzero(run_sensor == s)
        idx = idx[np.argsort(first[idx], kind="stable")]
        free = list(range(256))
        busy: list[tuple[int, int]] = []  # (last cycle, id)
        fl, ll = first[idx].tolist(), last[idx].tolist()
        for j, f0, l0 in zip(idx.tolist(), fl, ll, strict=True):
            while busy and busy[0][0] < f0:
                heapq.heappush(free, heapq.heappop(busy)[1])
            if not free:  # more than 256 live tracks: the oldest id is reused
                heapq.heappush(free, heapq.heappop(busy)[1])
            i = heapq.heappop(free)
            out[j] = i
            heapq.heappush(busy, (l0, i))
    return out


def stalls_passed(scene, t_step_s: float = 0.1) -> list[str]:
    """Stalls that passed through a sensor's field of view on the true trajectory: the
    stall's centre or a point of its outline (sampled every 0.5 m) inside the wedge."""
    traj = scene.trajectory
    t = np.arange(traj.t_start, traj.t_end, t_step_s)
    x, y, h, _, _ = traj.at(t)
    polys = np.array([s.polygon_m for s in scene.stalls])  # (n, 4, 2)
    if polys.size == 0:
        return []
    pts = []
    for k in range(4):
        a, b = polys[:, k], polys[:, (k + 1) % 4]
        n = max(2, int(np.ceil(np.max(np.linalg.norm(b - a, axis=1)) / 0.5)))
        f = np.linspace(0, 1, n, endpoint=False)
        pts.append(a[:, None, :] + f[None, :, None] * (b - a)[:, None, :])
    pts.append(polys.mean(1)[:, None, :])
    pts = np.concatenate(pts, 1)  # (n_stalls, m, 2)
    centers = polys.mean(1)
    radius = np.max(np.linalg.norm(polys - centers[:, None, :], axis=2), 1)
    seen = np.zeros(len(scene.stalls), bool)
    for s in scene.vehicle.sensors:
        c, sn = np.cos(h), np.sin(h)
        sx = x + c * s.x_m - sn * s.y_m
        sy = y + sn * s.x_m + c * s.y_m
        syaw = h + np.radians(s.yaw_deg)
        half = np.radians(s.fov_deg) / 2
        d = np.hypot(centers[None, :, 0] - sx[:, None], centers[None, :, 1] - sy[:, None])
        ti, ki = np.nonzero(d < s.range_m + radius[None, :])
        keep = ~seen[ki]
        ti, ki = ti[keep], ki[keep]
        if ti.size == 0:
            continue
        dx = pts[ki, :, 0] - sx[ti, None]
        dy = pts[ki, :, 1] - sy[ti, None]
        r = np.hypot(dx, dy)
        a = np.abs(_wrap(np.arctan2(dy, dx) - syaw[ti, None]))
        inside = ((r <= s.range_m) & (a <= half)).any(1)
        seen[np.unique(ki[inside])] = True
    return [st.id for st, ok in zip(scene.stalls, seen, strict=True) if ok]
