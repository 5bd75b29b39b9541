"""Points bucketed in square cells, for "which of these points lie in this box": a town's
stall map holds tens of thousands of stalls and a segment passes a few dozen, so the
detector asks the grid for the stalls near a segment's path instead of projecting them all.

Built once per map (a sort); a query touches the occupied cells (k <= n) with array
operations and returns the points of those cells that lie in the box, in index order.
"""

from __future__ import annotations

import numpy as np

CELL_M = 50.0  # about a lot's aisle: a segment's box covers few cells, a cell few stalls


class PointGrid:
    def __init__(self, xy: np.ndarray, cell_m: float = CELL_M):
        xy = np.asarray(xy, float).reshape(-1, 2)
        self.xy = xy
        self.cell_m = float(cell_m)
        finite = np.isfinite(xy).all(axis=1)
        ij = np.zeros((len(xy), 2), np.int64)
        ij[finite] = np.floor(xy[finite] / self.cell_m).astype(np.int64)
        idx = np.flatnonzero(finite)
        order = np.lexsort((idx, ij[idx, 1], ij[idx, 0]))  # by cell, then index
        self._members = idx[order]
        cells = ij[self._members]
        new = np.ones(len(cells), bool)
        new[1:] = (cells[1:] != cells[:-1]).any(axis=1)
        self._starts = np.flatnonzero(new)
        self._ends = np.append(self._starts[1:], len(cells))
        self._cells = cells[self._starts]  # (k, 2) the occupied cells

    def in_box(self, lo_xy, hi_xy) -> np.ndarray:
        """Indices (ascending) of the points with lo <= xy <= hi in both coordinates."""
        lo = np.asarray(lo_xy, float)
        hi = np.asarray(hi_xy, float)
        if not len(self._cells) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            return np.flatnonzero(
                (self.xy >= lo).all(axis=1) & (self.xy <= hi).all(axis=1)
            )  # an unbounded box: every point is looked at
        c_lo = np.floor(lo / self.cell_m)
        c_hi = np.floor(hi / self.cell_m)
        hit = np.flatnonzero(((self._cells >= c_lo) & (self._cells <= c_hi)).all(axis=1))
        if not hit.size:
            return np.empty(0, np.int64)
        lens = self._ends[hit] - self._starts[hit]
        # the members of the hit cells, gathered without a Python loop
        offs = np.repeat(self._starts[hit] - np.cumsum(lens) + lens, lens) + np.arange(lens.sum())
        cand = self._members[offs]
        p = self.xy[cand]
        keep = (p >= lo).all(axis=1) & (p <= hi).all(axis=1)
        return np.sort(cand[keep])
