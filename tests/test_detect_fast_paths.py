"""The detection's shortcuts against the plain computations they replace.

Each fast path here is exact by construction (a conservative shortcut, one query instead
of many, one sort instead of many masks); these tests hold them to the plain versions,
written out here, on random stalls, points and paths.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import logsumexp

from agent.detect import filters, grouped, registration, stallframe
from agent.detect.pathframe import PathFrame
from agent.detect.stallframe import stall_frames
from agent.io.stallmap import StallMapUtm
from agent.points import Poses


def random_stalls(rng: np.random.Generator, n: int) -> StallMapUtm:
    """Rows of rectangles of mixed sizes and angles, and a few odd quadrilaterals."""
    polys = []
    for i in range(n):
        c = np.array([500_000.0, 4_000_000.0]) + rng.uniform(0, 80, 2)
        w, length = rng.uniform(2.0, 3.0), rng.uniform(4.5, 6.5)
        a = rng.uniform(0, np.pi)
        u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
        corners = [
            c + sl * length / 2 * u + sw * w / 2 * v
            for sl, sw in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ]
        p = np.array(corners)
        if i % 7 == 0:  # not quite a rectangle
            p[2] += rng.normal(0, 0.3, 2)
        polys.append(p)
    return StallMapUtm.from_polygons([f"S{i}" for i in range(n)], ["perpendicular"] * n, polys)


def distance_reference(xy, stalls, reach_m):
    """One stall at a time over every point: the rectangle distance, capped."""
    out = np.full(len(xy), np.inf)
    for k in range(len(stalls)):
        d = xy - stalls.centers_m[k]
        a = stalls.axis_long[k]
        u = np.abs(d[:, 0] * a[0] + d[:, 1] * a[1]) - stalls.length_m[k] / 2
        v = np.abs(d[:, 1] * a[0] - d[:, 0] * a[1]) - stalls.width_m[k] / 2
        out = np.minimum(out, np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0)))
    out[out > reach_m] = np.inf
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_near_a_stall_is_the_distance_test(seed):
    rng = np.random.default_rng(seed)
    stalls = random_stalls(rng, 40)
    reach = rng.uniform(0.3, 3.0)
    # points everywhere, many right at a rectangle's reach
    xy = np.array([500_000.0, 4_000_000.0]) + rng.uniform(-10, 90, (4000, 2))
    k = rng.integers(0, len(stalls), 1000)
    a = stalls.axis_long[k]
    edge = stalls.centers_m[k] + a * (stalls.length_m[k] / 2 + reach)[:, None]
    xy = np.concatenate([xy, edge, edge + 1e-7, edge - 1e-7 * a])
    want = distance_reference(xy, stalls, reach)
    assert np.array_equal(filters.distance_to_stalls(xy, stalls, reach), want)
    near = filters.near_a_stall(xy, stalls, reach)
    assert np.array_equal(near, np.isfinite(want))
    assert 0 < near.sum() < near.size


def test_groups_are_the_masks():
    rng = np.random.default_rng(4)
    labels = rng.integers(0, 30, 5000)
    labels[labels == 7] = 8  # an empty group
    got = grouped.groups(labels, 31)
    assert len(got) == 31
    for k in range(31):
        assert np.array_equal(got[k], np.flatnonzero(labels == k))


def test_stall_geometry_is_per_polygon_projection():
    rng = np.random.default_rng(5)
    stalls = random_stalls(rng, 25)
    t = np.arange(200) * 0.1
    h = 0.3 + 0.01 * t
    poses = Poses(
        t=t,
        x_m=500_000.0 + np.cumsum(3.0 * np.cos(h) * 0.1),
        y_m=4_000_000.0 + 40.0 + np.cumsum(3.0 * np.sin(h) * 0.1),
        heading_rad=h,
        speed_mps=np.full(t.size, 3.0),
    )
    frame = PathFrame.from_poses(poses)
    geo = stallframe.stall_geometry(stalls, frame)
    sf = stall_frames(stalls, frame.project)
    for i in range(len(stalls)):
        # a stall's extent along the path is its front's: the side that faces the path
        ends = np.array([sf.front_a[i], sf.front_b[i]])
        s, _ = frame.project(ends[:, 0], ends[:, 1])
        assert geo.s0[i] == s.min() and geo.s1[i] == s.max()


def test_column_logsumexp_is_scipys():
    rng = np.random.default_rng(6)
    a = rng.normal(0, 50, (120, 90))
    a[:, 3] = -np.inf  # a column no state reaches
    a[5:, 4] = -np.inf
    got = registration._logsumexp_cols(a)
    want = logsumexp(a, axis=0)
    assert got[3] == -np.inf and np.isfinite(got[4])
    fin = np.isfinite(want)
    assert np.array_equal(np.isfinite(got), fin)
    assert np.allclose(got[fin], want[fin], rtol=1e-13, atol=1e-12)


def test_group_percentiles_are_numpys():
    rng = np.random.default_rng(7)
    sizes = [1, 2, 3, 4, 7, 10, 11, 99, 1000, 0, 5]
    values = np.concatenate([rng.normal(0, 3, 2000), np.repeat(1.5, 50), [0.0, -0.0]])
    rng.shuffle(values)
    members = []
    for n in sizes:
        members.append(rng.choice(values.size, n, replace=False) if n else np.zeros(0, int))
    members.append(np.flatnonzero(values == 1.5))  # ties
    qs = [2, 5, 10, 50, 75, 90, 95, 98, 100, 0]
    got = grouped.percentiles(values, members, qs)
    for m, row in zip(members, got, strict=True):
        if m.size == 0:
            assert np.isnan(row).all()
            continue
        want = np.percentile(values[m], qs)
        assert np.array_equal(row, want), (m.size, row - want)


def test_run_positions_lays_runs_end_to_end():
    run, j = grouped.run_positions(np.array([2, 0, 3, 1]))
    assert run.tolist() == [0, 0, 2, 2, 2, 3]
    assert j.tolist() == [0, 1, 0, 1, 2, 0]
    empty_run, empty_j = grouped.run_positions(np.zeros(3, int))
    assert empty_run.size == empty_j.size == 0
