"""Per-cluster statistics from one sort instead of one numpy call per cluster.

A slow pass gives ~80 clusters a side and each wants a few percentiles of its points: ~300
``np.percentile`` calls at ~50 us of overhead each, and one boolean mask over all points per
cluster to pick its members. Here the members come from one stable sort of the labels, and
the percentiles of every group from one lexsort, with numpy's own arithmetic (its default
"linear" method step by step), so the numbers are the same floats.
"""

from __future__ import annotations

import numpy as np


def groups(labels: np.ndarray, n: int) -> list[np.ndarray]:
    """For k in 0..n-1 the indices where ``labels == k``, ascending: what
    ``np.flatnonzero(labels == k)`` gives, from one stable sort instead of n passes over
    all the points."""
    order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[order], np.arange(n + 1))
    return [order[starts[k] : starts[k + 1]] for k in range(n)]


def run_positions(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Runs of ``counts[i]`` items laid end to end: for every item its run ``i`` and its
    place ``j`` in that run (0 .. counts[i] - 1), without a loop over the runs."""
    counts = np.asarray(counts, np.int64)
    run = np.repeat(np.arange(counts.size), counts)
    return run, np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)


def percentile_sorted(v: np.ndarray, q: float) -> float:
    """``float(np.percentile(v, q))`` for ``v`` sorted ascending: numpy's default method -
    virtual index (n - 1) q / 100, and its _lerp, which interpolates from the upper
    neighbour when the fraction is >= 0.5 - so the same float."""
    n = v.size
    if n == 0:
        return float(np.percentile(v, q))  # numpy's own behaviour for an empty array
    virt = (n - 1) * (q / 100)
    i = min(max(int(np.floor(virt)), 0), n - 1)
    t = virt - i
    lo = float(v[i])
    hi = float(v[min(i + 1, n - 1)])
    d = hi - lo
    return hi - d * (1 - t) if t >= 0.5 else lo + d * t


def percentiles(values: np.ndarray, members: list[np.ndarray], qs) -> np.ndarray:
    """(len(members), len(qs)): ``np.percentile(values[m], qs)`` for each member list m,
    the same floats; NaN for an empty one."""
    qs = np.atleast_1d(np.asarray(qs, float))
    k = len(members)
    out = np.full((k, qs.size), np.nan)
    sizes = np.fromiter((m.size for m in members), np.int64, k)
    if k == 0 or sizes.sum() == 0:
        return out
    idx = np.concatenate(members)
    gid = np.repeat(np.arange(k), sizes)
    v = np.asarray(values, float)[idx]
    v = v[np.lexsort((v, gid))]  # ascending within each group
    start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    ok = sizes > 0
    n, s0 = sizes[ok], start[ok]
    for j, q in enumerate(qs):
        virt = (n - 1) * (q / 100)  # numpy: (n - 1) * (q / 100), "linear"
        prev = np.floor(virt).astype(np.int64)
        nxt = prev + 1
        top = virt >= n - 1  # numpy takes the last value there
        prev[top] = n[top] - 1
        nxt[top] = n[top] - 1
        gamma = virt - prev
        a, b = v[s0 + prev], v[s0 + nxt]
        d = b - a
        r = a + d * gamma
        hi = gamma >= 0.5
        r[hi] = b[hi] - d[hi] * (1 - gamma[hi])
        out[ok, j] = r
    return out
