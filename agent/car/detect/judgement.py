"""Each observed stall's P(occupied), from what the rays saw in it and from the gaps.

The rays (agent.car.detect.freespace) give, per stall: the returns on its face band or in its
body region (hits), the rays that crossed the body region and ended behind it (passes),
and the sensor cycles its face lay in a field of view (exposure). Per exposed cycle a
parked car's face yields a hit about a quarter of the time (one object per car and cycle,
landing on its face or flank), an empty stall a few in a hundred (ground clutter, a
neighbour's mirror); a ray through the body region is rare with a car in it (a multipath
ghost, the position noise at its edge) and common without one when something stands
behind it, and absent when nothing does. Counts of one stall's returns are strongly
correlated from cycle to cycle, so each is a negative binomial, not a Poisson: its
spread is what keeps one pass's evidence from being certain.

What no count shows: a stall judged under a registration a pitch off, a car that came or
went during the pass, a vehicle unlike a car. A small share of stalls (``misread_share``)
is taken to show evidence that belongs to no state of its own; it bounds how sure a single
pass can be, so that ``p_occupied`` keeps its meaning: of the stalls judged with p >= 0.9,
nine in ten or more are occupied.

The paper's gaps enter as a weaker second opinion (``gap_log_odds``): the share of the
stall's extent along the row inside a free gap (the SVM margins between clusters, and the
free stretches before the first and after the last cluster that the sensors swept), and
the support: clustered points in the middle of its extent against what a car gives, times
how far they spread across that middle (a car's face fills its stall's width, a bollard
does not). They cannot tell a car from whatever stands behind an empty stall, which is
what the rays decide.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.car.detect.freespace import StallEvidence
from agent.car.detect.grouped import run_positions
from agent.car.detect.logmath import gammaln
from agent.car.detect.stallframe import StallGeometry


@dataclass(frozen=True)
class GapParams:
    # log-odds = gap_weight (gap_threshold - free share) + support_weight (support - 0.5)
    gap_threshold: float = 0.55
    gap_weight: float = 8.0
    support_weight: float = 3.0
    # The support counts clustered returns in the middle of a stall's extent (this share
    # of it): a car parked there covers it, a neighbour spills a few decimetres over.
    support_core_fraction: float = 0.5
    # Full support: this share of the points one car gives, spread over half the middle's
    # bins of this width.
    support_points_fraction: float = 0.15
    cover_bin_m: float = 0.25
    # The support's returns lie from this far in front of the stall's front line.
    support_front_m: float = 1.5


@dataclass(frozen=True)
class JudgeParams:
    # Hits per exposed cycle with a car in the stall (its face or flank in view): the
    # object list gives one point per car and cycle, on the face band about a quarter of
    # the time; and the spread of that share from car to car (negative binomial shape).
    car_hits_per_cycle: float = 0.27
    car_hits_shape: float = 3.0
    # ... and with the stall empty: ground clutter, a neighbour's mirror or overhang.
    empty_hits_per_cycle: float = 0.02
    empty_hits_shape: float = 1.0
    # Rays through the body region and on behind it, per exposed cycle: with a car there,
    # multipath ghosts and the edge of the position noise; empty, whatever stands behind
    # (nothing, or a row of cars, a hedge, a wall): a wide spread.
    car_passes_per_cycle: float = 0.03
    car_passes_shape: float = 1.0
    empty_passes_per_cycle: float = 0.25
    empty_passes_shape: float = 0.5
    # A floor under every expected count (a stall seen for a few cycles only).
    count_floor: float = 0.3
    # The share of stalls whose evidence speaks for neither state (see the module's
    # docstring): it caps one pass's log-odds at about log(1 / misread_share).
    misread_share: float = 0.03
    # The share of stalls occupied before anything is seen: a lot by day.
    prior_occupied: float = 0.6
    # Weight of the gaps' log-odds (the paper's method) beside the rays'.
    gap_weight: float = 0.3
    # The returns inside a stall spread (noise taken out, as a face's length) over less
    # than spot_m: one spot, whose hits are no car's; over face_min_m or more: a car's
    # bumper or flank (a car seen only at its corner still shows a metre of its flank).
    spot_m: float = 0.3
    face_min_m: float = 1.0


def nb_logpmf(k: np.ndarray, mean: np.ndarray, shape: float) -> np.ndarray:
    """log P(k) of a negative binomial with this mean and shape (counts may be weighted,
    so k need not be an integer)."""
    k = np.asarray(k, float)
    mean = np.maximum(np.asarray(mean, float), 1e-9)
    r = float(shape)
    return (
        gammaln(k + r)
        - gammaln(r)
        - gammaln(k + 1.0)
        + r * np.log(r / (r + mean))
        + k * np.log(mean / (r + mean))
    )


def ray_log_likelihoods(
    hits: np.ndarray, passes: np.ndarray, exposure: np.ndarray, params: JudgeParams
) -> tuple[np.ndarray, np.ndarray]:
    """log P(counts | occupied), log P(counts | empty) per stall."""
    x = np.asarray(exposure, float)
    f = params.count_floor
    occ = nb_logpmf(hits, params.car_hits_per_cycle * x + f, params.car_hits_shape) + nb_logpmf(
        passes, params.car_passes_per_cycle * x + f, params.car_passes_shape
    )
    emp = nb_logpmf(hits, params.empty_hits_per_cycle * x + f, params.empty_hits_shape) + nb_logpmf(
        passes, params.empty_passes_per_cycle * x + f, params.empty_passes_shape
    )
    return occ, emp


def car_hits(ev: StallEvidence, params: JudgeParams) -> np.ndarray:
    """The hits that a car's face can have given: all of them where the returns inside the
    stall spread as a bumper or a flank does, fewer down to none where they are one spot
    (a pole, a bollard, a sign in front of an empty stall)."""
    lo, hi = params.spot_m, params.face_min_m
    return ev.hits * np.clip((ev.spread_m - lo) / max(hi - lo, 1e-9), 0.0, 1.0)


def ray_log_odds(ev: StallEvidence, params: JudgeParams) -> np.ndarray:
    """log P(occupied | counts) / P(empty | counts), the misread share and the prior in."""
    lo, le = ray_log_likelihoods(car_hits(ev, params), ev.passes, ev.exposure, params)
    m, pi = params.misread_share, params.prior_occupied
    top = np.maximum(lo, le)
    a, b = np.exp(lo - top), np.exp(le - top)
    either = pi * a + (1.0 - pi) * b  # a misread stall's evidence: any stall's
    num = pi * ((1.0 - m) * a + m * either)
    den = (1.0 - pi) * ((1.0 - m) * b + m * either)
    return np.log(np.maximum(num, 1e-300)) - np.log(np.maximum(den, 1e-300))


def p_occupied(ray_z: np.ndarray, gap_z: np.ndarray, params: JudgeParams) -> np.ndarray:
    """The rays' log-odds and the gaps' (weighted), as a probability."""
    z = np.asarray(ray_z, float) + params.gap_weight * np.asarray(gap_z, float)
    return 1.0 / (1.0 + np.exp(-z))


def union(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The union of intervals (a, b) as sorted, disjoint ones."""
    out: list[list[float]] = []
    for a, b in sorted((min(a, b), max(a, b)) for a, b in intervals):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def covered_fraction(s0: float, s1: float, intervals: list[tuple[float, float]]) -> float:
    """The share of [s0, s1] that disjoint ``intervals`` cover."""
    if s1 <= s0:
        return 0.0
    tot = 0.0
    for a, b in intervals:
        tot += max(0.0, min(b, s1) - max(a, s0))
    return min(tot / (s1 - s0), 1.0)


def covered_lengths(s0: np.ndarray, s1: np.ndarray, intervals) -> np.ndarray:
    """How much of each [s0, s1] the disjoint, sorted ``intervals`` cover (m)."""
    s0, s1 = np.asarray(s0, float), np.asarray(s1, float)
    if not intervals:
        return np.zeros(s0.shape)
    iv = np.asarray(intervals, float)
    a, b = iv[:, 0], iv[:, 1]
    # covered length below x: the whole intervals before it and the part of the one it
    # falls in
    before = np.concatenate([[0.0], np.cumsum(b - a)])

    def below(x):
        k = np.searchsorted(a, x, side="right")  # intervals starting at or before x
        part = np.where(k > 0, np.clip(x - a[np.maximum(k - 1, 0)], 0.0, None), 0.0)
        part = np.minimum(part, np.where(k > 0, (b - a)[np.maximum(k - 1, 0)], 0.0))
        return before[np.maximum(k - 1, 0)] * (k > 0) + part

    return np.maximum(below(s1) - below(s0), 0.0)


def gap_log_odds(
    geo: StallGeometry,
    which: np.ndarray,
    shift_along: float,
    gaps: dict[int, list[tuple[float, float]]],
    pt_s: np.ndarray,
    pt_l: np.ndarray,
    n_car: dict[int, float],
    params: GapParams,
) -> tuple[np.ndarray, dict]:
    """The gaps' log-odds of occupied for the stalls ``which`` (indices into ``geo``,
    moved ``shift_along`` along the path), from the gaps per side (s intervals) and the
    clustered points (s, l), and the evidence behind it."""
    which = np.asarray(which, int)
    side = geo.side[which]
    s0 = geo.s0[which] + shift_along
    s1 = geo.s1[which] + shift_along
    ext = s1 - s0
    free = np.zeros(which.size)
    for sd, iv in gaps.items():
        m = side == sd
        if m.any():
            free[m] = covered_lengths(s0[m], s1[m], union(iv))
    free = np.minimum(free / np.where(ext > 0, ext, np.inf), 1.0)
    # the support: the clustered points in the middle of each stall's extent, from in front
    # of its front line to its back, and how far they spread across that middle
    edge = 0.5 * (1.0 - params.support_core_fraction)
    a, b = s0 + edge * ext, s1 - edge * ext
    nb = np.maximum(1, np.round((b - a) / params.cover_bin_m).astype(int))
    order = np.argsort(pt_s, kind="stable")
    ps, pl = pt_s[order], pt_l[order]
    lo = np.searchsorted(ps, a, side="left")
    hi = np.searchsorted(ps, b, side="right")
    j, k = run_positions(np.maximum(hi - lo, 0))  # (stall, point in its core's s-range)
    idx = lo[j] + k
    absl = np.abs(pl[idx])
    inside = (
        (np.where(pl[idx] >= 0, 1, -1) == side[j])
        & (absl >= geo.front[which][j] - params.support_front_m)
        & (absl <= geo.front[which][j] + geo.depth[which][j])
    )
    j, idx = j[inside], idx[inside]
    count = np.bincount(j, minlength=which.size).astype(float)
    width = np.where(b > a, b - a, np.inf)
    bins = np.clip(((ps[idx] - a[j]) / width[j] * nb[j]).astype(int), 0, nb[j] - 1)
    hit = np.zeros(which.size)
    if j.size:
        key = np.unique(j * (int(nb.max()) + 1) + bins)
        hit = np.bincount(key // (int(nb.max()) + 1), minlength=which.size).astype(float)
    spread = np.minimum(hit / nb / 0.5, 1.0)
    ref = np.array(
        [max(params.support_points_fraction * n_car.get(int(sd), 0.0), 1.0) for sd in side]
    )
    support = np.minimum(count / ref, 1.0) * spread
    z = params.gap_weight * (params.gap_threshold - free) + params.support_weight * (support - 0.5)
    return z, {"free_fraction": free, "support": support}
