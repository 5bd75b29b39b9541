"""What the sensors saw during a segment: which places lay inside some sensor's field of
view and range while the probe passed.

Only observed stalls are reported (docs/formats.md §6 (messages)): a stall no sensor looked
at must not be called free. A stall counts as observed when the front of it that faces the aisle -
where a parked car's bumper or flank sits and where the radar's returns come from - was
inside a sensor's wedge: three points across that front, ``observe_depth_m`` inside the
stall, each seen at some time in the pass. A stall behind another row (a second row of
a double lot, seen past the first) is hidden by the cars in front and is not counted.
"""

from __future__ import annotations

import numpy as np

from agent.car.detect import kernels
from agent.car.detect.grouped import run_positions
from agent.car.detect.pathframe import PathFrame
from agent.car.detect.stallframe import hidden_behind, rectangle_fronts
from agent.car.points import Poses
from agent.model.native import cKDTree  # scipy.spatial.cKDTree, without scipy.spatial's __init__
from agent.model.stallmap import StallMapUtm
from agent.model.vehicle import VehicleConfig

_POSE_STEP_M = 0.25  # sensor wedges are swept at this spacing along the path
_CHUNK = 1 << 18  # (point, pose) pairs per vectorised pass: bounds the temporaries
# Pose strides, coarse to fine, at which seen_mask tries the poses (see there).
_POSE_STRIDES = (64, 16, 4, 1)
_POINT_CHUNK = 1024  # points per pair search in seen_mask


def dense_poses(poses: Poses, step_m: float = _POSE_STEP_M) -> Poses:
    """Poses resampled in time so that consecutive ones are at most ``step_m`` apart (the
    10 Hz fixes are ~1 m apart at 10 m/s, too coarse for the edge of a wedge)."""
    if len(poses) < 2:
        return poses
    d = np.hypot(np.diff(poses.x_m), np.diff(poses.y_m))
    dh = np.abs(np.diff(poses.heading_rad)) * 10.0  # a radian of turn ~ 10 m at range
    k = np.maximum(1, np.ceil(np.maximum(d, dh) / step_m)).astype(int)
    # i + j / k[i] for j < k[i], for every interval i, then the last pose: built in one go
    # (a long pass has thousands of intervals); the same divisions and sums as a per-interval
    # np.arange(k[i]) / k[i] + i, so the same floats.
    i, j = run_positions(k)
    frac = np.concatenate([j / k[i] + i, [len(d)]])
    idx = np.arange(len(poses))
    return Poses(
        t=np.interp(frac, idx, poses.t),
        x_m=np.interp(frac, idx, poses.x_m),
        y_m=np.interp(frac, idx, poses.y_m),
        heading_rad=np.interp(frac, idx, poses.heading_rad),
        speed_mps=np.interp(frac, idx, poses.speed_mps),
    )


def seen_mask(xy: np.ndarray, poses: Poses, vehicle: VehicleConfig) -> np.ndarray:
    """Whether each world point (m, 2) was inside some sensor's FOV and range at one of
    ``poses``.

    The answer is an OR over every (point, pose, sensor) triple, so the order the triples
    are tried in does not matter and a point that is seen needs no further test. A pass is
    thousands of poses a few centimetres apart (a slow pass keeps every 10 Hz fix), and a
    point inside a 10 m, 80 degree wedge stays inside it over metres of travel: the poses
    are tried coarse to fine (every 64th, then every 16th, ...; each pose once), and only
    the points not seen yet go on to the finer levels. Almost every point is seen at the
    first level; the points no pose sees (beyond the ends of the pass, in the gaps between
    wedges, beyond the range) meet every pose whose sensor stands within range of them,
    which is what the plain test does for them too. Each such (point, pose, sensor)
    triple gets exactly the arithmetic of the plain test (world_to_vehicle, then range and
    azimuth), so the mask is the same.
    """
    xy = np.asarray(xy, float).reshape(-1, 2)
    m = xy.shape[0]
    seen = np.zeros(m, dtype=bool)
    if m == 0 or len(poses) == 0 or not vehicle.sensors:
        return seen
    px, py, ph = poses.x_m, poses.y_m, poses.heading_rad
    # world_to_vehicle turns by -heading: its cos and sin once per pose
    c_p, s_p = np.cos(-ph), np.sin(-ph)
    if kernels.LIB is not None:
        return _seen_mask_c(xy, px, py, c_p, s_p, vehicle)
    for level in _pose_levels(len(poses)):
        if seen.all():
            break
        c, s_ = c_p[level], s_p[level]
        for sensor in vehicle.sensors:
            todo = np.flatnonzero(~seen)
            if todo.size == 0:
                break
            mx, my = sensor.x_m, sensor.y_m
            yaw, half = np.radians(sensor.yaw_deg), np.radians(sensor.fov_deg) / 2.0
            rng_m = sensor.range_m
            # A pose whose sensor stands farther than its range from a point cannot see
            # it: the pairs within range of the sensor's place in the world, with a margin
            # that keeps this conservative under rounding; the exact test decides. Per
            # sensor, not within the largest reach around the pose: a line just beyond the
            # side sensors' range would meet every pose within the corner sensors' reach,
            # ~100 times the work of a line that is seen.
            # vehicle -> world turns by +heading: cos(h) = c, sin(h) = -s
            wx = px[level] + c * mx + s_ * my
            wy = py[level] - s_ * mx + c * my
            radius = rng_m * (1.0 + 1e-9) + 1e-6
            sensor_tree = cKDTree(np.column_stack([wx, wy]))
            for p0 in range(0, todo.size, _POINT_CHUNK):  # bounds the pair list's memory
                sub = todo[p0 : p0 + _POINT_CHUNK]
                q = xy[sub]
                pairs = cKDTree(q).sparse_distance_matrix(
                    sensor_tree, radius, output_type="ndarray"
                )
                qi, pj = pairs["i"], level[pairs["j"]]
                for a in range(0, qi.size, _CHUNK):
                    i, j = qi[a : a + _CHUNK], pj[a : a + _CHUNK]
                    # world_to_vehicle(q, pose) with its cos/sin gathered: the same operations
                    x = q[i, 0] - px[j]
                    y = q[i, 1] - py[j]
                    cj, sj = c_p[j], s_p[j]
                    fwd = cj * x - sj * y
                    left = sj * x + cj * y
                    dx = fwd - mx
                    dy = left - my
                    k = np.flatnonzero(dx * dx + dy * dy <= rng_m * rng_m)
                    az = np.arctan2(dy[k], dx[k]) - yaw
                    az = (az + np.pi) % (2 * np.pi) - np.pi
                    seen[sub[i[k[np.abs(az) <= half]]]] = True
    return seen


def _pose_levels(n_pose: int) -> list[np.ndarray]:
    """The poses coarse to fine (every 64th, then every 16th, ...; each once, none empty):
    a point in a wedge stays in it over metres of travel, so most points meet a hit among
    the first."""
    levels = []
    tested = np.zeros(n_pose, dtype=bool)
    for stride in _POSE_STRIDES:
        if stride > 1 and stride >= n_pose:
            continue
        level = np.flatnonzero(~tested & (np.arange(n_pose) % stride == 0))
        tested[level] = True
        if level.size:
            levels.append(level)
    return levels


def _seen_mask_c(xy, px, py, c_p, s_p, vehicle: VehicleConfig) -> np.ndarray:
    """seen_mask by the compiled kernel (agent/car/detect/_kernels.c): the same triples, the
    same arithmetic, a point done at its first hit."""
    sensors = np.array(
        [
            (s.x_m, s.y_m, np.radians(s.yaw_deg), s.range_m, np.radians(s.fov_deg) / 2.0)
            for s in vehicle.sensors
        ],
        dtype=np.float64,
    )
    # no sensor of a pose farther than this sees the point (triangle inequality), with a
    # margin that keeps the shortcut conservative under rounding
    reach = max(np.hypot(s.x_m, s.y_m) + s.range_m for s in vehicle.sensors)
    reach = reach * (1.0 + 1e-9) + 1e-6
    arrays = [np.ascontiguousarray(a, dtype=np.float64) for a in (xy, px, py, c_p, s_p)]
    order = np.concatenate(_pose_levels(len(px))).astype(np.int64)
    out = np.zeros(len(xy), dtype=np.uint8)
    kernels.LIB.parkagent_seen_mask(
        len(xy),
        arrays[0].ctypes.data,
        len(order),
        *(a.ctypes.data for a in arrays[1:]),
        order.ctypes.data,
        len(sensors),
        sensors.ctypes.data,
        reach * reach,
        out.ctypes.data,
    )
    return out.astype(bool)


def observed_stalls(
    stalls: StallMapUtm,
    frame: PathFrame,
    poses: Poses,
    vehicle: VehicleConfig,
    depth_m: float = 1.0,
) -> tuple[np.ndarray, dict]:
    """Boolean (n,) of the stalls this pass observed, and counts for the diagnostics."""
    n = len(stalls)
    if n == 0:
        return np.zeros(0, dtype=bool), {"stalls_in_view": 0, "stalls_hidden": 0}
    mids, inward, front, depth = rectangle_fronts(stalls, frame.project)
    along = np.column_stack([-inward[:, 1], inward[:, 0]])
    base = mids + inward * np.minimum(depth_m, 0.5 * depth)[:, None]
    samples = np.concatenate([base + along * (f * front)[:, None] for f in (-0.3, 0.0, 0.3)])
    seen = seen_mask(samples, dense_poses(poses), vehicle).reshape(3, n).all(axis=0)
    hidden = hidden_behind(stalls, frame, mids)
    return seen & ~hidden, {
        "stalls_in_view": int(seen.sum()),
        "stalls_hidden": int((seen & hidden).sum()),
    }


def covered_interval(
    frame: PathFrame, left_m: float, poses: Poses, vehicle: VehicleConfig, step_m: float = 0.25
) -> tuple[float, float] | None:
    """The stretch [s_lo, s_hi] of the line at offset ``left_m`` from the path that the
    sensors swept during the pass (the longest contiguous run), or None."""
    reach = max((s.range_m + np.hypot(s.x_m, s.y_m) for s in vehicle.sensors), default=0.0)
    s_grid = np.arange(-reach, frame.length_m + reach + step_m, step_m)
    pts = frame.point(s_grid, left_m)
    seen = seen_mask(pts, dense_poses(poses), vehicle)
    if not seen.any():
        return None
    # longest run of seen cells
    d = np.diff(np.concatenate([[0], seen.astype(int), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    k = int(np.argmax(ends - starts))
    return float(s_grid[starts[k]]), float(s_grid[ends[k] - 1])
