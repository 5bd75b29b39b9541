"""Which stalls a parked vehicle takes, for a driver looking for a space: the scenes' truth.

The rule (decided here, for every scene and the fleet alike):

1. A vehicle is parked in the stall that holds the largest part of its footprint (its
   holder), and that stall is occupied while the vehicle is there, whatever the vehicle: a
   motorcycle occupies its stall as a car does (it is parked there; no car may park on it),
   and a long pickup overhanging the stall's end into the aisle occupies its stall only.
2. A vehicle over a line, or reaching into another stall with its overhang, also takes that
   other stall when what is left of it has no room for a car: no rectangle of ``ROOM_M``
   aligned with the stall fits in the part of the stall that no vehicle covers. A car 0.3 m
   over a line leaves its 2.6-2.75 m neighbour free; one 0.6 m over leaves 2.0-2.15 m and
   takes it (a driver will not squeeze a car in there); two cars each a little over from
   either side can take the stall between them; a box truck across two parallel stalls takes
   both. For a driver's purpose a car over a line thus occupies both stalls exactly when
   neither has room for a car.
3. A vehicle whose largest part lies in no mapped stall (a car of an unmapped row) holds
   none; it still takes a mapped stall by rule 2 when it leaves no room in it.

``settle_truth`` applies the rule to a world: each stall's occupied intervals become the
times a vehicle it holds is there or it has no room, and each vehicle's ``stall`` its holder.
"""

from __future__ import annotations

import numpy as np

from agent.lab.sim.world import Stall, StaticObjects, is_vehicle

# The room a driver needs to park a car in a stall (along the stall's long axis, across it):
# nose-in stalls: a 4.7 m sedan's length, and its 1.8 m body plus 0.4 m to open a door part
# way (the narrowest gap drivers take); kerbside stalls: the sedan plus 0.8 m to manoeuvre
# in, and its width plus a little.
ROOM_M = {
    "perpendicular": (4.7, 2.2),
    "angled": (4.7, 2.2),
    "parallel": (5.5, 2.0),
}
CELL_M = 0.1  # the raster a stall's free area is judged on: well below the 0.3 m that matter


def stall_axes(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, unit long axis, unit across axis) of a stall outline: the long axis along its
    longest edge (a car's axis in every kind of stall, a parallelogram's slanted sides too)."""
    poly = np.asarray(poly, float)
    edges = np.roll(poly, -1, axis=0) - poly
    k = int(np.argmax(np.hypot(edges[:, 0], edges[:, 1])))
    axis = edges[k] / np.hypot(*edges[k])
    return poly.mean(0), axis, np.array([-axis[1], axis[0]])


def _inside_convex(px: np.ndarray, py: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Points inside a convex polygon of either orientation (on the outline counts)."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    cross = (b[:, 0] - a[:, 0])[:, None] * (py[None, :] - a[:, 1][:, None]) - (b[:, 1] - a[:, 1])[
        :, None
    ] * (px[None, :] - a[:, 0][:, None])
    return np.all(cross >= -1e-9, axis=0) | np.all(cross <= 1e-9, axis=0)


def _in_rect(px, py, cx, cy, h, length, width) -> np.ndarray:
    c, s = np.cos(h), np.sin(h)
    dx, dy = px - cx, py - cy
    return (np.abs(c * dx + s * dy) <= length / 2) & (np.abs(-s * dx + c * dy) <= width / 2)


def _stall_grid(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    """World (x, y) of a raster in the stall's own axes and which cells lie inside it."""
    ctr, axis, across = stall_axes(poly)
    rel = poly - ctr
    a, c = rel @ axis, rel @ across
    ga = np.arange(a.min() + CELL_M / 2, a.max(), CELL_M)
    gc = np.arange(c.min() + CELL_M / 2, c.max(), CELL_M)
    A, C = np.meshgrid(ga, gc, indexing="ij")
    x = ctr[0] + A * axis[0] + C * across[0]
    y = ctr[1] + A * axis[1] + C * across[1]
    inside = _inside_convex(x.ravel(), y.ravel(), poly).reshape(A.shape)
    return x, y, inside, A.shape


def has_room(free: np.ndarray, kind: str) -> bool:
    """Does a rectangle of the kind's room fit in the free cells (stall axes: rows along the
    long axis, columns across)?"""
    na = int(round(ROOM_M[kind][0] / CELL_M))
    nc = int(round(ROOM_M[kind][1] / CELL_M))
    if free.shape[0] < na or free.shape[1] < nc:
        return False
    blocked = np.pad((~free).astype(np.int32), ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    win = blocked[na:, nc:] - blocked[:-na, nc:] - blocked[na:, :-nc] + blocked[:-na, :-nc]
    return bool((win == 0).any())


def stall_circles(stalls: list[Stall]) -> tuple[np.ndarray, np.ndarray]:
    """Each stall's centre (the mean of its corners) and the radius of its corners about it."""
    if not stalls:
        return np.zeros((0, 2)), np.zeros(0)
    ctr = np.array([st.polygon_m.mean(0) for st in stalls])
    r = np.array(
        [np.max(np.hypot(*(st.polygon_m - c).T)) for st, c in zip(stalls, ctr, strict=True)]
    )
    return ctr, r


def footprint_shares(
    objects: StaticObjects,
    stalls: list[Stall],
    i: int,
    circles: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """The share of vehicle ``i``'s footprint inside each stall (sampled on the raster).
    ``circles``: stall_circles(stalls), made once for many vehicles."""
    o = objects
    n_l = max(2, int(np.ceil(o.length_m[i] / CELL_M)))
    n_w = max(2, int(np.ceil(o.width_m[i] / CELL_M)))
    u = (np.arange(n_l) + 0.5) / n_l - 0.5
    v = (np.arange(n_w) + 0.5) / n_w - 0.5
    U, V = np.meshgrid(u * o.length_m[i], v * o.width_m[i], indexing="ij")
    c, s = np.cos(o.heading_rad[i]), np.sin(o.heading_rad[i])
    px = (o.cx_m[i] + c * U - s * V).ravel()
    py = (o.cy_m[i] + s * U + c * V).ravel()
    out = np.zeros(len(stalls))
    r_obj = 0.5 * np.hypot(o.length_m[i], o.width_m[i])
    ctr, r_st = circles if circles is not None else stall_circles(stalls)
    # only the stalls whose circle meets the vehicle's (a footprint's samples lie inside it)
    d = np.hypot(ctr[:, 0] - o.cx_m[i], ctr[:, 1] - o.cy_m[i]) if len(stalls) else np.zeros(0)
    for k in np.flatnonzero(d <= r_st + r_obj + 1e-6).tolist():
        out[k] = float(np.mean(_inside_convex(px, py, stalls[k].polygon_m)))
    return out


def _merge(spans: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for a, b in sorted(spans):
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def settle_truth(stalls: list[Stall], objects: StaticObjects) -> list[int]:
    """Applies the rule (module docstring) in place: every stall's ``occupied`` intervals and
    every vehicle's ``stall``. Returns the stalls taken at some time by a vehicle they do not
    hold (rule 2)."""
    o = objects
    veh = np.flatnonzero(is_vehicle(o.kind))
    if not stalls:
        o.stall[veh] = -1
        return []
    holder = np.full(len(o), -1, np.int64)
    touches: dict[int, list[int]] = {k: [] for k in range(len(stalls))}
    circles = stall_circles(stalls)
    for i in veh.tolist():
        share = footprint_shares(o, stalls, i, circles)
        # Its largest part: in the best stall, or outside every stall (an unmapped row).
        if share.max() > 0 and share.max() >= 1.0 - share.sum():
            holder[i] = int(np.argmax(share))
        for k in np.flatnonzero(share > 0).tolist():
            touches[k].append(i)
    o.stall[veh] = holder[veh]
    taken = []
    for k, st in enumerate(stalls):
        mine = [i for i in touches[k] if holder[i] == k]
        spans = [(float(o.t_on[i]), float(o.t_off[i])) for i in mine]
        others = [i for i in touches[k] if holder[i] != k]
        if others:
            x, y, inside, shape = _stall_grid(st.polygon_m)
            ev = sorted({float(o.t_on[i]) for i in others} | {float(o.t_off[i]) for i in others})
            blocked_spans = []
            for a, b in zip(ev[:-1], ev[1:], strict=True):
                t = 0.5 * (a + b)
                covered = np.zeros(shape, bool)
                for i in touches[k]:
                    if o.t_on[i] <= t < o.t_off[i]:
                        covered |= _in_rect(
                            x,
                            y,
                            o.cx_m[i],
                            o.cy_m[i],
                            o.heading_rad[i],
                            o.length_m[i],
                            o.width_m[i],
                        )
                if not has_room(inside & ~covered, st.kind):
                    blocked_spans.append((a, b))
            if blocked_spans:
                held = _merge(spans)
                if any(not any(ha <= a and b <= hb for ha, hb in held) for a, b in blocked_spans):
                    taken.append(k)
                spans += blocked_spans
        st.occupied = _merge(spans)
    return taken
