"""Free-space evidence along the radar's rays: what each stall's returns, and the returns
seen through it, say about whether a car stands in it.

A return says two things: something reflects here, and nothing reflected between the
sensor and here. A parked car's face (its bumper, or a parallel car's flank) stands
somewhere between a little over the stall's front line and as deep as the shortest car
pulled up to the head reaches (the face zone); a ray that crossed the deepest such line in
the middle of the stall and ended well behind it (on the rear of a car in the row behind,
a hedge, a wall) shows that no car stands there. A ray that ended in the face zone is what
a parked car's face gives. Mean-shift alone cannot tell the two apart: the returns of
whatever stands behind an empty stall cluster like a car, and a cluster centre lands in
the stall.

The object lists of these radars give one point per tracked object, not every ray, so
absence says little per cycle: the evidence is counted over the rays that reached the
stall, and stalls that no ray reached keep the clusters' and gaps' judgement.

Pure: arrays in, counts out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.car.detect import raykernels
from agent.car.detect.stallframe import StallFrames
from agent.model.native import cKDTree  # scipy.spatial.cKDTree, without scipy.spatial's __init__

# Where a parked car's aisle-facing face can stand, in the stall's own frame (u across a
# car's axis, from the stall's middle; v along it, inward from the front line): from a
# little over the front line (a long car, a tail left in the aisle) to as deep as the
# shortest car pulled up to the head reaches, whatever the stall's length (a long angled
# stall leaves metres of it empty in front of a car pulled in). A ray that crossed that
# depth in the middle of the stall and ended well behind it met no car's face. Two
# layouts: "end-on" (perpendicular and angled: a car's end faces the aisle) and
# "side-on" (parallel: its flank faces the street).


@dataclass(frozen=True)
class StallBands:
    """One layout's bands: the face zone (hits), the pass band behind it, the inside."""

    # the face zone: across, at most face_half_u_m and face_edge_m short of the stall's
    # sides (a neighbour's flank spills over the line); along, from face_v0_m (over the
    # front line) to the deepest face: the stall's depth less the shortest car's extent
    # along the axis plus how far one is pulled past the head, and never less than
    # min_face_depth_m
    face_half_u_m: float
    face_edge_m: float
    face_v0_m: float
    car_min_extent_m: float
    past_head_m: float
    min_face_depth_m: float
    # a pass: a ray across the middle (|u| <= pass_half_u_m) of the deepest face's line
    # that ends more than pass_band_m behind it
    pass_half_u_m: float
    pass_band_m: float
    # half a typical car's width across its axis: how far its bumper's corners reach
    car_half_width_m: float
    # the inside of the stall (where a car in it gives its returns) ends this far short of
    # its back: the next row's cars and overhangs stand there
    inner_back_m: float


# End-on: cars 1.6-2.0 m wide within ~0.35 m of the stall's middle, 3.6-5.3 m long, their
# aisle end from 1.2 m over the front line to the shortest pulled 0.5 m past the head.
END_ON = StallBands(
    face_half_u_m=1.0,
    face_edge_m=0.3,
    face_v0_m=-1.2,
    car_min_extent_m=3.6,
    past_head_m=0.5,
    min_face_depth_m=1.0,
    pass_half_u_m=0.5,
    pass_band_m=0.5,
    car_half_width_m=0.9,
    inner_back_m=1.5,
)
# Side-on: cars 3.6-5.3 m long within a 6-7 m stall, their middle within ~0.8 m of the
# stall's; the street-side flank from 0.6 m over the line to the narrowest car (1.6 m)
# 0.3 m over the kerb.
SIDE_ON = StallBands(
    face_half_u_m=2.0,
    face_edge_m=0.8,
    face_v0_m=-0.6,
    car_min_extent_m=1.6,
    past_head_m=0.3,
    min_face_depth_m=0.7,
    pass_half_u_m=1.0,
    pass_band_m=0.5,
    car_half_width_m=0.9,
    # behind a parallel stall stand the kerb, a pole, a hedge: past its back line
    inner_back_m=0.2,
)


# The inside of a stall, where a car in it gives its returns, stops short of its sides by
# this: a neighbour's flank stands a few decimetres past the line.
INNER_EDGE_M = 0.1

# The rays' classes of half length (m) for the search of the stalls they can touch: each
# class is searched as far as its longest ray reaches, doubling as the rays lengthen.
_RAY_CLASS_HALF_M = np.array([1.0, 2.0, 4.0, 8.0, 16.0, 32.0])

# Where the exposure of a stall's face is sampled: a little inside its front line, where a
# parked car's bumper or flank stands.
FACE_SAMPLE_DEPTH_M = 0.5


@dataclass
class StallEvidence:
    """Per stall: hits, passes, spread (see RayCounts) and the sensor cycles its face was
    in view."""

    hits: np.ndarray
    passes: np.ndarray
    spread_m: np.ndarray
    exposure: np.ndarray


@dataclass
class RayCounts:
    """Per stall: rays that ended in its face zone (hits), rays that crossed the deepest
    line a car's face can stand on and ended well behind it (passes), and the spread of the returns
    inside it as the length of a face (m): what a parked car's bumper or flank spans,
    where a pole or a bollard is one spot (see ray_counts)."""

    hits: np.ndarray  # (n,) float (weighted counts)
    passes: np.ndarray  # (n,) float
    spread_m: np.ndarray  # (n,) float


def sensor_origins(
    x_m: np.ndarray,
    y_m: np.ndarray,
    fwd_m: np.ndarray,
    left_m: np.ndarray,
    mount_x_m: np.ndarray,
    mount_y_m: np.ndarray,
    heading_rad: np.ndarray,
) -> np.ndarray:
    """Where each detection's sensor stood (n, 2): the detection less its offset from the
    sensor, turned by the heading it was placed with. Any shift applied to the points since
    (the track's smoothing, the registration) moves the origins with them."""
    dx = mount_x_m - fwd_m
    dy = mount_y_m - left_m
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    return np.column_stack([x_m + c * dx - s * dy, y_m + s * dx + c * dy])


def ray_counts(
    stalls: StallFrames,
    origins: np.ndarray,
    points: np.ndarray,
    weights: np.ndarray | None = None,
    noise_sd_m: float = 0.0,
    compiled: bool = True,
) -> RayCounts:
    """Hits, passes and spread per stall of ``stalls`` (agent.car.detect.stallframe);
    ``origins`` and ``points``: each ray's sensor position and return (m, 2);
    ``noise_sd_m``: the returns' position noise (taken out of the spread). ``compiled``
    False: the numpy twins of the compiled kernels (agent.car.detect.raykernels), the
    same answer."""
    n = len(stalls.mid)
    hits = np.zeros(n)
    passes = np.zeros(n)
    m = len(points)
    if n == 0 or m == 0:
        return RayCounts(hits, passes, np.zeros(n))
    w = np.ones(m) if weights is None else np.asarray(weights, float)
    bu, bv0, bv1, fu, fv0, fv1, ib = _bands(stalls)
    i, k = _pairs_near(stalls, origins, points, compiled)
    # The inside of the stall (for the spread): across, short of its sides; along, from the
    # face zone's start to short of its back.
    in_u = 0.5 * stalls.width_m - INNER_EDGE_M
    in_v1 = stalls.depth_m - ib
    per_pair = _pair_evidence_c if raykernels.LIB is not None and compiled else _pair_evidence
    hits, passes, k_in, u_in, v_in = per_pair(
        stalls, origins, points, w, i, k, (bu, bv0, bv1, fu, fv0, fv1, in_u, in_v1)
    )
    spread = _spread(k_in, u_in, v_in, n, noise_sd_m, compiled)
    return RayCounts(hits, passes, spread)


def _pair_evidence(stalls: StallFrames, origins, points, w, i, k, bands) -> tuple:
    """Per (ray i, stall k) pair: (hits, passes) per stall, and the stall and (u, v) of
    each ray that ended inside its stall. The compiled kernel's numpy twin."""
    n = len(stalls.mid)
    hits = np.zeros(n)
    passes = np.zeros(n)
    bu, bv0, bv1, fu, fv0, fv1, in_u, in_v1 = (b[k] for b in bands)
    # both ends of each ray in the stall's frame: u across a car's axis, v along it
    across = stalls.across
    dp = points[i] - stalls.mid[k]
    do = origins[i] - stalls.mid[k]
    u_p = np.einsum("ij,ij->i", dp, across[k])
    v_p = np.einsum("ij,ij->i", dp, stalls.inward[k])
    u_o = np.einsum("ij,ij->i", do, across[k])
    v_o = np.einsum("ij,ij->i", do, stalls.inward[k])
    hit = (np.abs(u_p) <= fu) & (v_p >= fv0) & (v_p <= fv1)
    # Liang-Barsky: the part [t0, t1] of the ray o + t (p - o), 0 <= t <= 1, inside the
    # pass band; the ray passed through it when that part is not empty and ends before
    # the return.
    du, dv = u_p - u_o, v_p - v_o
    t0 = np.zeros(i.size)
    t1 = np.ones(i.size)
    for d, lo, hi, o in ((du, -bu, bu, u_o), (dv, bv0, bv1, v_o)):
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (lo - o) / d
            tb = (hi - o) / d
        flat = d == 0.0
        outside = flat & ((o < lo) | (o > hi))
        t0 = np.maximum(t0, np.where(flat, -np.inf, np.minimum(ta, tb)))
        t1 = np.minimum(t1, np.where(outside, -np.inf, np.where(flat, np.inf, np.maximum(ta, tb))))
    # Only a return behind the band counts: one beside it, just past its corner, is as
    # often the face of the car in this stall, placed with noise.
    crossed = (t0 < t1) & (t1 < 1.0) & ~hit & (v_p > bv1)
    np.add.at(hits, k[hit], w[i[hit]])
    np.add.at(passes, k[crossed], w[i[crossed]])
    # The returns a car in the stall would give - its face, its flank - lie inside the
    # stall short of its back (where the next row's cars stand): their spread along the
    # direction they spread most, less the position noise, as a uniform face's length.
    inner = (np.abs(u_p) <= in_u) & (v_p >= fv0) & (v_p <= in_v1)
    return hits, passes, k[inner], u_p[inner], v_p[inner]


def _pair_evidence_c(stalls: StallFrames, origins, points, w, i, k, bands) -> tuple:
    """_pair_evidence by the compiled kernel (agent/car/detect/_rays.c)."""
    n = len(stalls.mid)
    hits = np.zeros(n)
    passes = np.zeros(n)
    npairs = i.size
    k_in = np.empty(npairs, np.int64)
    u_in = np.empty(npairs)
    v_in = np.empty(npairs)
    f64 = [np.ascontiguousarray(a, np.float64) for a in (origins, points, w, stalls.mid)]
    f64 += [np.ascontiguousarray(a, np.float64) for a in (stalls.inward, *bands)]
    ik = [np.ascontiguousarray(a, np.int64) for a in (i, k)]
    got = raykernels.LIB.parkagent_ray_pairs(
        npairs,
        *(a.ctypes.data for a in ik),
        *(a.ctypes.data for a in f64),
        hits.ctypes.data,
        passes.ctypes.data,
        k_in.ctypes.data,
        u_in.ctypes.data,
        v_in.ctypes.data,
    )
    return hits, passes, k_in[:got], u_in[:got], v_in[:got]


def _pairs_near(
    stalls: StallFrames, origins, points, compiled: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """(ray, stall) pairs whose ray's midpoint lies within half its length plus the
    stall's half diagonal of the stall's centre: every pair that can touch (in no
    particular order). The numpy way searches the rays in classes of length (one long ray
    would otherwise widen every short ray's search); each pair's distance is the trees'
    own, so the pairs are the same."""
    centre = stalls.mid + stalls.inward * (0.5 * stalls.depth_m)[:, None]
    half_diag = 0.5 * np.hypot(stalls.width_m, stalls.depth_m)
    mid_r = 0.5 * (origins + points)
    half_len = 0.5 * np.hypot(*(points - origins).T)
    if raykernels.LIB is not None and compiled:
        return _pairs_near_c(mid_r, half_len, centre, half_diag)
    cls = np.searchsorted(_RAY_CLASS_HALF_M, half_len)
    tree = cKDTree(centre)
    out_i, out_k = [], []
    for c in np.unique(cls):
        rays = np.flatnonzero(cls == c)
        radius = float(half_len[rays].max() + half_diag.max())
        pairs = cKDTree(mid_r[rays]).sparse_distance_matrix(tree, radius, output_type="ndarray")
        if pairs.size == 0:
            continue
        i, k = rays[pairs["i"].astype(np.int64)], pairs["j"].astype(np.int64)
        near = pairs["v"] <= half_len[i] + half_diag[k]
        out_i.append(i[near])
        out_k.append(k[near])
    if not out_i:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_i), np.concatenate(out_k)


def _pairs_near_c(mid_r, half_len, centre, half_diag) -> tuple[np.ndarray, np.ndarray]:
    """_pairs_near by the compiled kernel (agent/car/detect/_rays.c)."""
    mid_r, half_len, centre, half_diag = (
        np.ascontiguousarray(a, np.float64) for a in (mid_r, half_len, centre, half_diag)
    )
    reach = float(half_len.max() + half_diag.max())
    cap = 8 * half_len.size
    while True:
        out_i, out_k = np.empty(cap, np.int64), np.empty(cap, np.int64)
        got = raykernels.LIB.parkagent_pairs_near(
            half_len.size,
            mid_r.ctypes.data,
            half_len.ctypes.data,
            half_diag.size,
            centre.ctypes.data,
            half_diag.ctypes.data,
            reach,
            cap,
            out_i.ctypes.data,
            out_k.ctypes.data,
        )
        if got < 0:
            raise MemoryError("parkagent_pairs_near")
        if got <= cap:
            return out_i[:got], out_k[:got]
        cap = got


def _spread(k, u, v, n: int, noise_sd_m: float, compiled: bool = True) -> np.ndarray:
    """Per group k: the spread of its (u, v) along u or v, whichever is wider, as the length
    of a uniform face: the 10-90 percentile spread as a standard deviation (so that a few
    stray returns do not widen it, as in agent.car.detect.clustering), the noise taken out,
    times sqrt(12). Groups of fewer than three returns have none."""
    counts = np.bincount(k, minlength=n)
    best = np.zeros(n)
    cum = np.concatenate([[0], np.cumsum(counts)])
    start = cum[:-1]
    top = np.maximum(counts - 1, 0)
    for val in (u, v):
        ordered = _grouped_sorted(k, val, n, cum, compiled)
        lo = (
            ordered[np.minimum(start + (0.1 * top).astype(int), max(k.size - 1, 0))]
            if k.size
            else 0
        )
        hi = (
            ordered[np.minimum(start + (0.9 * top).astype(int), max(k.size - 1, 0))]
            if k.size
            else 0
        )
        best = np.maximum(best, (np.asarray(hi) - np.asarray(lo)) / 2.563)
    own = np.sqrt(np.maximum(best**2 - noise_sd_m**2, 0.0))
    return np.where(counts >= 3, own * np.sqrt(12.0), 0.0)


def _grouped_sorted(k: np.ndarray, val: np.ndarray, n: int, cum: np.ndarray, compiled: bool):
    """``val`` ordered by group ``k`` (0 <= k < n), then by value: val[lexsort((val, k))].
    ``cum``: the groups' cumulative counts, from 0."""
    if raykernels.LIB is None or not compiled or k.size == 0:
        return val[np.lexsort((val, k))]
    out = np.empty(k.size)
    kk = np.ascontiguousarray(k, np.int64)
    vv = np.ascontiguousarray(val, np.float64)
    cc = np.ascontiguousarray(cum, np.int64)
    if raykernels.LIB.parkagent_group_sort(
        k.size, kk.ctypes.data, vv.ctypes.data, n, cc.ctypes.data, out.ctypes.data
    ):
        raise MemoryError("parkagent_group_sort")
    return out


def _bands(stalls: StallFrames) -> tuple[np.ndarray, ...]:
    """Per stall, in its frame: the pass band's half width and depth range, the face
    zone's half width and depth range, and the inside's back margin. An angled stall's
    front runs slanted across a car's axis, so a car's bumper (square to its axis) sits
    deeper or shallower by the slant over its half width: the face zone reaches that much
    further either way, and the pass band starts that much deeper."""
    end_on = stalls.width_m <= stalls.depth_m
    across = stalls.across
    ua = np.einsum("ij,ij->i", stalls.front_a - stalls.mid, across)
    va = np.einsum("ij,ij->i", stalls.front_a - stalls.mid, stalls.inward)
    slope = np.abs(va / np.where(np.abs(ua) > 1e-9, ua, np.inf))

    def band(name: str) -> np.ndarray:
        return np.where(end_on, getattr(END_ON, name), getattr(SIDE_ON, name))

    lean = slope * band("car_half_width_m")
    deepest = np.maximum(
        stalls.depth_m - band("car_min_extent_m") + band("past_head_m"), band("min_face_depth_m")
    )
    fu = np.minimum(band("face_half_u_m"), 0.5 * stalls.width_m - band("face_edge_m"))
    bv0 = deepest + lean
    bv1 = bv0 + band("pass_band_m")
    return band("pass_half_u_m"), bv0, bv1, fu, band("face_v0_m") - lean, bv0, band("inner_back_m")


def face_exposure(
    stalls: StallFrames,
    cycle_t: np.ndarray,
    cycle_sensor: np.ndarray,
    poses_t: np.ndarray,
    poses_x_m: np.ndarray,
    poses_y_m: np.ndarray,
    poses_heading_rad: np.ndarray,
    sensors: list[tuple[int, float, float, float, float, float]],
) -> np.ndarray:
    """Per stall: the sensor cycles in which its face band lay inside that sensor's field
    of view and range (three points across the face, each a third). A parked car there
    would have given returns in about a fixed share of them; an empty stall gives none.

    ``cycle_t``, ``cycle_sensor``: each sensor cycle's time and sensor id; ``sensors``:
    (id, x, y, yaw rad, half fov rad, range m) of each mount."""
    n = len(stalls.mid)
    out = np.zeros(n)
    if n == 0 or cycle_t.size == 0:
        return out
    face = stalls.mid + stalls.inward * FACE_SAMPLE_DEPTH_M
    samples = np.concatenate(
        [
            face + stalls.across * (f * np.minimum(0.5 * stalls.width_m, 1.0))[:, None]
            for f in (-0.6, 0.0, 0.6)
        ]
    )
    px = np.interp(cycle_t, poses_t, poses_x_m)
    py = np.interp(cycle_t, poses_t, poses_y_m)
    ph = np.interp(cycle_t, poses_t, poses_heading_rad)
    tree = cKDTree(samples)
    for sid, mx, my, yaw, half, rng in sensors:
        mine = np.flatnonzero(cycle_sensor == sid)
        if mine.size == 0:
            continue
        c, s = np.cos(ph[mine]), np.sin(ph[mine])
        ox = px[mine] + c * mx - s * my
        oy = py[mine] + s * mx + c * my
        pairs = cKDTree(np.column_stack([ox, oy])).sparse_distance_matrix(
            tree, rng, output_type="ndarray"
        )
        if pairs.size == 0:
            continue
        ci, si = pairs["i"], pairs["j"]
        dx = samples[si, 0] - ox[ci]
        dy = samples[si, 1] - oy[ci]
        az = np.arctan2(dy, dx) - (ph[mine][ci] + yaw)
        az = (az + np.pi) % (2 * np.pi) - np.pi
        ok = np.abs(az) <= half
        np.add.at(out, si[ok] % n, 1.0 / 3.0)
    return out
