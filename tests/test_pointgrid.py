"""The stall map's spatial index (agent.model.pointgrid) and the frame stage's use of it:
the stalls near a segment's path are the same with and without the index, U-turns
included (the nearest-sample rule keeps far stalls along the apex's tangent)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.car.detect.pathframe import PathFrame
from agent.car.detect.stages import stalls_near_path
from agent.car.points import Poses
from agent.model.pointgrid import PointGrid
from agent.model.stallmap import StallMapUtm


def _brute(xy, lo, hi):
    return np.flatnonzero((xy >= lo).all(axis=1) & (xy <= hi).all(axis=1))


def test_in_box_is_the_brute_force_answer():
    rng = np.random.default_rng(5)
    xy = rng.uniform(-3000, 3000, (5000, 2))
    xy[::97] = np.nan  # a broken centre is in no box
    xy[1::50] = np.floor(xy[1::50] / 50.0) * 50.0  # on cell edges
    grid = PointGrid(xy)
    for _ in range(300):
        a, b = rng.uniform(-3500, 3500, (2, 2))
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        assert np.array_equal(grid.in_box(lo, hi), _brute(xy, lo, hi))
    edge = xy[1]
    assert 1 in grid.in_box(edge, edge).tolist()  # a closed box
    assert np.array_equal(grid.in_box([-np.inf] * 2, [np.inf] * 2), _brute(xy, -np.inf, np.inf))
    assert grid.in_box([1e7, 1e7], [1e7 + 1, 1e7 + 1]).size == 0
    assert PointGrid(np.empty((0, 2))).in_box([0, 0], [1, 1]).size == 0


def _path(kind: str, rng) -> Poses:
    t = np.arange(0.0, 60.0, 0.1)
    v = 4.0
    if kind == "straight":
        h = np.full_like(t, 0.3)
    elif kind == "uturn":  # 180 degrees in the middle 10 s
        h = 0.3 + np.pi * np.clip((t - 25.0) / 10.0, 0.0, 1.0)
    else:  # a slow S-bend
        h = 0.3 + 0.8 * np.sin(t / 9.0)
    x = np.cumsum(v * np.cos(h) * 0.1) + rng.normal(0, 0.2, t.size)
    y = np.cumsum(v * np.sin(h) * 0.1) + rng.normal(0, 0.2, t.size)
    return Poses(t, x, y, h + rng.normal(0, 0.01, t.size), np.full_like(t, v))


def _stall_map(centers: np.ndarray) -> StallMapUtm:
    sq = np.array([[-1.3, -2.5], [1.3, -2.5], [1.3, 2.5], [-1.3, 2.5]])
    polys = [c + sq for c in centers]
    ids = [f"S{i}" for i in range(len(centers))]
    return StallMapUtm.from_polygons(ids, ["perpendicular"] * len(ids), polys, lazy=True)


@pytest.mark.parametrize("kind", ["straight", "uturn", "sbend"])
def test_the_index_keeps_exactly_the_stalls_the_projection_keeps(kind):
    rng = np.random.default_rng({"straight": 1, "uturn": 2, "sbend": 3}[kind])
    frame = PathFrame.from_poses(_path(kind, rng))
    # a town's map: most stalls far away, many near the path and along its tangents
    near = frame.xy[rng.integers(0, len(frame.xy), 3000)] + rng.normal(0, 15, (3000, 2))
    ends = np.concatenate(
        [frame.xy[[0, -1, len(frame.xy) // 2]] + k * 60 * frame.tangent[[0, -1, len(frame.xy) // 2]]
         for k in np.linspace(-4, 4, 400)]
    )  # fmt: skip
    far = rng.uniform(-4000, 4000, (20000, 2))
    m = _stall_map(np.concatenate([near, ends, far]))
    for reach in (5.0, 12.0, 40.0):
        fast = stalls_near_path(frame, m, reach)
        full = stalls_near_path(frame, m, reach, prefilter=False)
        assert np.array_equal(fast, full)
        assert full.size > 50
    if kind == "uturn":  # the case a plain box around the path would get wrong
        d = np.hypot(*(m.centers_m[full][:, None, :] - frame.xy[None, :, :]).transpose(2, 0, 1))
        assert d.min(axis=1).max() > reach  # kept, yet farther than reach from the path
