"""agent.car.detect.meanshift: the same clustering as scikit-learn's MeanShift, fast.

Small clouds are compared with sklearn itself; larger ones (up to 3000 points, where
sklearn takes tens of seconds) with a brute-force transcription of sklearn's algorithm
(all seeds at once with a full distance matrix), itself checked against sklearn here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn.cluster import MeanShift
from sklearn.metrics import adjusted_rand_score

from agent.car.detect import kernels, meanshift
from agent.car.detect.clustering import cell_seeds
from agent.car.detect.meanshift import mean_shift

UTM = np.array([277_500.0, 4_685_000.0])  # Ann Arbor, zone 17N: large coordinates
# The compiled kernel's own tests; test_the_compiled_kernel_is_built fails where it is
# missing, but under PARKAGENT_KERNELS=numpy (the numpy twin run on purpose).
needs_c = pytest.mark.skipif(kernels.LIB is None, reason="agent.car.detect._kernels not loaded")


def rows_of_cars(n: int, rng: np.random.Generator, pitch: float = 2.6) -> np.ndarray:
    """Two rows of perpendicular cars either side of an aisle, seen at their faces, with
    some clutter: what a pass through a lot gives."""
    n_cars = max(2, n // 60)
    side = rng.choice([-1.0, 1.0], n_cars)
    slot = rng.permutation(int(n_cars * 1.4) + 2)[:n_cars]
    per = n // n_cars
    pts = []
    for s, k in zip(side, slot, strict=True):
        u = rng.uniform(-0.9, 0.9, per)
        v = rng.exponential(0.3, per)
        pts.append(np.column_stack([k * pitch + u, s * (3.0 + v)]) + rng.normal(0, 0.12, (per, 2)))
    pts = np.concatenate(pts)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    clutter = rng.uniform(lo, hi, (n - len(pts), 2))
    return np.concatenate([pts, clutter])[rng.permutation(n)]


def brute_force_sklearn(X: np.ndarray, h: float, max_iter: int = 300):
    """sklearn's MeanShift (bin_seeding=False, cluster_all=True) written out plainly."""
    pos = X.copy()
    live = np.ones(len(X), dtype=bool)
    result = np.zeros_like(X)
    intensity = np.zeros(len(X))
    for it in range(max_iter + 1):
        idx = np.flatnonzero(live)
        if idx.size == 0:
            break
        d2 = ((pos[idx, None, :] - X[None, :, :]) ** 2).sum(axis=2)
        within = d2 <= h * h
        cnt = within.sum(axis=1)
        new = within.astype(float) @ X / cnt[:, None]
        stop = (np.linalg.norm(new - pos[idx], axis=1) <= 1e-3 * h) | (it == max_iter)
        result[idx[stop]] = new[stop]
        intensity[idx[stop]] = cnt[stop]
        pos[idx] = new
        live[idx[stop]] = False
    centres = {}
    for c, k in zip(map(tuple, result), intensity, strict=True):
        centres[c] = k
    items = sorted(centres.items(), key=lambda t: (t[1], t[0]), reverse=True)
    cs = np.array([c for c, _ in items])
    unique = np.ones(len(cs), dtype=bool)
    for i in range(len(cs)):
        if unique[i]:
            close = np.linalg.norm(cs - cs[i], axis=1) <= h
            unique[close] = False
            unique[i] = True
    cs = cs[unique]
    labels = np.argmin(((X[:, None, :] - cs[None]) ** 2).sum(axis=2), axis=1)
    return labels, cs


def assert_same(labels, centres, ref_labels, ref_centres):
    assert adjusted_rand_score(ref_labels, labels) >= 0.99
    assert centres.shape == ref_centres.shape
    # the same centres, in the same order (by intensity)
    assert np.abs(centres - ref_centres).max() < 0.05
    # and each matched to the nearest of the other set
    d = np.linalg.norm(centres[:, None] - ref_centres[None], axis=2)
    assert (d.min(axis=1) < 0.05).all()


@pytest.mark.parametrize(
    "kind, n, h",
    [("blobs", 250, 2.5), ("uniform", 200, 2.0), ("rows", 500, 2.0), ("rows", 400, 4.5)],
)
def test_matches_sklearn(kind, n, h):
    rng = np.random.default_rng(n + int(10 * h))
    if kind == "blobs":
        c = rng.uniform(0, 30, (6, 2))
        X = c[rng.integers(0, 6, n)] + rng.normal(0, 1.0, (n, 2))
    elif kind == "uniform":
        X = rng.uniform(0, 15, (n, 2))
    else:
        X = rows_of_cars(n, rng)
    X = X + UTM
    labels, centres = mean_shift(X, h)
    ref = MeanShift(bandwidth=h, bin_seeding=False, cluster_all=True).fit(X)
    assert_same(labels, centres, ref.labels_, ref.cluster_centers_)


def test_brute_force_reference_is_sklearn():
    rng = np.random.default_rng(5)
    X = rows_of_cars(400, rng) + UTM
    ref = MeanShift(bandwidth=2.0).fit(X)
    labels, centres = brute_force_sklearn(X, 2.0)
    assert_same(labels, centres, ref.labels_, ref.cluster_centers_)


@pytest.mark.parametrize(
    "n, h, angle_deg", [(3000, 2.0, 0.0), (1500, 2.0, 37.0), (1200, 4.5, 115.0)]
)
def test_matches_reference_on_larger_rows(n, h, angle_deg):
    rng = np.random.default_rng(n)
    a = np.radians(angle_deg)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    X = rows_of_cars(n, rng) @ rot.T + UTM
    labels, centres = mean_shift(X, h)
    ref_labels, ref_centres = brute_force_sklearn(X, h)
    assert_same(labels, centres, ref_labels, ref_centres)


def test_merging_across_iterations_changes_nothing():
    rng = np.random.default_rng(11)
    X = rows_of_cars(1500, rng)
    P = X - X.min(axis=0)
    index = meanshift._DiscIndex(P, 2.0)
    fast = meanshift._climb(P, index, 2.0, 300, merge_across=True)
    plain = meanshift._climb(P, index, 2.0, 300, merge_across=False)
    assert fast is not None
    # the same set of distinct centres is reached
    a = np.unique(np.round(fast[0], 6), axis=0)
    b = np.unique(np.round(plain[0], 6), axis=0)
    assert a.shape == b.shape and np.abs(a - b).max() < 1e-6


def test_small_and_degenerate_inputs():
    labels, centres = mean_shift(np.array([[5.0, 7.0]]), 2.0)
    assert labels.tolist() == [0] and np.allclose(centres, [[5.0, 7.0]])
    # two far points: two clusters; duplicates of one point: one cluster
    labels, centres = mean_shift(np.array([[0.0, 0.0], [10.0, 0.0]]), 2.0)
    assert len(centres) == 2 and labels[0] != labels[1]
    labels, centres = mean_shift(np.repeat([[1.0, 1.0]], 50, axis=0), 1.0)
    assert len(centres) == 1 and (labels == 0).all()
    labels, centres = mean_shift(np.empty((0, 2)), 1.0)
    assert labels.shape == (0,) and centres.shape == (0, 2)
    # collinear points (a singular covariance) still work; random spacing, because on a
    # regular lattice distances tie exactly with h and rounding decides
    X = np.column_stack([np.sort(np.random.default_rng(2).uniform(0, 3, 30)), np.zeros(30)])
    ref = MeanShift(bandwidth=0.5).fit(X)
    labels, centres = mean_shift(X, 0.5)
    assert np.abs(centres - ref.cluster_centers_).max() < 1e-6


def test_bad_input_is_refused():
    with pytest.raises(ValueError):
        mean_shift(np.zeros((3, 3)), 1.0)
    with pytest.raises(ValueError):
        mean_shift(np.zeros((3, 2)), 0.0)
    with pytest.raises(ValueError):
        mean_shift(np.array([[0.0, np.nan]]), 1.0)
    with pytest.raises(ValueError, match="seeds"):
        mean_shift(np.zeros((3, 2)), 1.0, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="seeds"):
        mean_shift(np.zeros((3, 2)), 1.0, np.array([[np.inf, 0.0]]))
    with pytest.raises(ValueError, match="no sample within"):  # as sklearn refuses it
        mean_shift(np.zeros((3, 2)), 1.0, np.array([[50.0, 50.0]]))


@pytest.mark.parametrize(
    "kind, n, h", [("blobs", 250, 2.5), ("rows", 500, 2.0), ("rows", 400, 4.5)]
)
def test_given_seeds_match_sklearn(kind, n, h):
    """Seeded at given points (cell seeds as the detector makes them, of a quarter bandwidth
    here so that they are well fewer than the points, and a seed far off the cloud that sees
    no sample) as sklearn's MeanShift(seeds=...)."""
    rng = np.random.default_rng(n + 7)
    if kind == "blobs":
        c = rng.uniform(0, 30, (6, 2))
        X = c[rng.integers(0, 6, n)] + rng.normal(0, 1.0, (n, 2))
    else:
        X = rows_of_cars(n, rng)
    X = X + UTM
    seeds = np.concatenate([cell_seeds(X, h / 4), X.max(axis=0, keepdims=True) + 10 * h])
    assert len(seeds) < n  # fewer seeds than points, or the test tests nothing new
    labels, centres = mean_shift(X, h, seeds)
    ref = MeanShift(bandwidth=h, seeds=seeds, cluster_all=True).fit(X)
    assert_same(labels, centres, ref.labels_, ref.cluster_centers_)
    # not the every-point clustering by construction (fewer seeds, fewer trajectories), yet
    # a row of cars is clustered nearly alike
    every_labels, _ = mean_shift(X, h)
    if kind == "rows":
        assert adjusted_rand_score(every_labels, labels) > 0.95


def dense_slow_pass_row(n: int, rng: np.random.Generator) -> np.ndarray:
    """A row as a 1 mph pass gives it: a car's face seen hundreds of times (~100 returns a
    square metre), its returns 3 m deep with a few back-row ones: the dense case where the
    disc's edge crosses many samples."""
    n_cars = max(2, n // 400)
    k = rng.integers(0, n_cars, n)
    u = k * 2.65 + rng.uniform(-0.9, 0.9, n)
    v = rng.exponential(0.6, n) * rng.choice([1.0, 4.0], n, p=[0.9, 0.1])
    return np.column_stack([u, v]) + rng.normal(0, 0.12, (n, 2))


@pytest.mark.parametrize("cell_div", [16, 128, 1024])
def test_disc_sums_are_exact_whatever_the_cells(cell_div, monkeypatch):
    """The index's sums over each disc are those of the samples within h (counted the way
    sklearn counts: squared distance <= h**2), for coarse and fine cells alike."""
    rng = np.random.default_rng(21)
    P = dense_slow_pass_row(3000, rng)
    P = P - P.min(axis=0)
    h = 2.0
    monkeypatch.setattr(meanshift, "_CELL_DIV", cell_div)
    index = meanshift._DiscIndex(P, h)
    # queries at samples, between them and exactly h away from some sample
    Q = np.concatenate([P[:300], P[:300] + rng.normal(0, 0.3, (300, 2)), P[:50] + [h, 0.0]])
    got = index.sums(Q)
    order_vals = index.vals  # (x, y, w1, w2, 1) in the index's sample order
    d = index.xy[None, :, :] - Q[:, None, :]
    inside = d[:, :, 0] * d[:, :, 0] + d[:, :, 1] * d[:, :, 1] <= h * h
    assert np.array_equal(got[:, 4], inside.sum(axis=1))  # counts: exact
    assert np.array_equal(got[:, 2:4], inside.astype(float) @ order_vals[:, 2:4])  # weights
    assert np.allclose(got[:, :2], inside.astype(float) @ order_vals[:, :2], rtol=0, atol=1e-8)


def test_dense_row_clustering_does_not_depend_on_the_cells(monkeypatch):
    rng = np.random.default_rng(22)
    X = dense_slow_pass_row(6000, rng) + UTM
    ref_labels, ref_centres = mean_shift(X, 2.0)
    monkeypatch.setattr(meanshift, "_CELL_DIV", 16)
    labels, centres = mean_shift(X, 2.0)
    assert np.array_equal(labels, ref_labels)
    assert centres.shape == ref_centres.shape and np.abs(centres - ref_centres).max() < 1e-9


# The compiled disc sums (agent/car/detect/_kernels.c) against the numpy version: the same
# neighbour sets (counts and identity-weight sums exact), coordinate sums equal to rounding.


def test_the_compiled_kernel_is_built():
    """Without it the numpy version runs (10x slower on dense rows): an install that lost
    the extension must not pass unnoticed. PARKAGENT_KERNELS=numpy is the one way to run
    without it on purpose."""
    import os

    if os.environ.get("PARKAGENT_KERNELS", "").lower() == "numpy":
        assert kernels.name() == "numpy"
    else:
        assert kernels.name() == "c", "agent.car.detect._kernels was not built"


@needs_c
@pytest.mark.parametrize(
    "make, h",
    [
        (lambda rng: dense_slow_pass_row(8000, rng), 2.0),
        (lambda rng: rows_of_cars(5000, rng), 4.5),
        (lambda rng: rng.uniform(0, 40, (3000, 2)), 2.0),
        # samples stacked on one spot and on a lattice: ties on the disc's edge
        (lambda rng: np.repeat(rng.uniform(0, 5, (40, 2)), 25, axis=0), 1.0),
        (lambda rng: np.stack(np.meshgrid(np.arange(30.0), np.arange(8.0)), -1).reshape(-1, 2), 2),
    ],
)
def test_compiled_disc_sums_are_the_numpy_ones(make, h):
    rng = np.random.default_rng(31)
    P = make(rng)
    P = P - P.min(axis=0)
    fast = meanshift._DiscIndex(P, h, compiled=True)
    plain = meanshift._DiscIndex(P, h, compiled=False)
    Q = np.concatenate([P, P[:500] + rng.normal(0, 0.5, (min(500, len(P)), 2)), P[:50] + [h, 0.0]])
    Q = np.maximum(Q, 0.0)
    got, want = fast.sums(Q), plain.sums(Q)
    assert np.array_equal(got[:, 2:], want[:, 2:])  # the same samples in every disc
    # numpy's reduceat adds pairwise, the kernel in turn: the last bits of a sum differ
    assert np.allclose(got[:, :2], want[:, :2], rtol=1e-13, atol=1e-9)
    # and both count the samples within h as sklearn counts them
    d = plain.xy[None, :, :] - Q[::50, None, :]
    inside = d[:, :, 0] * d[:, :, 0] + d[:, :, 1] * d[:, :, 1] <= h * h
    assert np.array_equal(got[::50, 4], inside.sum(axis=1))
    assert np.array_equal(got[::50, 2:4], inside.astype(float) @ plain.vals[:, 2:4])


@needs_c
def test_compiled_and_numpy_mean_shift_agree(monkeypatch):
    rng = np.random.default_rng(32)
    X = dense_slow_pass_row(12000, rng) + UTM
    labels, centres = mean_shift(X, 2.0)
    monkeypatch.setattr(kernels, "LIB", None)
    ref_labels, ref_centres = mean_shift(X, 2.0)
    assert np.array_equal(labels, ref_labels)
    assert centres.shape == ref_centres.shape and np.abs(centres - ref_centres).max() < 1e-9


@needs_c
def test_the_compiled_kernel_reads_nothing_beyond_its_tables():
    """A query off the cloud (never a mean of its samples, but the kernel reads raw
    memory) sees no samples rather than whatever lies past the tables."""
    P = np.random.default_rng(33).uniform(0, 10, (500, 2))
    fast = meanshift._DiscIndex(P, 2.0, compiled=True)
    got = fast.sums(np.array([[500.0, 5.0], [-300.0, 5.0], [5.0, 5.0]]))
    assert got[0, 4] == 0 and got[1, 4] == 0
    assert got[2, 4] == np.sum(np.hypot(P[:, 0] - 5.0, P[:, 1] - 5.0) <= 2.0)


@needs_c
def test_compiled_sums_do_not_depend_on_the_query_order():
    """Many queries are sorted into cell order for the kernel and put back: each row is
    the query's own sums, bit for bit, as if it had been asked alone."""
    rng = np.random.default_rng(34)
    P = dense_slow_pass_row(6000, rng)
    P = P - P.min(axis=0)
    fast = meanshift._DiscIndex(P, 2.0, compiled=True)
    Q = np.concatenate([P[rng.permutation(len(P))[:2000]], P[:300] + rng.normal(0, 0.3, (300, 2))])
    Q = np.maximum(Q, 0.0)
    assert len(Q) >= meanshift._SORT_MIN_QUERIES
    got = fast.sums(Q)
    alone = np.concatenate([fast.sums(Q[i : i + 1]) for i in range(0, len(Q), 7)])
    assert got[::7].tobytes() == alone.tobytes()
    assert fast.sums(Q[::-1])[::-1].tobytes() == got.tobytes()


def _sums_in_the_kernels_order(ix: meanshift._DiscIndex, cx: float, cy: float) -> list:
    """One query's sums written out in Python floats (IEEE doubles, the same operations),
    in the order _kernels.c documents: the inner runs strip by strip, then the lower and
    the upper band's samples inside, each added in turn; (inner + lower) + upper."""
    h, h2, s, eps, inv_t = ix.h, ix.h2, ix.s, ix.eps, 1.0 / ix.t
    inner, low, up = [0.0] * 5, [0.0] * 5, [0.0] * 5
    j0 = math.floor((cx - h - eps) / s) + ix.pad
    cyt = cy * inv_t + float(ix.K)
    for j in range(j0, j0 + ix.ncol):
        if j < 0 or j >= ix.lo.size or ix.empty[j]:
            continue
        u = cx - float(j - ix.pad) * s
        dxn = max(max(u - (s + eps), -u - eps), 0.0)
        dxf = max(u, s - u) + eps
        a_max = -1.0 if dxn > h else math.sqrt(max(h2 - dxn * dxn, 0.0)) * inv_t + eps * inv_t
        a_min = math.sqrt(max(h2 - dxf * dxf, 0.0)) * inv_t - eps * inv_t
        lo, hi, off = int(ix.lo[j]), int(ix.hi[j]), int(ix.off[j])
        r_in0 = min(max(math.ceil(cyt - a_min), lo), hi)
        r_in1 = min(max(int(cyt + a_min), r_in0), hi)
        r_out0 = min(max(int(cyt - a_max), lo), r_in0)
        r_out1 = min(max(int(cyt + a_max) + 1, r_in1), hi)
        ia, ib, ic, idd = (int(ix.cs[r + off]) for r in (r_out0, r_in0, r_in1, r_out1))
        for k in range(5):
            inner[k] += float(ix.pre[ic, k]) - float(ix.pre[ib, k])
        for acc, (a, b) in ((low, (ia, ib)), (up, (ic, idd))):
            for i in range(a, b):
                dx, dy = float(ix.xy[i, 0]) - cx, float(ix.xy[i, 1]) - cy
                if dx * dx + dy * dy <= h2:
                    for k in range(5):
                        acc[k] += float(ix.vals[i, k])
    return [(inner[k] + low[k]) + up[k] for k in range(5)]


@needs_c
def test_compiled_sums_are_added_in_the_documented_order():
    """The messages follow the last bit of a mean (tests/test_same_messages.py): the
    kernel's floats are those of its documented order of additions, exactly."""
    rng = np.random.default_rng(35)
    P = dense_slow_pass_row(4000, rng)
    P = P - P.min(axis=0)
    fast = meanshift._DiscIndex(P, 2.0, compiled=True)
    Q = np.maximum(np.concatenate([P[:40], P[40:80] + rng.normal(0, 0.4, (40, 2))]), 0.0)
    got = fast.sums(Q)
    want = np.array([_sums_in_the_kernels_order(fast, float(x), float(y)) for x, y in Q])
    assert got.tobytes() == want.tobytes()


def test_merge_sorted_is_numpy_insert():
    rng = np.random.default_rng(36)
    keys = np.unique(rng.integers(0, 2**63, 3000, dtype=np.uint64))
    pick = rng.random(keys.size) < 0.3
    a, b = keys[~pick], keys[pick]
    at = np.searchsorted(a, b)
    assert np.array_equal(meanshift._merge_sorted(a, b, at), np.insert(a, at, b))
    assert np.array_equal(meanshift._merge_sorted(a[:0], b, at * 0), b)
