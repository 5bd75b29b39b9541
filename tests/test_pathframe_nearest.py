"""agent.car.detect.pathframe: the compiled nearest path sample (agent/car/detect/_kernels.c,
parkagent_nearest_sample) against scipy's cKDTree, its twin, on paths of every shape and on
points near, far and outside the samples' grid."""

from __future__ import annotations

import numpy as np
import pytest

from agent.car.detect import kernels, pathframe
from agent.car.detect.pathframe import PathFrame, _SampleGrid
from agent.model.native import cKDTree

needs_c = pytest.mark.skipif(kernels.LIB is None, reason="agent.car.detect._kernels not loaded")
UTM = np.array([277_500.0, 4_685_000.0])


def path(kind: str, rng: np.random.Generator) -> np.ndarray:
    """Path samples 0.1 m apart (as PathFrame resamples): straight, a U-turn, a loop that
    comes back by its start, a wiggle, and the degenerate one and two samples."""
    if kind == "one":
        return UTM[None, :] + 0.0
    if kind == "two":
        return UTM + np.array([[0.0, 0.0], [0.1, 0.0]])
    s = np.arange(0.0, 150.0, 0.1)
    if kind == "straight":
        xy = np.column_stack([s, 0.3 * s])
    elif kind == "uturn":
        a = np.clip((s - 60.0) / 9.0, 0.0, np.pi)  # 60 m out, a 9 m radius turn, back
        x = np.where(
            s < 60.0,
            s,
            np.where(a < np.pi, 60.0 + 9.0 * np.sin(a), 60.0 - (s - 60.0 - 9.0 * np.pi)),
        )
        y = np.where(s < 60.0, 0.0, np.where(a < np.pi, 9.0 - 9.0 * np.cos(a), 18.0))
        xy = np.column_stack([x, y])
    elif kind == "loop":
        a = s / 150.0 * 2 * np.pi * 0.97
        xy = 24.0 * np.column_stack([np.cos(a), np.sin(a)])
    else:
        xy = np.column_stack([s, 3.0 * np.sin(s / 7.0)]) + rng.normal(0, 0.01, (s.size, 2))
    return xy + UTM


@needs_c
@pytest.mark.parametrize("kind", ["straight", "uturn", "loop", "wiggle", "one", "two"])
def test_the_grid_finds_the_trees_nearest_sample(kind):
    rng = np.random.default_rng(len(kind))
    xy = path(kind, rng)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    near = xy[rng.integers(0, len(xy), 3000)] + rng.normal(0, 4.0, (3000, 2))
    box = rng.uniform(lo - 30.0, hi + 30.0, (2000, 2))  # around and well outside the grid
    far = UTM + rng.normal(0, 5000.0, (50, 2))  # kilometres off
    p = np.concatenate([near, box, far, xy[:20]])  # and the samples themselves
    got = _SampleGrid(xy).nearest(kernels.LIB, p)
    want = cKDTree(xy).query(p)[1]
    assert np.array_equal(got, want)


@needs_c
def test_equally_near_samples_give_the_lowest_index():
    """On a lattice, a point midway between two samples: both are nearest (the tree may take
    either); the grid takes the lower index, and its distance is the tree's."""
    xy = UTM + np.column_stack([np.arange(0.0, 20.0, 0.5), np.zeros(40)])
    p = UTM + np.column_stack([np.arange(0.25, 19.5, 0.5), np.full(39, 3.0)])
    got = _SampleGrid(xy).nearest(kernels.LIB, p)
    d_tree, _ = cKDTree(xy).query(p)
    assert np.array_equal(got, np.arange(39))  # the lower of each pair
    assert np.allclose(np.hypot(*(p - xy[got]).T), d_tree, rtol=0, atol=1e-12)


@needs_c
def test_a_long_wide_path_keeps_its_grid_small():
    """A 20 km diagonal: cells grow until there are at most a few per sample."""
    s = np.arange(0.0, 20_000.0, 0.1)
    xy = UTM + np.column_stack([s, s]) / np.sqrt(2.0)
    grid = _SampleGrid(xy)
    assert grid.nx * grid.ny <= pathframe._NEAR_CELLS_PER_SAMPLE * len(xy) + 1024
    assert grid.g > pathframe._NEAR_CELL_M
    rng = np.random.default_rng(3)
    p = xy[rng.integers(0, len(xy), 500)] + rng.normal(0, 5.0, (500, 2))
    assert np.array_equal(grid.nearest(kernels.LIB, p), cKDTree(xy).query(p)[1])


def test_project_is_the_same_with_the_tree(monkeypatch):
    """PathFrame.project through the grid (where built) and through the tree alone: the
    same (s, l); a non-finite point goes to the tree, which refuses it as before."""
    rng = np.random.default_rng(9)
    xy = path("wiggle", rng)
    d = np.diff(xy, axis=0)
    t = np.vstack([d, d[-1:]]) / np.hypot(*np.vstack([d, d[-1:]]).T)[:, None]
    frame = PathFrame(np.concatenate([[0.0], np.cumsum(np.hypot(*d.T))]), xy, t)
    p = xy[rng.integers(0, len(xy), 2000)] + rng.normal(0, 5.0, (2000, 2))
    s1, l1 = frame.project(p[:, 0], p[:, 1])
    monkeypatch.setattr(kernels, "LIB", None)
    plain = PathFrame(frame.s, frame.xy, frame.tangent)
    s2, l2 = plain.project(p[:, 0], p[:, 1])
    assert np.array_equal(s1, s2) and np.array_equal(l1, l2)
    monkeypatch.undo()
    with pytest.raises(ValueError, match="finite"):  # as the tree alone refused it
        frame.project(np.array([np.nan]), np.array([0.0]))
