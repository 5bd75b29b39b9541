"""Each stall as a parked car sits in it: its front (the side that faces the path), the
direction of a car's axis in it, its width across that axis and its depth along it.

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
    fa, fb, inward, width, depth = _rectangle_frames(stalls, project)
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


def _rectangle_frames(stalls: StallMapUtm, project) -> tuple[np.ndarray, ...]:
    """Front corners, inward axis, width and depth of each stall's bounding rectangle, its
    side nearest the path taken as the front (on the side of the path where its centre
    lies)."""
    n = len(stalls)
    if n == 0:
        z2, z = np.zeros((0, 2)), np.zeros(0)
        return z2, z2.copy(), z2.copy(), z, z.copy()
    c = stalls.centers_m
    a = stalls.axis_long
    b = np.column_stack([-a[:, 1], a[:, 0]])
    half_l = (stalls.length_m / 2)[:, None]
    half_w = (stalls.width_m / 2)[:, None]
    # the four sides' midpoints: the ends (across the long axis) then the long sides
    cand = np.stack([c + a * half_l, c - a * half_l, c + b * half_w, c - b * half_w], axis=1)
    _, l_c = project(c[:, 0], c[:, 1])
    _, lft = project(cand[:, :, 0].ravel(), cand[:, :, 1].ravel())
    side = np.where(l_c >= 0, 1.0, -1.0)
    k = np.argmin(side[:, None] * lft.reshape(n, 4), axis=1)
    mid = cand[np.arange(n), k]
    inward = c - mid
    inward = inward / np.maximum(np.hypot(inward[:, 0], inward[:, 1]), 1e-9)[:, None]
    short = k < 2  # the front is an end, W across; the stall is L deep
    width = np.where(short, stalls.width_m, stalls.length_m).astype(float)
    depth = np.where(short, stalls.length_m, stalls.width_m).astype(float)
    half = np.column_stack([-inward[:, 1], inward[:, 0]]) * (width / 2)[:, None]
    return mid - half, mid + half, inward, width, depth
