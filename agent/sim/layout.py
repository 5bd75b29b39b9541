"""The accumulator a scene builder lays its world into: stalls, objects, curbs, movers.

Small reflectors are squares of their kind's size; a long reflector (hedge, wall, fence) is
laid as a chain of pieces (agent.sim.world explains why); a bush is a round crown's square.
"""

from __future__ import annotations

import numpy as np

from agent.sim.world import (
    KIND_BUSH,
    KIND_CAR,
    KIND_FENCE,
    KIND_HEDGE,
    KIND_HYDRANT,
    KIND_POLE,
    KIND_SIGN,
    KIND_TREE,
    KIND_WALL,
    Frame,
    Mover,
    Stall,
)

FOREVER = 1e12  # a parked car that stays the whole trip: present until this time

# Small reflectors: (side of the square the radar sees, mean RCS dBsm).
REFLECTORS = {
    KIND_POLE: (0.30, 8.0),  # metal light / utility pole
    KIND_HYDRANT: (0.35, 2.0),
    KIND_TREE: (0.40, 0.0),  # street-tree trunk
    KIND_SIGN: (0.08, 3.0),  # sign post
}
SMALL_RCS_SPREAD_DB = 1.5  # one pole or trunk against another of its kind

# Long reflectors, per piece: (thickness range m, mean RCS range dBsm of a piece seen square).
# A hedge: foliage backscatters ~-10 dB per m^2 of face over the 2-3 m^2 a piece shows at
# bumper height; a masonry or concrete wall is a strong, flat mirror; a fence from a board
# fence (weak) to a metal panel one (strong).
EXTENDED = {
    KIND_HEDGE: ((0.6, 1.5), (-4.0, 2.0)),
    KIND_WALL: ((0.20, 0.40), (12.0, 18.0)),
    KIND_FENCE: ((0.05, 0.15), (3.0, 10.0)),
}
# An SRR's tracker gates returns within a couple of metres into one object: a long face is
# reported as objects 2-3.5 m apart along it.
PIECE_M = (2.0, 3.5)
BUSH_RCS_DBSM = (-6.0, 0.0)  # a shrub's crown: a weak, diffuse reflector


class Layout:
    """Accumulates a scene's stalls, objects, curbs while the builders lay them out."""

    def __init__(self) -> None:
        self.stalls: list[Stall] = []
        self.rows: list[tuple] = []
        self.curbs: list[tuple[float, float, float, float]] = []
        self.movers: list[Mover] = []

    def curb(self, F: Frame, x0: float, y0: float, x1: float, y1: float) -> None:
        (ax, bx), (ay, by) = F.xy([x0, x1], [y0, y1])
        self.curbs.append((float(ax), float(ay), float(bx), float(by)))

    def reflector(self, F: Frame, kind: int, lx: float, ly: float, rng) -> None:
        size, rcs = REFLECTORS[kind]
        x, y = F.xy(lx, ly)
        h = float(F.heading(rng.uniform(0, np.pi / 2)))
        rcs = rcs + rng.normal(0.0, SMALL_RCS_SPREAD_DB)
        self.rows.append((float(x), float(y), h, size, size, kind, rcs, -FOREVER, FOREVER, -1))

    def car(self, x, y, h, length, width, rcs, t_on=-FOREVER, t_off=FOREVER, stall=-1) -> None:
        self.vehicle(KIND_CAR, x, y, h, length, width, rcs, t_on, t_off, stall)

    def vehicle(
        self, kind, x, y, h, length, width, rcs, t_on=-FOREVER, t_off=FOREVER, stall=-1
    ) -> None:
        self.rows.append(
            (float(x), float(y), float(h), length, width, int(kind), rcs, t_on, t_off, stall)
        )

    def extended(
        self,
        F: Frame,
        kind: int,
        x0: float,
        y0: float,
        x1: float,
        y1: float,
        rng,
        thickness_m: float | None = None,
    ) -> int:
        """A hedge, wall or fence along the local line from (x0, y0) to (x1, y1) (its centre
        line), laid as pieces of PIECE_M, each its own object; its thickness drawn from its
        kind's range unless given. Returns the number of pieces."""
        (t_lo, t_hi), (r_lo, r_hi) = EXTENDED[kind]
        thick = float(rng.uniform(t_lo, t_hi)) if thickness_m is None else float(thickness_m)
        rcs0 = float(rng.uniform(r_lo, r_hi))  # one hedge is denser than another
        length = float(np.hypot(x1 - x0, y1 - y0))
        if length < 0.5:
            return 0
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        h = float(F.heading(np.arctan2(uy, ux)))
        s, n = 0.0, 0
        while s < length - 0.3:
            piece = min(float(rng.uniform(*PIECE_M)), length - s)
            mid = s + piece / 2
            x, y = F.xy(x0 + ux * mid, y0 + uy * mid)
            rcs = rcs0 + float(rng.normal(0.0, 1.0))
            self.rows.append(
                (float(x), float(y), h, piece, thick, kind, rcs, -FOREVER, FOREVER, -1)
            )
            s += piece
            n += 1
        return n

    def bush(self, F: Frame, lx: float, ly: float, diameter_m: float, rng) -> None:
        x, y = F.xy(lx, ly)
        h = float(F.heading(rng.uniform(0, np.pi / 2)))
        rcs = float(rng.uniform(*BUSH_RCS_DBSM))
        d = float(diameter_m)
        self.rows.append((float(x), float(y), h, d, d, KIND_BUSH, rcs, -FOREVER, FOREVER, -1))

    def curbs_array(self) -> np.ndarray:
        if not self.curbs:
            return np.zeros((0, 2, 2))
        return np.array(self.curbs, float).reshape(-1, 2, 2)
