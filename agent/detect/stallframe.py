"""The stalls seen from the path: each stall as a parked car sits in it (its front, the
side that faces the path; the direction of a car's axis in it; its width across that axis
and its depth along it), and the stalls in the path frame (their extents along the path,
their fronts' distance, which lie behind others, how their rows meet the path).

A perpendicular or parallel stall is a rectangle and its bounding rectangle is itself. An
angled stall is a parallelogram: its sides run along the cars' axes, slanted to the aisle,
and its bounding rectangle reaches into both neighbours; measured along the aisle it spans
its front edge plus the slant of its sides, about twice the row's pitch. Only its front
edge tiles the row, and only its sides tell where a car in it stands.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agent.detect.pathframe import PathFrame
from agent.io.stallmap import StallMapUtm

# A quadrilateral's front or sides shorter than this are not a stall's (a sliver, a
# drawing error): such a stall keeps its bounding rectangle's frame.
_MIN_SIDE_M = 0.5


@dataclass
class StallFrames:
    """Per stall (n rows): the front's corners (n, 2) each, its midpoint, the unit vector
    into the stall along a car's axis, the width across that axis and the depth along it
    (m)."""

    front_a: np.ndarray
    front_b: np.ndarray
    mid: np.ndarray
    inward: np.ndarray
    width_m: np.ndarray
    depth_m: np.ndarray

    @property
    def across(self) -> np.ndarray:
        """Unit vectors across a car's axis (n, 2)."""
        return np.column_stack([-self.inward[:, 1], self.inward[:, 0]])


def stall_frames(
    stalls: StallMapUtm,
    project: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
) -> StallFrames:
    """The frames of all stalls; ``project``: world (x, y) -> (s, l) of the path frame.

    A four-cornered outline gives them directly: the side nearest the path is the front
    and the two next to it run along a car. Any other outline takes its bounding
    rectangle's side nearest the path as the front."""
    n = len(stalls)
    mid, inward, width, depth = rectangle_fronts(stalls, project)
    half = np.column_stack([-inward[:, 1], inward[:, 0]]) * (width / 2)[:, None]
    fa, fb = mid - half, mid + half
    quads = np.array([i for i, p in enumerate(stalls.polygons_m) if len(p) == 4], int)
    if quads.size:
        q = np.stack([np.asarray(stalls.polygons_m[i], float) for i in quads])  # (m, 4, 2)
        edge_mid = 0.5 * (q + np.roll(q, -1, axis=1))  # edge j runs from corner j to j + 1
        _, l_c = project(stalls.centers_m[quads, 0], stalls.centers_m[quads, 1])
        _, l_e = project(edge_mid[..., 0].ravel(), edge_mid[..., 1].ravel())
        side = np.where(l_c >= 0, 1.0, -1.0)
        j = np.argmin(side[:, None] * l_e.reshape(-1, 4), axis=1)
        r = np.arange(quads.size)
        a, b = q[r, j], q[r, (j + 1) % 4]  # the front's corners
        c, d = q[r, (j + 2) % 4], q[r, (j + 3) % 4]  # the back's, c behind b, d behind a
        axis = (c - b) + (d - a)
        axis_len = np.hypot(axis[:, 0], axis[:, 1])
        axis = axis / np.maximum(axis_len, 1e-9)[:, None]
        across = np.abs((b - a)[:, 0] * axis[:, 1] - (b - a)[:, 1] * axis[:, 0])
        along = 0.5 * (np.einsum("ij,ij->i", c - b, axis) + np.einsum("ij,ij->i", d - a, axis))
        ok = (axis_len > 1e-6) & (across > _MIN_SIDE_M) & (along > _MIN_SIDE_M)
        idx = quads[ok]
        fa[idx], fb[idx] = a[ok], b[ok]
        inward[idx] = axis[ok]
        width[idx], depth[idx] = across[ok], along[ok]
    mid = 0.5 * (fa + fb) if n else np.zeros((0, 2))
    return StallFrames(fa, fb, mid, inward, width, depth)


def rectangle_fronts(stalls: StallMapUtm, project) -> tuple[np.ndarray, ...]:
    """For each stall: the midpoint of its side that faces the path (n, 2), the unit vector
    from there into the stall (n, 2), that side's length (n,) and the stall's depth behind
    it (n,). A perpendicular stall faces the aisle with a short side, a parallel one with
    a long side: of the four side midpoints, the one nearest the path on the side of the
    path where the stall's centre lies. (With a large lateral GPS bias the biased path
    can run over a parallel stall's aisle half; the side is still the centre's.)"""
    n = len(stalls)
    mids = np.zeros((n, 2))
    inward = np.zeros((n, 2))
    front = np.zeros(n)
    depth = np.zeros(n)
    if n == 0:
        return mids, inward, front, depth
    _, l_c = project(stalls.centers_m[:, 0], stalls.centers_m[:, 1])
    side = np.where(l_c >= 0, 1.0, -1.0)
    # All stalls at once (one projection of 4 n points, not n of 4: a lot has hundreds of
    # stalls); per stall the same arithmetic as c + a L / 2, c - a L / 2, c + b W / 2, ...
    c = stalls.centers_m
    a = stalls.axis_long
    b = np.column_stack([-a[:, 1], a[:, 0]])
    L = stalls.length_m[:, None]
    W = stalls.width_m[:, None]
    cand = np.stack([c + a * L / 2, c - a * L / 2, c + b * W / 2, c - b * W / 2], axis=1)
    _, lft = project(cand[:, :, 0], cand[:, :, 1])
    k = np.argmin(side[:, None] * lft.reshape(n, 4), axis=1)
    mids = cand[np.arange(n), k]
    d = c - mids
    inward = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    short = k < 2  # the front is a short side (W across the aisle), the stall L deep
    front = np.where(short, stalls.width_m, stalls.length_m).astype(float)
    depth = np.where(short, stalls.length_m, stalls.width_m).astype(float)
    return mids, inward, front, depth


def hidden_behind(stalls: StallMapUtm, frame: PathFrame, fronts: np.ndarray) -> np.ndarray:
    """Stalls with another stall between them and the path (same side, overlapping along
    the path, its front nearer by more than 2 m): the cars in front hide them."""
    n = len(stalls)
    _, l_f = frame.project(fronts[:, 0], fronts[:, 1])
    _, l_c = frame.project(stalls.centers_m[:, 0], stalls.centers_m[:, 1])
    side = np.where(l_c >= 0, 1, -1)
    dist = side * l_f
    # every polygon's extent along the path from one projection of all their corners
    counts = np.array([len(p) for p in stalls.polygons_m], dtype=np.int64)
    corners = np.concatenate(stalls.polygons_m) if n else np.zeros((0, 2))
    s_all, _ = frame.project(corners[:, 0], corners[:, 1])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    lo = np.minimum.reduceat(s_all, starts) if n else np.zeros(0)
    hi = np.maximum.reduceat(s_all, starts) if n else np.zeros(0)
    # stall i is hidden by some j: the n x n comparisons of the per-stall loop, at once
    same = (side[None, :] == side[:, None]) & (dist[None, :] < dist[:, None] - 2.0)
    overlap = (np.minimum(hi[None, :], hi[:, None]) - np.maximum(lo[None, :], lo[:, None])) > (
        0.3 * (hi[:, None] - lo[:, None])
    )
    hidden = (same & overlap).any(axis=1)
    return hidden


@dataclass
class StallGeometry:
    """Stalls in the path frame."""

    side: np.ndarray  # (n,) +1 left, -1 right
    s0: np.ndarray  # (n,) extent along the path
    s1: np.ndarray
    front: np.ndarray  # (n,) |l| of the front line
    depth: np.ndarray  # (n,) the stall's depth behind its front
    hidden: np.ndarray | None = None  # (n,) behind another stall, seen from the path

    def hidden_mask(self) -> np.ndarray:
        return np.zeros(self.side.size, bool) if self.hidden is None else self.hidden

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.s0 + self.s1)

    @property
    def extent(self) -> np.ndarray:
        return self.s1 - self.s0


def stall_geometry(
    stalls: StallMapUtm, frame: PathFrame, face_depth_m: dict[int, float] | None = None
) -> StallGeometry:
    """The stalls in the path frame. Each one's extent along the row is where a car's
    returns lie along it: its cross-section at the depth (behind its front, m, per side of
    the path) where the row's faces are, ``face_depth_m`` (none given: its front). For a
    rectangle that is its front; an angled stall's slanted sides carry a car pulled in
    deep along the aisle by its depth over the slant's tangent, and its whole outline
    reaches a pitch or more past its front, into its neighbours."""
    n = len(stalls)
    s0 = np.zeros(n)
    s1 = np.zeros(n)
    mids, _, _, depth = rectangle_fronts(stalls, frame.project)
    _, lf = frame.project(mids[:, 0], mids[:, 1])
    _, lc = frame.project(stalls.centers_m[:, 0], stalls.centers_m[:, 1])
    side = np.where(lc >= 0, 1, -1)
    if n:
        sf = stall_frames(stalls, frame.project)
        back = sf.inward * sf.depth_m[:, None]
        ends = np.concatenate([sf.front_a, sf.front_b, sf.front_a + back, sf.front_b + back])
        s, l_ = frame.project(ends[:, 0], ends[:, 1])
        s, dist = s.reshape(4, n), l_.reshape(4, n) * side
        want = np.zeros(n)
        if face_depth_m:
            want = np.array([face_depth_m.get(int(sd), 0.0) for sd in side])
        # along each side edge (front corner -> back corner), where it is that deep
        cross = []
        for f, b in ((0, 2), (1, 3)):
            span = dist[b] - dist[f]
            t = np.clip(want / np.where(np.abs(span) > 1e-9, span, np.inf), 0.0, 1.0)
            cross.append(s[f] + t * (s[b] - s[f]))
        s0, s1 = np.minimum(*cross), np.maximum(*cross)
    hidden = hidden_behind(stalls, frame, mids)
    # signed: a front the biased path has crossed is a little negative
    return StallGeometry(side, s0, s1, side * lf, depth, hidden)


def row_angle_deg(stalls: StallMapUtm, geo: StallGeometry, frame: PathFrame) -> np.ndarray:
    """The angle (degrees, 0..90) between each stall's row and the path where the path
    passes it. The row's direction is the line to the nearest neighbouring stall of the
    same side (a row is a line of stalls, whatever their kind or angle), or for a stall
    alone the side it shows the path."""
    n = len(stalls)
    if n == 0:
        return np.zeros(0)
    c = stalls.centers_m
    _, inward, front, _ = rectangle_fronts(stalls, frame.project)
    row = np.column_stack([-inward[:, 1], inward[:, 0]])  # along the front
    d = c[None, :, :] - c[:, None, :]
    dist = np.hypot(d[..., 0], d[..., 1])
    same = geo.side[None, :] == geo.side[:, None]
    dist = np.where(same & (dist > 1e-6), dist, np.inf)
    j = np.argmin(dist, axis=1)
    near = dist[np.arange(n), j] <= 1.5 * np.maximum(front, 1.0)
    dn = d[np.arange(n), j]
    dn = dn / np.maximum(np.hypot(dn[:, 0], dn[:, 1]), 1e-9)[:, None]
    row = np.where(near[:, None], dn, row)
    tang = frame.tangent_at(geo.center)
    cosang = np.abs(np.sum(row * tang, axis=1))
    return np.degrees(np.arccos(np.clip(cosang, 0.0, 1.0)))
