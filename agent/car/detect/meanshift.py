"""Flat-kernel mean-shift, the same clustering as scikit-learn's, many times faster.

What scikit-learn's ``MeanShift(bandwidth=h, bin_seeding=False, cluster_all=True)`` does
(sklearn/cluster/_mean_shift.py, 1.4-1.9):

1. A seed starts at every sample (or where the caller's ``seeds`` are). Each seed
   repeatedly moves to the mean of the samples within distance ``h`` of it (a tree radius
   query, ``squared distance <= h**2``), and stops once a move was ``<= 1e-3 * h`` or
   after ``max_iter`` (300) moves. Its result is the last mean and its *intensity*, the
   number of samples that mean was taken over.
2. Results are kept in a dict keyed by the exact centre, sorted by (intensity, centre)
   descending, and walked in that order: a centre within ``h`` of one already kept is
   dropped (near-duplicate suppression).
3. Every sample is labelled with its nearest kept centre.

Why sklearn is slow: one Python-level radius query and ``np.mean`` per seed per iteration,
n seeds times ~20-50 iterations; about 4 ms per seed here (10,000 points: ~40 s).

Why this is fast while giving the same answer:

- All seeds move together, as arrays: one vectorised disc-sum query per iteration.
- With a flat kernel the next position of a seed depends only on the *set* of samples
  within ``h`` of it. Two seeds that see the same set this iteration land on the same
  mean, and from then on follow identical trajectories; only the stop test of *this*
  move (which compares the new mean with each seed's own old position) can differ, and it
  is applied per seed before merging. So merged seeds give exactly the results sklearn
  gets from each of them, and the number of live seeds collapses to about the number of
  modes within a few iterations. Set identity is tested exactly, without comparing sets:
  every sample carries two random integer weights (stored as float64 below 2**53 / n, so
  every sum of them is exact whatever the summation order) and two sets are the same if
  their counts and both weight sums are equal (a false match has probability ~1e-22).
- Disc sums without visiting every sample in the disc: samples are bucketed into strips
  of width ``h/4``, and each strip into cells of height ``h/128``, sorted by cell, with
  prefix sums of (x, y, weights, 1). For one strip the cells that lie entirely inside the
  disc (whatever x in the strip) form one contiguous run, summed in O(1) from the prefix
  sums; only the cells that the circle's edge may cross are visited sample by sample with
  the exact test. Per strip only the cells between its lowest and highest sample exist, so
  memory follows the samples, not their bounding box.
- The nearly 1-D shape of a row: the cloud is turned so that its long axis is the strips'
  direction. A disc on a row then meets the row in a few strips across it, most of each
  strip's run is wholly inside the disc, and strips beyond the row's depth are empty and
  skipped before any arithmetic.
- Queries go in chunks of ~1000 so that the temporaries stay in the CPU cache (4x faster
  than one big vectorised pass at 50,000 seeds).
- The same disc sums in C (agent/car/detect/_kernels.c through agent.car.detect.kernels): in numpy
  ~80 % of the time goes to gathering the boundary band's samples into temporaries; the
  kernel reads each once from the sorted arrays. 3-5x faster on a slow pass's dense rows;
  where the extension could not be built the numpy version runs.

Measured with the numpy sums (two rows of parked cars at a constant density, h = 2 m, one
core): 1,000 points 0.013 s against 5 s for sklearn; 10,000 points 0.054 s against 55 s
(x1000); 50,000 points 0.25 s against ~320 s (sklearn extrapolated from 400 of its seeds;
x1300). A 1 mph pass's 50,000 points (~1,300 in a disc): 1.6 s numpy, 0.35 s compiled.

Differences from sklearn are at the level of float rounding only: coordinates are shifted
to a local origin (better conditioned sums), and sums are summed in another order, so a
centre can differ from sklearn's by ~1e-9 m and a sample lying within that of a disc's edge
could be counted differently. On random data the clusterings agree exactly.
"""

from __future__ import annotations

import numpy as np

from agent.car.detect import kernels
from agent.model.native import cKDTree  # scipy.spatial.cKDTree, without scipy.spatial's __init__

_STRIP_DIV = 4  # strip width h / 4
# Cell height h / 128 to start with. The samples in a strip's cells that the disc's edge may
# cross are tested one by one, and a cell's height adds two cells' worth of samples per strip
# to that band: on a slow pass's dense rows (~1,000 samples in a disc) h / 16 made the band
# ~120 samples a disc and most of the time. Finer cells cost table memory and cache (a cell
# per t along each strip's occupied extent), so the cells are coarsened (x2 at a time) until
# there are at most _MAX_CELLS_PER_POINT per sample: dense rows keep h / 64 - h / 128, a
# sparse, sprawling cloud ends where h / 16 had it. Any height gives the same neighbour sets.
_CELL_DIV = 128
_MAX_CELLS_PER_POINT = 4  # beyond this many cells per sample, coarser cells (see _CELL_DIV)
_QUERY_CHUNK = 1024  # query points per vectorised pass: temporaries stay in the CPU cache
_SORT_MIN_QUERIES = 256  # fewer queries than this go unsorted (the sort would cost more)
_CAND_CHUNK = 1 << 20  # boundary-band samples per vectorised pass (bounds memory)


def _segment_sums(owner: np.ndarray, vals: np.ndarray, m: int) -> np.ndarray:
    """Sums of ``vals`` rows grouped by ``owner`` (sorted ascending) -> (m, ...)."""
    out = np.zeros((m,) + vals.shape[1:])
    if owner.size:
        starts = np.concatenate([[0], np.flatnonzero(owner[1:] != owner[:-1]) + 1])
        out[owner[starts]] = np.add.reduceat(vals, starts, axis=0)
    return out


class _DiscIndex:
    """Exact sums over the samples within ``h`` of many query points at once.

    ``P`` must be >= 0 (shifted to a local origin)."""

    def __init__(self, P: np.ndarray, h: float, compiled: bool | None = None):
        n = P.shape[0]
        self.h = h
        self.h2 = h * h  # sklearn compares squared distances with bandwidth**2
        self.s = s = h / _STRIP_DIV
        t = h / _CELL_DIV
        # Margins that make the cell classification conservative against rounding in the
        # floor() bucketing: they only add candidates, each of which gets the exact test.
        self.eps = 1e-6 * max(1.0, h)
        ix = np.floor(P[:, 0] / s).astype(np.int64)
        nx = int(ix.max()) + 1
        # The cell height: the finest whose table stays within _MAX_CELLS_PER_POINT, found
        # from each strip's lowest and highest y (floor is monotone, so a strip's lowest and
        # highest cell are those of its extreme samples) without sorting for each try.
        by_x = np.argsort(ix, kind="stable")
        first = np.searchsorted(ix[by_x], np.arange(nx))
        used = np.unique(ix)
        first = first[used]
        y_lo = np.minimum.reduceat(P[by_x, 1], first)
        y_hi = np.maximum.reduceat(P[by_x, 1], first)
        while True:
            cells = np.floor(y_hi / t).astype(np.int64) - np.floor(y_lo / t).astype(np.int64) + 1
            if int(cells.sum()) <= _MAX_CELLS_PER_POINT * n + 4096:
                break
            t *= 2.0  # a sprawling cloud: coarser cells, same exact answer
        while True:  # one pass (the loop guards the bound with the cells as built)
            iy = np.floor(P[:, 1] / t).astype(np.int64)
            order = np.lexsort((iy, ix))
            ixs, iys = ix[order], iy[order]
            strip_start = np.searchsorted(ixs, np.arange(nx + 1))
            nonempty = strip_start[1:] > strip_start[:-1]
            y0 = np.zeros(nx, np.int64)
            y1 = np.full(nx, -1, np.int64)
            y0[nonempty] = iys[strip_start[:-1][nonempty]]
            y1[nonempty] = iys[strip_start[1:][nonempty] - 1]
            ny = y1 - y0 + 1  # 0 for an empty strip
            if int(ny.sum()) <= _MAX_CELLS_PER_POINT * n + 4096:
                break
            t *= 2.0  # a sprawling cloud: coarser cells, same exact answer
        self.t = t
        self.y_cells = float(np.ceil(P[:, 1].max() / t) + 2)  # cells along a strip, at most
        # Strip j owns global cell ids base[j] .. base[j] + ny[j] - 1, plus one spare id so
        # that cs[base[j] + ny[j]] is the strip's end.
        base = np.concatenate([[0], np.cumsum(ny + 1)[:-1]])
        g = base[ixs] + (iys - y0[ixs])
        ncell = int((ny + 1).sum())
        self.cs = np.concatenate([[0], np.cumsum(np.bincount(g, minlength=ncell))])
        # Per strip, for a query's cell number r (offset by K so that it is positive and
        # truncation is floor()): its cells are clip(r, lo, hi) + off in ``cs``. The table
        # is padded with empty strips so that every strip a disc can reach has a row.
        self.K = K = int(np.ceil((h + 1.0) / t)) + 2
        self.ncol = ncol = 2 * _STRIP_DIV + 2
        self.pad = pad = ncol + 1
        lo = np.full(nx + 2 * pad, K, np.int64)
        hi = lo.copy()
        off = np.zeros(nx + 2 * pad, np.int64)
        lo[pad : pad + nx] = y0 + K
        hi[pad : pad + nx] = y0 + K + ny
        off[pad : pad + nx] = base - (y0 + K)
        off[:pad] = -K  # empty: clip(r, K, K) - K = 0, an empty run at cs[0]
        off[pad + nx :] = -K
        self.lo, self.hi, self.off = lo, hi, off
        self.empty = hi == lo
        self.xy = np.ascontiguousarray(P[order])
        # Identity weights: integers < 2**53 / n, so any sum of them is exact in float64.
        rng = np.random.default_rng(0x5EED)
        wmax = float(2 ** (52 - int(np.ceil(np.log2(n + 1)))))
        w = np.floor(rng.random((n, 2)) * wmax)
        # x, y, w1, w2, 1 in sorted order, and their prefix sums (the 1s count)
        self.vals = np.column_stack([self.xy, w, np.ones(n)])
        self.pre = np.concatenate([np.zeros((1, 5)), np.cumsum(self.vals, axis=0)])
        # compiled: None = the C kernel where it was built, True = it must be, False = numpy
        lib = kernels.LIB
        if compiled and lib is None:
            raise RuntimeError("the compiled kernels (agent.car.detect._kernels) are not built")
        self.kernel = None if compiled is False or lib is None else lib.parkagent_disc_sums
        if self.kernel is not None:
            # C-contiguous copies the kernel reads through raw pointers (kept alive here)
            self._keep = [
                np.ascontiguousarray(a, dtype=dt)
                for a, dt in (
                    (self.xy, np.float64),
                    (w, np.int64),  # integers: exact as int64
                    (self.pre, np.float64),
                    (self.cs, np.int64),
                    (self.lo, np.int64),
                    (self.hi, np.int64),
                    (self.off, np.int64),
                    (self.empty, np.uint8),
                )
            ]
            self._tables = [a.ctypes.data for a in self._keep]

    def sums(self, C: np.ndarray) -> np.ndarray:
        """For each query point, sums (m, 5) over its disc of (x, y, w1, w2, 1)."""
        m = C.shape[0]
        tot = np.empty((m, 5))
        if self.kernel is not None and m:
            # The queries in cell order (strip by strip, along each): consecutive queries
            # read the same cells and strips while they are in the cache. A query's sums
            # are its own, whatever the order.
            o = None
            if m >= _SORT_MIN_QUERIES:
                o = np.argsort(np.floor(C[:, 0] / self.s) * self.y_cells + C[:, 1] / self.t)
                C = C[o]
            Cc = np.ascontiguousarray(C, dtype=np.float64)
            scratch = np.empty(2 * self.xy.shape[0] + 4 * self.ncol, np.int64)  # see _kernels.c
            self.kernel(
                m,
                Cc.ctypes.data,
                *self._tables,
                self.lo.size,
                self.h,
                self.h2,
                self.s,
                1.0 / self.t,
                self.eps,
                float(self.K),
                self.pad,
                self.ncol,
                self.xy.shape[0],
                scratch.ctypes.data,
                tot.ctypes.data,
            )
            if o is not None:
                out = np.empty_like(tot)
                out[o] = tot
                return out
            return tot
        for a in range(0, m, _QUERY_CHUNK):
            tot[a : a + _QUERY_CHUNK] = self._sums(C[a : a + _QUERY_CHUNK])
        return tot

    def _sums(self, C: np.ndarray) -> np.ndarray:
        h2, s, eps = self.h2, self.s, self.eps
        inv_t = 1.0 / self.t
        m = C.shape[0]
        cx = C[:, 0]
        ncol = self.ncol
        # The strips a disc can reach (ncol of them from the one holding cx - h), kept
        # where they hold samples; strip numbers shifted by the table's padding.
        j0 = np.floor((cx - self.h - eps) / s).astype(np.int64) + self.pad
        J = j0[:, None] + np.arange(ncol)
        ntab = self.empty.size  # beyond the table (a query off the cloud): no samples
        inside = (J >= 0) & np.less(J, ntab)
        flat = np.flatnonzero(inside & ~self.empty[np.clip(J, 0, ntab - 1)])
        qi = flat // ncol  # ascending
        j = J.ravel()[flat]
        u = cx[qi] - (j - self.pad) * s  # the query's x from the strip's left edge
        # nearest and farthest x of the strip from the query, widened by eps
        dxn = np.maximum(np.maximum(u - (s + eps), -u - eps), 0.0)
        dxf = np.maximum(u, s - u) + eps
        # the disc's half-height over the strip: at least a_min, at most a_max (in cells);
        # a strip beyond the disc's reach gets a_max < 0 and so no cells
        a_max = np.sqrt(np.maximum(h2 - dxn * dxn, 0.0)) * inv_t + eps * inv_t
        a_max[dxn > self.h] = -1.0
        a_min = np.sqrt(np.maximum(h2 - dxf * dxf, 0.0)) * inv_t - eps * inv_t
        cyt = (C[:, 1] * inv_t + self.K)[qi]
        lo = self.lo[j]
        hi = self.hi[j]
        off = self.off[j]
        # Cells [r_in0, r_in1) lie wholly inside the disc; [r_out0, r_out1) may touch it.
        r_in0 = np.minimum(np.maximum(np.ceil(cyt - a_min).astype(np.int64), lo), hi)
        r_in1 = np.minimum(np.maximum((cyt + a_min).astype(np.int64), r_in0), hi)
        r_out0 = np.minimum(np.maximum((cyt - a_max).astype(np.int64), lo), r_in0)
        r_out1 = np.minimum(np.maximum((cyt + a_max).astype(np.int64) + 1, r_in1), hi)
        cs = self.cs
        ia = cs[r_out0 + off]
        ib = cs[r_in0 + off]
        ic = cs[r_in1 + off]
        idd = cs[r_out1 + off]
        tot = _segment_sums(qi, np.take(self.pre, ic, axis=0) - np.take(self.pre, ib, axis=0), m)

        # The boundary band, sample by sample with the exact test: the runs below and
        # above the inner cells of each strip.
        for st, en in ((ia, ib), (ic, idd)):
            ln = en - st
            keep = np.flatnonzero(ln)
            if keep.size == 0:
                continue
            st, ln, ow = st[keep], ln[keep], qi[keep]
            ends = np.cumsum(ln)
            total = int(ends[-1])
            a = 0
            k0 = 0
            while a < total:
                # whole runs only, about _CAND_CHUNK samples at a time
                k1 = max(int(np.searchsorted(ends, a + _CAND_CHUNK, side="right")), k0 + 1)
                s_, l_, o_ = st[k0:k1], ln[k0:k1], ow[k0:k1]
                b = int(ends[k1 - 1])
                idx = np.repeat(s_ - (ends[k0:k1] - l_ - a), l_) + np.arange(b - a)
                own = np.repeat(o_, l_)
                d = np.take(self.xy, idx, axis=0) - np.take(C, own, axis=0)
                inside = np.flatnonzero(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= h2)
                tot += _segment_sums(own[inside], np.take(self.vals, idx[inside], axis=0), m)
                a = b
                k0 = k1
        return tot


def mean_shift(
    X: np.ndarray, bandwidth: float, seeds: np.ndarray | None = None, max_iter: int = 300
) -> tuple[np.ndarray, np.ndarray]:
    """Flat-kernel mean-shift of 2-D points, seeded at every point or at ``seeds`` (k, 2).

    Returns ``(labels (n,), centers (k, 2))``: the clustering of
    ``sklearn.cluster.MeanShift(bandwidth=bandwidth, seeds=seeds, bin_seeding=False,
    cluster_all=True, max_iter=max_iter)``, centres in its order (by intensity, descending).
    """
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 2:
        raise ValueError(f"X must have shape (n, 2), not {X.shape}")
    h = float(bandwidth)
    if not (h > 0 and np.isfinite(h)):
        raise ValueError(f"bandwidth must be a positive number, not {bandwidth!r}")
    n = X.shape[0]
    if n == 0:
        return np.empty(0, np.int64), np.empty((0, 2))
    if not np.isfinite(X).all():
        raise ValueError("X must be finite")
    # Work in a local frame: shifted to the cloud's corner (well-conditioned sums) and
    # turned so that the cloud's long axis is the y axis. A parking row is long and thin;
    # with the strips across it, most of a disc's strips are short runs of cells wholly
    # inside the disc and empty strips are skipped. A rotation keeps every distance (to
    # ~1e-15 relative), so the neighbour sets are the same.
    mid = X.mean(axis=0)
    major = np.array([1.0, 0.0])
    if n > 2:
        evals, evecs = np.linalg.eigh(np.cov((X - mid).T))
        major = evecs[:, int(np.argmax(evals))]
    Q = np.array([[major[1], major[0]], [-major[0], major[1]]])  # columns: local x, local y
    R = (X - mid) @ Q
    corner = R.min(axis=0)
    P = R - corner
    index = _DiscIndex(P, h)
    start = P
    if seeds is not None:
        seeds = np.asarray(seeds, dtype=np.float64)
        if seeds.ndim != 2 or seeds.shape[1] != 2 or not np.isfinite(seeds).all():
            raise ValueError(f"seeds must be finite and of shape (k, 2), not {seeds.shape}")
        start = (seeds - mid) @ Q - corner  # the samples' local frame

    found = _climb(start, index, h, max_iter, merge_across=True)
    if found is None:  # a trajectory ran long: redo it plainly (see _climb)
        found = _climb(start, index, h, max_iter, merge_across=False)
    centers, intensity = found
    if centers.shape[0] == 0:  # as sklearn: seeds none of whose discs holds a sample
        raise ValueError(f"no sample within bandwidth={h} of any seed")
    # sklearn's dict: one entry per distinct centre.
    o = np.lexsort((centers[:, 1], centers[:, 0]))
    centers, intensity = centers[o], intensity[o]
    first = np.concatenate([[True], (np.diff(centers, axis=0) != 0).any(axis=1)])
    centers, intensity = centers[first], intensity[first]
    centers_xy = (centers + corner) @ Q.T + mid
    # Sorted by (intensity, centre tuple) descending, as sklearn sorts its dict items; the
    # tuple is compared in the caller's coordinates.
    order = np.lexsort((centers_xy[:, 1], centers_xy[:, 0], intensity))[::-1]
    centers, centers_xy = centers[order], centers_xy[order]
    unique = np.ones(len(centers), dtype=bool)
    for i, nbrs in enumerate(cKDTree(centers).query_ball_point(centers, r=h)):
        if unique[i]:
            unique[nbrs] = False
            unique[i] = True
    # a sample belongs to its nearest centre
    _, labels = cKDTree(centers[unique]).query(P, k=1)
    return labels.astype(np.int64), centers_xy[unique]


# Odd 64-bit multipliers that fold (count, weight sum 1, weight sum 2) into one key.
_K1 = np.uint64(0x9E3779B97F4A7C15)
_K2 = np.uint64(0xC2B2AE3D27D4EB4F)


def _merge_sorted(a: np.ndarray, b: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Sorted ``a`` with the sorted ``b`` (none of them in ``a``) inserted, ``at`` being
    ``np.searchsorted(a, b)``: ``np.insert``'s result, a few times faster on long arrays."""
    out = np.empty(a.size + b.size, a.dtype)
    slot = at + np.arange(b.size)
    keep = np.ones(out.size, dtype=bool)
    keep[slot] = False
    out[slot] = b
    out[keep] = a
    return out


def _climb(
    start: np.ndarray, index: _DiscIndex, h: float, max_iter: int, merge_across: bool
) -> tuple[np.ndarray, np.ndarray] | None:
    """Moves every seed (``start``) to convergence; returns every (centre, intensity)
    reached.

    Seeds merge when they see the same sample set: in the same iteration (they land on
    the same mean), and - with ``merge_across`` - with a set some seed saw in an earlier
    iteration and moved on from: from that mean on, the trajectory is already being
    followed. The only thing that can differ for a late-comer is where ``max_iter`` cuts
    it off: a seed dropped at iteration k would have run the same remaining path, which is
    no longer than the last iteration E reached, so its cut-off can matter only if
    k + E > max_iter. Then the caller runs again without merging across iterations.

    Sets are compared by a 64-bit key folded from the exact count and weight sums: a false
    match needs a 64-bit collision among the ~1e5 sets of a large run (~1e-9).
    """
    stop_thresh = 1e-3 * h  # sklearn: stop once a move is <= 1e-3 * bandwidth
    seen = np.empty(0, np.uint64)  # sorted keys of sets that some seed moved on from
    pos = start  # (seeds at one place see the same set: merged after the first move)
    found_c: list[np.ndarray] = []
    found_n: list[np.ndarray] = []
    last_drop = 0
    it = 0
    for it in range(max_iter + 1):
        tot = index.sums(pos)
        cnt = tot[:, 4]
        live = cnt > 0  # sklearn drops a seed with an empty disc (cannot happen from samples)
        with np.errstate(invalid="ignore", divide="ignore"):
            new = tot[:, :2] / cnt[:, None]
        d = new - pos
        shift = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
        stop = live & ((shift <= stop_thresh) | (it == max_iter))
        found_c.append(new[stop])
        found_n.append(cnt[stop])
        go = np.flatnonzero(live & ~stop)
        if go.size == 0:
            break
        with np.errstate(over="ignore"):
            key = (
                tot[go, 2].astype(np.uint64) * _K1
                + tot[go, 3].astype(np.uint64) * _K2
                + cnt[go].astype(np.uint64)
            )
        # same set: same next position; keep the first seed of each key
        order = np.argsort(key, kind="stable")
        key = key[order]
        first = np.concatenate([[True], key[1:] != key[:-1]])
        key, go = key[first], go[order[first]]
        if merge_across:
            at = np.searchsorted(seen, key)  # where each key is, or would go, in seen
            if seen.size:
                fresh = seen[np.minimum(at, seen.size - 1)] != key
                if not fresh.all():
                    last_drop = it
                key, go, at = key[fresh], go[fresh], at[fresh]
                if go.size == 0:
                    break
            seen = _merge_sorted(seen, key, at)
        moving = np.zeros(new.shape[0], dtype=bool)
        moving[go] = True  # the seeds in their order: a mask, not a sort of go
        pos = new[moving]
    if merge_across and last_drop + it > max_iter:
        return None
    return np.concatenate(found_c), np.concatenate(found_n)
