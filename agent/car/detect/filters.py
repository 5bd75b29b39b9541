"""Step a: drop what is not a parked car before clustering.

Each point is removed under the first reason that applies, and the counts go to the
segment's diagnostics, so a trip whose points all vanish says why.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent.car.detect.params import FilterParams
from agent.car.points import Poses, ProjectedPoints
from agent.car.radar.detections import DYNPROP_CROSSING_MOVING, DYNPROP_MOVING, DYNPROP_ONCOMING
from agent.model.native import cKDTree  # scipy.spatial.cKDTree, without scipy.spatial's __init__
from agent.model.stallmap import StallMapUtm

# DynProp values that mean the object moves over the ground.
_MOVING = (DYNPROP_MOVING, DYNPROP_ONCOMING, DYNPROP_CROSSING_MOVING)


@dataclass
class FilterResult:
    keep: np.ndarray  # bool (n,)
    removed: dict[str, int] = field(default_factory=dict)


def yaw_rate_at(poses: Poses, t: np.ndarray) -> np.ndarray:
    """|d heading / dt| (rad/s) of the probe at times ``t`` (headings are unwrapped)."""
    if len(poses) < 2:
        return np.zeros_like(np.asarray(t, float))
    dt = np.diff(poses.t)
    rate = np.diff(poses.heading_rad) / np.where(dt > 0, dt, np.inf)
    mid = poses.t[:-1] + dt / 2
    return np.abs(np.interp(t, mid, rate))


def distance_to_stalls(xy: np.ndarray, stalls: StallMapUtm, reach_m: float) -> np.ndarray:
    """Distance (m) from each point to the nearest stall's rectangle, capped at ``reach_m``
    (points farther from every stall get ``inf``)."""
    m = xy.shape[0]
    out = np.full(m, np.inf)
    if m == 0 or len(stalls) == 0:
        return out
    half_diag = 0.5 * np.hypot(stalls.length_m, stalls.width_m)
    # The (point, stall) pairs whose centres lie within the largest stall's reach, as
    # arrays straight from the trees (a list per stall or point costs more than the
    # arithmetic). A pair farther than its own stall's half-diagonal + reach_m is more than
    # reach_m from that rectangle and ends as inf below, as if it had not been tried.
    radius = float(half_diag.max()) + reach_m
    pairs = cKDTree(xy).sparse_distance_matrix(
        cKDTree(stalls.centers_m), radius, output_type="ndarray"
    )
    if pairs.size == 0:
        return out
    idx, k = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    d = xy[idx] - stalls.centers_m[k]
    a = stalls.axis_long[k]
    u = np.abs(d[:, 0] * a[:, 0] + d[:, 1] * a[:, 1]) - stalls.length_m[k] / 2
    v = np.abs(d[:, 1] * a[:, 0] - d[:, 0] * a[:, 1]) - stalls.width_m[k] / 2
    np.minimum.at(out, idx, np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0)))
    out[out > reach_m] = np.inf
    return out


def near_a_stall(xy: np.ndarray, stalls: StallMapUtm, reach_m: float) -> np.ndarray:
    """Whether each point lies within ``reach_m`` of some stall's rectangle: the same
    answer as ``np.isfinite(distance_to_stalls(...))``, for a fraction of the work.

    A stall's rectangle holds the disc of its half width (or half length, the smaller)
    around its centre, so a point within that plus ``reach_m`` of a centre is near without
    more arithmetic (a margin keeps this on the safe side of rounding). On a lot that is
    most points, the cars in the stalls; only the rest get the rectangle test."""
    m = xy.shape[0]
    if m == 0 or len(stalls) == 0:
        return np.zeros(m, dtype=bool)
    inner = 0.5 * np.minimum(stalls.length_m, stalls.width_m) + reach_m
    dist, j = cKDTree(stalls.centers_m).query(xy, k=1)
    near = dist <= inner[j] * (1.0 - 1e-9)
    rest = np.flatnonzero(~near)
    if rest.size:
        near[rest] = np.isfinite(distance_to_stalls(xy[rest], stalls, reach_m))
    return near


def near_face(s: np.ndarray, absl: np.ndarray, window_m: float = 20.0) -> np.ndarray:
    """The lateral distance of a row's nearest face along the path: the 10th percentile of
    |l| in windows of ``window_m`` (the whole side's where a window has few points),
    evaluated at every point. The nearest face, not the median: a row is seen from the
    aisle, and what lies deeper is the same cars' flanks or whatever stands behind."""
    if s.size == 0:
        return np.empty(0)
    glob = float(np.percentile(absl, 10))
    b = np.floor((s - s.min()) / window_m).astype(int)
    nb = int(b.max()) + 1
    q = np.full(nb, glob)
    order = np.argsort(b, kind="stable")
    starts = np.searchsorted(b[order], np.arange(nb + 1))
    for k in range(nb):
        sel = order[starts[k] : starts[k + 1]]
        if sel.size >= 20:
            q[k] = np.percentile(absl[sel], 10)
    centres = s.min() + (np.arange(nb) + 0.5) * window_m
    return np.interp(s, centres, q)


def point_filters(
    points: ProjectedPoints, left: np.ndarray, poses: Poses, params: FilterParams
) -> FilterResult:
    """The tests that look at each point alone (its motion, the radar's confidence, the
    probe's turning, its distance from the path): the same whatever the map says, so a
    detection that runs the row filter twice (before and after the rows' first lateral
    move) runs these once."""
    n = len(points)
    keep = np.ones(n, dtype=bool)
    removed: dict[str, int] = {}

    def drop(reason: str, mask: np.ndarray) -> None:
        hit = keep & mask
        removed[reason] = int(hit.sum())
        keep[hit] = False

    # Moving objects. DynProp is the radar's own judgement, but it can be wrong (ego
    # motion compensation off while the probe turns, a slow car called stationary), so the
    # measured ground speed is a second, independent test.
    drop("moving (DynProp)", np.isin(points.dyn_prop, _MOVING))
    gs = points.ground_speed_mps
    drop("moving (ground speed)", np.isfinite(gs) & (gs > params.max_ground_speed_mps))
    pe = points.prob_exist
    drop("low ProbOfExist", np.isfinite(pe) & (pe < params.min_prob_exist))
    if len(poses) >= 2:
        yaw = yaw_rate_at(poses, points.t)
        drop("probe turning hard", yaw > np.radians(params.max_yaw_rate_dps))
        if params.min_probe_speed_mps > 0:
            v = np.interp(points.t, poses.t, poses.speed_mps)
            drop("probe standing", v < params.min_probe_speed_mps)
    absl = np.abs(left)
    drop("next to the path", absl < params.min_lateral_m)
    drop("beyond radar range", absl > params.max_lateral_m)
    return FilterResult(keep, removed)


def row_filter(
    base: FilterResult,
    points: ProjectedPoints,
    s: np.ndarray,
    left: np.ndarray,
    stalls: StallMapUtm | None,
    side_kind: dict[int, str],
    params: FilterParams,
) -> FilterResult:
    """``base`` (point_filters' result) and the points off the rows: far from every stall
    with a map, behind the row's nearest face without one (``side_kind``: the parking kind
    per side, +1 left, -1 right). ``base`` is not changed."""
    keep = base.keep.copy()
    removed = dict(base.removed)
    n = len(points)
    absl = np.abs(left)
    if stalls is not None and len(stalls):
        near = near_a_stall(np.column_stack([points.x_m, points.y_m]), stalls, params.map_margin_m)
        mask, reason = ~near, "far from every stall"
    else:
        mask = np.zeros(n, dtype=bool)
        for side in (1, -1):
            sel = np.flatnonzero(keep & (np.sign(left) == side))
            if sel.size < 10:
                continue
            face = near_face(s[sel], absl[sel])
            depth = params.row_depth(side_kind[side])
            mask[sel] = absl[sel] > face + depth
        reason = "behind the row"
    hit = keep & mask
    removed[reason] = int(hit.sum())
    keep[hit] = False
    return FilterResult(keep, removed)
