"""Step c: mean-shift per side of the path, and the size below which a cluster is clutter.

How many points does one parked car give in a pass? A sensor on that side reports the car
(about one object per car per cycle, at its nearest face) for as long as the car is in its
wedge: at a distance d from the sensor the wedge is ``2 d tan(fov / 2)`` wide along the row
(capped by the range), so the car, with its face of length F along the row, is in view
over ``wedge + F`` metres of the probe's travel, that is ``(wedge + F) / v`` seconds at the
probe's speed v, and yields ``f (wedge + F) / v`` points at the sensor's cycle rate f. At
14 Hz, 3 m/s, d = 2.5 m and an 80 degree wedge that is ~30 points per sensor. A pole or a
sign is seen about as long but is one of many small things; a ghost is seen for a few
cycles. The threshold is a fraction of the expected count (a car half hidden, or seen by
one sensor only, still clears it), never below a floor. It scales with the segment:
slower passes and faster radars give more points per car, and the threshold follows.
"""

from __future__ import annotations

import numpy as np

from agent.car.detect.grouped import groups, percentiles
from agent.car.detect.meanshift import mean_shift
from agent.car.detect.params import ClusterParams
from agent.car.points import Poses, ProjectedPoints
from agent.model.native import cKDTree  # scipy.spatial.cKDTree, without scipy.spatial's __init__
from agent.model.vehicle import VehicleConfig


def sensors_facing(vehicle: VehicleConfig, side: int) -> list:
    """Sensors whose wedge reaches to ``side`` (+1 left, -1 right) of the car."""
    out = []
    for s in vehicle.sensors:
        half = np.radians(s.fov_deg) / 2
        yaw = np.radians(s.yaw_deg)
        # the wedge's lateral reach: does some direction in it point to that side?
        angles = yaw + np.linspace(-half, half, 9)
        if np.any(np.sin(angles) * side > 0.2):
            out.append(s)
    return out


def expected_points_per_car(
    points: ProjectedPoints,
    poses: Poses,
    vehicle: VehicleConfig,
    side: int,
    face_m: float,
    distance_m: float,
) -> float:
    """Points one parked car should yield on ``side`` during this segment (see above)."""
    duration = float(poses.t[-1] - poses.t[0]) if len(poses) >= 2 else 0.0
    if duration <= 0:
        return 0.0
    # The distance driven from the receiver's Doppler speed: summed from fix to fix, the
    # fixes' white noise (0.25 m at 10 Hz) adds 60 % to it at 4 m/s, more when slower.
    speed = np.asarray(poses.speed_mps, float)
    if np.isfinite(speed).all():
        path = float(np.sum(0.5 * (speed[1:] + speed[:-1]) * np.diff(poses.t)))
    else:
        path = float(np.sum(np.hypot(np.diff(poses.x_m), np.diff(poses.y_m))))
    v = max(path / duration, 0.5)  # a probe creeping at walking pace still moves
    total = 0.0
    for s in sensors_facing(vehicle, side):
        mine = points.sensor == s.id
        if not mine.any():
            continue  # a silent sensor contributes nothing
        rate = np.unique(points.t[mine]).size / duration  # its cycles per second
        d = max(distance_m - abs(s.y_m), 0.5)
        wedge = min(2 * d * np.tan(np.radians(min(s.fov_deg, 170.0)) / 2), 2 * s.range_m)
        total += rate * (wedge + face_m) / v
    return total


def split_at_voids(labels: np.ndarray, along: np.ndarray, min_void_m: float) -> np.ndarray:
    """Splits each cluster where its points leave a stretch of at least ``min_void_m``
    along the row with no return at all.

    A 2 m flat kernel swallows the 0.8 m of free kerb between two perpendicular cars, or a
    bollard in front of an empty stall together with the car beside it. Inside one car the
    returns follow each other far more closely than that (the caller sets the void from
    the expected spacing of a car's returns), so such a void is free space, and the SVM
    between the two parts measures it."""
    out = labels.copy()
    nxt = int(labels.max()) + 1 if labels.size else 0
    members = groups(labels, nxt) if labels.size and labels.min() >= 0 else None
    for k in np.unique(labels):
        idx = members[k] if members is not None else np.flatnonzero(labels == k)
        order = idx[np.argsort(along[idx])]
        cut = np.flatnonzero(np.diff(along[order]) >= min_void_m)
        for part in np.split(order, cut + 1)[1:]:
            out[part] = nxt
            nxt += 1
    return out


def occupied_cells(xy: np.ndarray, side_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The square cells of side ``side_m`` from the cloud's corner (small coordinates: exact
    cell arithmetic) that hold points of ``xy`` (n >= 1, 2): each point's cell (0 .. k - 1,
    the cells in order) and each cell's count."""
    cell = np.floor((xy - xy.min(axis=0)) / side_m).astype(np.int64)
    key = cell[:, 0] * (int(cell[:, 1].max()) + 1) + cell[:, 1]
    _, inv, count = np.unique(key, return_inverse=True, return_counts=True)
    return inv, count


def cell_seeds(xy: np.ndarray, cell_m: float) -> np.ndarray:
    """Mean-shift's seeds: the mean of the points in each occupied square cell of side
    ``cell_m`` (k, 2), in the cells' order.

    A slow pass along a dense row puts hundreds of returns on one car, and seeded at every
    one of them mean-shift climbs from each: within a few iterations they all see the same
    points and merge, but the first iterations cost one disc a point. Seeds a fraction of
    the bandwidth apart climb to the same modes (their discs overlap by most of their
    area), and a cell's mean lies among its points, so a small object gets its own seed."""
    if xy.shape[0] == 0:
        return np.empty((0, 2))
    inv, count = occupied_cells(xy, cell_m)
    x = np.bincount(inv, weights=xy[:, 0]) / count
    y = np.bincount(inv, weights=xy[:, 1]) / count
    return np.column_stack([x, y])


def cluster_side(
    xy: np.ndarray,
    bandwidth: float,
    min_points: int,
    along: np.ndarray | None = None,
    min_extent_m: float = 0.0,
    min_void_m: float = 0.0,
    noise_sd_m: float = 0.0,
    min_face_m: float = 0.0,
    seed_cell_m: float = 0.0,
    mean_shift=mean_shift,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Mean-shift of one side's points, clusters split at voids along the row.

    Returns (labels with -1 for points of dropped clusters, centres (k, 2), point counts
    (k,), number of clusters dropped as clutter). A cluster is kept with at least
    ``min_points`` points spread over at least ``min_extent_m`` of ``along`` (the points'
    coordinate along the row; 5th to 95th percentile).

    Before the split, a mean-shift cluster whose own spread along the row is that of a
    face shorter than ``min_face_m`` is dropped whole: a pole, a sign or the end of a kerb
    is one spot in space, and its returns spread along the row only by the position noise
    (``noise_sd_m``: the GPS's fix-to-fix jitter and the radar's own error, ~0.3 m
    together), which smears a spot over a metre; a car's returns spread over its face on
    top of that. The face is that of a uniform one with the cluster's noise-free spread
    (its 10-90 percentile spread as a standard deviation, so that a few stray points do
    not widen it). The pieces a split leaves are parts of one object, each judged by the
    plain extent only. Centres are the mean of each kept cluster's points. Mean-shift is
    seeded at the cells of ``seed_cell_m`` (``cell_seeds``), or at every point where that
    is 0. ``mean_shift``: the flat-kernel mean-shift to run, (xy, bandwidth, seeds) ->
    (labels, centres)."""
    if xy.shape[0] == 0:
        return np.empty(0, int), np.empty((0, 2)), np.empty(0, int), 0
    origin = xy.mean(axis=0)
    local = xy - origin
    seeds = cell_seeds(local, seed_cell_m) if seed_cell_m > 0 else None
    labels, _ = mean_shift(local, bandwidth, seeds)
    spot = np.zeros(labels.size, dtype=bool)
    if along is not None and min_face_m > 0:
        members = groups(labels, int(labels.max()) + 1)
        spread = percentiles(along, members, [10, 90])
        for idx, (p10, p90) in zip(members, spread, strict=True):
            if idx.size == 0:
                continue
            sd = (p90 - p10) / 2.563
            own = np.sqrt(max(sd * sd - noise_sd_m * noise_sd_m, 0.0))
            spot[idx] = own * np.sqrt(12.0) < min_face_m
    if along is not None and min_void_m > 0:
        labels = split_at_voids(labels, along, min_void_m)
    counts = np.bincount(labels)
    ok = counts >= min_points
    ok[np.unique(labels[spot])] = False
    if along is not None and min_extent_m > 0:
        cand = np.flatnonzero(ok)
        members = groups(labels, counts.size)
        ext = percentiles(along, [members[k] for k in cand], [95, 5])
        ok[cand] = ext[:, 0] - ext[:, 1] >= min_extent_m
    big = np.flatnonzero(ok)
    remap = np.full(counts.size, -1)
    remap[big] = np.arange(big.size)
    out = remap[labels]
    kept = groups(out, big.size)
    centres = np.array([xy[m].mean(axis=0) for m in kept]).reshape(-1, 2)
    return out, centres, counts[big], int(np.count_nonzero(counts) - big.size)


def position_noise_sd(poses: Poses, frame_left_m: np.ndarray, radar_sd_m: float = 0.15) -> float:
    """The position noise of a point's returns (m): the GPS fixes' jitter about the
    smoothed path (``frame_left_m``: the poses' offsets from it, a robust spread) and the
    radar's own error, added in quadrature."""
    if frame_left_m.size < 5:
        return radar_sd_m
    mad = float(np.median(np.abs(frame_left_m - np.median(frame_left_m))))
    return float(np.hypot(1.4826 * mad, radar_sd_m))


def void_length(expected: float, face_m: float, params: ClusterParams) -> float:
    """The shortest empty stretch that splits a cluster: several times the mean spacing
    of one car's returns along its face, never below ``params.min_void_m``."""
    spacing = face_m / max(expected, 1.0)
    return max(params.min_void_m, params.void_spacings * spacing)


def persistent(xy: np.ndarray, expected: float, face_m: float, params: ClusterParams) -> np.ndarray:
    """Points with enough neighbours to be a persistent reflector (see ClusterParams).

    A car's ``expected`` points spread over its face (face_m along the row) and ~0.6 m
    across it (radar noise and the reference point's wander), so one of them has about
    ``expected * pi r^2 / (0.6 face_m)`` others within r."""
    if xy.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    r = params.persistence_radius_m
    around = expected * np.pi * r * r / (0.6 * max(face_m, 0.5))
    k = max(params.persistence_min_neighbours, int(np.ceil(params.persistence_fraction * around)))
    # Only "at least k others within r" is asked, and on a dense row almost every point has
    # far more. Two points in one square cell of side r / sqrt(2) are within r of each
    # other (the margin covers rounding), so a point whose cell holds k others or more
    # passes without a search; only the rest (~15 % on a slow pass) are counted by the tree,
    # which is what the test costs (a ball query a point, ~2 us).
    inv, cnt = occupied_cells(xy, r / np.sqrt(2.0) * (1.0 - 1e-6))
    ok = cnt[inv] >= k + 1  # the cell's count includes the point itself
    rest = np.flatnonzero(~ok)
    if rest.size:
        n = cKDTree(xy).query_ball_point(xy[rest], r, return_length=True) - 1
        ok[rest] = n >= k
    return ok


def min_cluster_points(expected: float, params: ClusterParams) -> int:
    return max(params.min_cluster_points, int(np.ceil(params.min_cluster_fraction * expected)))
