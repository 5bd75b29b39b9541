"""The probe's path as a curvilinear frame: distance along it (s) and offset to its left (l).

A row of parked cars runs along the aisle the probe drives, so "adjacent along the row"
means adjacent in s, and "which side" is the sign of l. A segment is one pass without a
turn of more than 90 degrees, but it need not be straight: the frame follows the path's
bends. The GPS track jitters by decimetres from fix to fix; the frame's path is smoothed
over a few metres so that its tangent (the row direction) is steady.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.car.detect import kernels
from agent.car.points import Poses
from agent.model.native import cKDTree  # scipy.spatial.cKDTree, without scipy.spatial's __init__

_STEP_M = 0.1  # resampling step of the path
# At most this many samples (20 km at 0.1 m; the segmenter cuts segments at 600 m): no
# array sized by a distance the input could make as long as it likes.
_MAX_SAMPLES = 200_000
_SMOOTH_M = 4.0  # moving-average window along the path
# The compiled nearest-sample search buckets the samples in square cells of this side: the
# points lie 1-10 m off the path, so a few rings of cells reach them (agent/car/detect/_kernels.c).
_NEAR_CELL_M = 2.0
_NEAR_CELLS_PER_SAMPLE = 4  # more cells than this per sample: larger cells (a long, wide path)


@dataclass
class PathFrame:
    s: np.ndarray  # (k,) arc length of the resampled path
    xy: np.ndarray  # (k, 2) resampled, smoothed path points
    tangent: np.ndarray  # (k, 2) unit tangents

    @staticmethod
    def from_poses(poses: Poses) -> PathFrame:
        x = np.asarray(poses.x_m, float)
        y = np.asarray(poses.y_m, float)
        h = np.asarray(poses.heading_rad, float)
        # GPS fixes scatter by ~0.25 m from one to the next while the probe moves ~0.2-1 m:
        # differences of raw positions point anywhere, and a polyline through them folds
        # back on itself. The car itself moves smoothly, so positions are smoothed in time
        # over the time it takes to drive _SMOOTH_M. The row direction is the pose heading
        # (the GPS course, from Doppler: a fraction of a degree at speed), also smoothed:
        # it is the heading the detections were placed with, so the points and the frame
        # agree, and a degree of direction error moves a point 7 m off the path 12 cm
        # along it.
        if len(x) >= 3:
            dt = float(np.median(np.diff(poses.t))) or 0.1
            travel = float(np.sum(np.hypot(np.diff(x), np.diff(y))))
            v = max(float(np.median(poses.speed_mps)), travel / max(poses.t[-1] - poses.t[0], dt))
            w = min(int(round(max(1.0, _SMOOTH_M / max(v, 0.5)) / dt)) | 1, (len(x) - 1) | 1)
            if w > 1:
                x, y = _smooth(x, w), _smooth(y, w)
                h = _smooth(h, w)  # unwrapped: a plain average
        step = np.hypot(np.diff(x), np.diff(y))
        keep = np.concatenate([[True], step > 1e-3])  # standing still adds no path
        x, y, h = x[keep], y[keep], h[keep]
        if len(x) < 2:
            # no travel: a frame along the heading through the one position
            hh = float(np.mean(h)) if len(h) else 0.0
            x0 = float(x[0]) if len(x) else 0.0
            y0 = float(y[0]) if len(y) else 0.0
            t = np.array([np.cos(hh), np.sin(hh)])
            s = np.array([0.0, _STEP_M])
            return PathFrame(s, np.array([[x0, y0], [x0, y0]]) + s[:, None] * t, np.tile(t, (2, 1)))
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        n = min(max(2, int(np.ceil(cum[-1] / _STEP_M)) + 1), _MAX_SAMPLES)
        s = np.linspace(0.0, cum[-1], n)
        px = np.interp(s, cum, x)
        py = np.interp(s, cum, y)
        ph = np.interp(s, cum, h)
        tang = np.column_stack([np.cos(ph), np.sin(ph)])
        return PathFrame(s, np.column_stack([px, py]), tang)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def _tree(self) -> cKDTree:
        if not hasattr(self, "_kd"):
            self._kd = cKDTree(self.xy)
        return self._kd

    def nearest_sample(self, p: np.ndarray) -> np.ndarray:
        """The index of the path sample nearest each point of ``p`` (n, 2): the compiled
        grid search where it was built and the points are finite, else the KD-tree (the
        same sample, but where two lie exactly equally near; it refuses a non-finite
        point)."""
        lib = kernels.LIB
        if lib is None or not np.isfinite(p).all():
            return self._tree().query(p)[1]
        if not hasattr(self, "_grid"):
            self._grid = _SampleGrid(self.xy)
        return self._grid.nearest(lib, p)

    def project(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) -> (s along the path, l to its left). Beyond the path's ends the
        end tangents are extended."""
        p = np.column_stack([np.ravel(x), np.ravel(y)])
        if p.shape[0] == 0:
            return np.empty(0), np.empty(0)
        i = self.nearest_sample(p)
        d = p - self.xy[i]
        t = self.tangent[i]
        s = self.s[i] + d[:, 0] * t[:, 0] + d[:, 1] * t[:, 1]
        left = t[:, 0] * d[:, 1] - t[:, 1] * d[:, 0]
        return s, left

    def tangent_at(self, s) -> np.ndarray:
        i = np.clip(np.searchsorted(self.s, np.ravel(s)), 0, len(self.s) - 1)
        return self.tangent[i]

    def point(self, s, left) -> np.ndarray:
        """(s, l) -> world (n, 2)."""
        s = np.ravel(np.asarray(s, float))
        left = np.broadcast_to(np.asarray(left, float), s.shape)
        i = np.clip(np.searchsorted(self.s, s), 0, len(self.s) - 1)
        t = self.tangent[i]
        base = self.xy[i] + (s - self.s[i])[:, None] * t
        normal = np.column_stack([-t[:, 1], t[:, 0]])
        return base + left[:, None] * normal


class _SampleGrid:
    """The path samples bucketed in square cells for parkagent_nearest_sample."""

    def __init__(self, xy: np.ndarray):
        xy = np.asarray(xy, dtype=np.float64)
        lo = xy.min(axis=0)
        span = xy.max(axis=0) - lo
        g = _NEAR_CELL_M
        limit = _NEAR_CELLS_PER_SAMPLE * len(xy) + 1024
        while (np.floor(span[0] / g) + 1) * (np.floor(span[1] / g) + 1) > limit:
            g *= 2.0
        self.g, self.x0, self.y0 = g, float(lo[0]), float(lo[1])
        ij = np.floor((xy - lo) / g).astype(np.int64)
        self.nx, self.ny = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
        cell = ij[:, 1] * self.nx + ij[:, 0]
        self.order = np.argsort(cell, kind="stable").astype(np.int64)  # sample of each slot
        self.xy = np.ascontiguousarray(xy[self.order])  # in cell order: read cell by cell
        counts = np.bincount(cell, minlength=self.nx * self.ny)
        self.start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def nearest(self, lib, p: np.ndarray) -> np.ndarray:
        q = np.ascontiguousarray(p, dtype=np.float64)
        out = np.empty(q.shape[0], np.int64)
        lib.parkagent_nearest_sample(
            q.shape[0],
            q.ctypes.data,
            self.xy.ctypes.data,
            self.order.ctypes.data,
            self.start.ctypes.data,
            self.nx,
            self.ny,
            self.x0,
            self.y0,
            self.g,
            out.ctypes.data,
        )
        return out


def _smooth(v: np.ndarray, w: int) -> np.ndarray:
    """Centred moving average over ``w`` (odd) samples. The ends are padded by reflecting
    the series through its end values (odd reflection), which keeps a straight or steadily
    turning track straight up to its ends instead of letting them swing with the noise."""
    n = len(v)
    half = min(w // 2, n - 1)
    if half < 1:
        return v.copy()
    head = 2 * v[0] - v[half:0:-1]
    tail = 2 * v[-1] - v[-2 : -half - 2 : -1]
    p = np.concatenate([head, v, tail])
    c = np.concatenate([[0.0], np.cumsum(p)])
    k = 2 * half + 1
    return (c[k:] - c[:-k]) / k
