"""The free-space evidence's compiled kernels (agent/car/detect/_rays.c) against their numpy
twins in agent.car.detect.freespace: the same pairs, the same counts, the same spread, to
the last bit, on rows of stalls (perpendicular, angled, parallel) and rays of every length,
rays ending on the stalls' edges among them."""

from __future__ import annotations

import os

import numpy as np
import pytest

from agent.car.detect import freespace, raykernels
from agent.car.detect.stallframe import StallFrames
from agent.model.native import cKDTree


def test_the_compiled_ray_kernels_are_built():
    """Without them the numpy twins run (3x slower on dense trips): an install that lost the
    extension must not pass unnoticed. PARKAGENT_KERNELS=numpy is the one way to run
    without it on purpose."""
    if os.environ.get("PARKAGENT_KERNELS", "").lower() == "numpy":
        assert raykernels.name() == "numpy"
    else:
        assert raykernels.name() == "c", "agent.car.detect._rays was not built"


def stall_row(n: int, rng: np.random.Generator, kind: str) -> StallFrames:
    """n stalls along +x on the left of y = 0, their fronts 3-4 m off it."""
    width, depth = {"perpendicular": (2.6, 5.5), "angled": (2.9, 5.8), "parallel": (6.5, 2.4)}[kind]
    x = np.arange(n) * width + rng.uniform(-0.05, 0.05, n)
    lean = np.radians(30.0) if kind == "angled" else 0.0
    inward = np.column_stack([np.full(n, np.sin(lean)), np.full(n, np.cos(lean))])
    mid = np.column_stack([x, rng.uniform(3.0, 4.0, n)])
    across = np.column_stack([-inward[:, 1], inward[:, 0]])
    half = across * (width / 2)
    return StallFrames(mid - half, mid + half, mid, inward, np.full(n, width), np.full(n, depth))


def rays_at(sf: StallFrames, m: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Rays from sensors along the path to returns anywhere from the aisle to the next
    row; a tenth end on a stall's band edges or corners exactly."""
    span = float(sf.mid[:, 0].max()) + 5.0
    origins = np.column_stack([rng.uniform(-5.0, span, m), rng.normal(0.0, 0.8, m)])
    points = np.column_stack([rng.uniform(-5.0, span, m), rng.uniform(-2.0, 14.0, m)])
    few = rng.choice(m, m // 10, replace=False)
    k = rng.integers(0, len(sf.mid), few.size)
    bu, bv0, bv1, fu, fv0, fv1, _ = freespace._bands(sf)
    across = sf.across
    u = np.choose(rng.integers(0, 3, few.size), [fu[k], -bu[k], bu[k]])
    v = np.choose(rng.integers(0, 3, few.size), [fv0[k], bv1[k], fv1[k]])
    points[few] = sf.mid[k] + across[k] * u[:, None] + sf.inward[k] * v[:, None]
    origins[::97] = points[::97]  # rays of no length
    return origins, points


CASES = [(kind, seed) for kind in ("perpendicular", "angled", "parallel") for seed in (1, 2)]


@pytest.mark.skipif(raykernels.LIB is None, reason="agent.car.detect._rays not built")
@pytest.mark.parametrize("kind, seed", CASES)
def test_compiled_ray_counts_are_the_numpy_ones(kind, seed):
    rng = np.random.default_rng(seed)
    sf = stall_row(40, rng, kind)
    origins, points = rays_at(sf, 20000, rng)
    fast = freespace.ray_counts(sf, origins, points, noise_sd_m=0.15)
    plain = freespace.ray_counts(sf, origins, points, noise_sd_m=0.15, compiled=False)
    assert fast.hits.sum() > 100 and fast.passes.sum() > 100  # the cases say something
    assert (fast.spread_m > 0).sum() > 10
    for got, want in zip(
        (fast.hits, fast.passes, fast.spread_m),
        (plain.hits, plain.passes, plain.spread_m),
        strict=True,
    ):
        assert np.array_equal(got, want)


@pytest.mark.skipif(raykernels.LIB is None, reason="agent.car.detect._rays not built")
@pytest.mark.parametrize("kind, seed", CASES)
def test_compiled_pairs_are_the_trees_pairs(kind, seed):
    """The grid's pairs are the ones a single tree search at the longest ray's reach gives
    (freespace's first way, before the rays were searched by length)."""
    rng = np.random.default_rng(seed + 10)
    sf = stall_row(30, rng, kind)
    origins, points = rays_at(sf, 8000, rng)
    points[:50] += rng.normal(0.0, 40.0, (50, 2))  # a few long rays
    i, k = freespace._pairs_near(sf, origins, points)
    centre = sf.mid + sf.inward * (0.5 * sf.depth_m)[:, None]
    half_diag = 0.5 * np.hypot(sf.width_m, sf.depth_m)
    mid_r = 0.5 * (origins + points)
    half_len = 0.5 * np.hypot(*(points - origins).T)
    pairs = cKDTree(mid_r).sparse_distance_matrix(
        cKDTree(centre), float(half_len.max() + half_diag.max()), output_type="ndarray"
    )
    ti, tk = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    near = pairs["v"] <= half_len[ti] + half_diag[tk]
    want = sorted(zip(ti[near].tolist(), tk[near].tolist(), strict=True))
    assert len(want) > 1000
    assert sorted(zip(i.tolist(), k.tolist(), strict=True)) == want
    pi, pk = freespace._pairs_near(sf, origins, points, compiled=False)
    assert sorted(zip(pi.tolist(), pk.tolist(), strict=True)) == want


@pytest.mark.skipif(raykernels.LIB is None, reason="agent.car.detect._rays not built")
def test_compiled_group_sort_is_lexsort():
    rng = np.random.default_rng(5)
    k = rng.integers(0, 50, 5000)
    k[k == 7] = 8  # an empty group
    val = np.round(rng.normal(0.0, 2.0, 5000), 1)  # ties
    cum = np.concatenate([[0], np.cumsum(np.bincount(k, minlength=60))])
    got = freespace._grouped_sorted(k, val, 60, cum, True)
    assert np.array_equal(got, val[np.lexsort((val, k))])
