"""Registration: the map moved onto the detections, the GPS bias taken out.

Everything happens in the path frame (s along the path, l to its left), one side at a
time: a stall is an interval [s0, s1] of its row, its front (the side facing the aisle)
at a lateral distance |l|.

Registration. The probe's GPS has a bias of ~1-1.5 m rms per axis that drifts (a
Gauss-Markov process, correlation time about a minute): it moves the path and every
detection together against the map. Before judging, the map is shifted along the row by
the amount that best explains where the clustered points are: a parked car's returns lie
across its stall (a 1.8 m face in a 2.6 m stall; a 4.5 m flank in a 6.5 m one), so along
the row they follow a comb of boxes - the stalls, and where the map has none (a driveway,
an island) boxes where a car is possible but no likelier than in a stall - and the
likelihood of the points under the comb shifted by delta (each box occupied or not) peaks
at the true shift. The shift is found per window of the row and linked by the bias
process (register_along_path).

A row of equal stalls makes that comb periodic: a shift by one pitch explains the row's
inside as well. Only where the tiling stops does one pass tell the aliases apart: under
the wrong one the row's end car stands a pitch past the row, where a car is less likely
than in a stall (RegistrationParams.p_row_end), so the points compared reach a few
metres past the row's ends (row_end_m), without what stands deep on the island there
(max_depth_m: a lamp post, a hedge). So each alias's evidence is weighed
with the row's ends, with the prior on the bias (small, so a bias past half a pitch leans
to the nearer alias) and, from an earlier pass, with the bias it left and the stalls it
saw (cars stay put for minutes; agent.car.detect.memory). The
stalls are judged under every alias still in play, weighted by its posterior, so that an
unsure registration gives an unsure p_occupied where the aliases disagree. Points are
tempered to a few effective observations per stall (thousands of returns from the same
cars are not independent), more so for the choice between aliases. The lateral offset of
the row comes from the nearest face of the points against the stalls' fronts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.car.detect.grouped import run_positions
from agent.car.detect.logmath import logsumexp
from agent.car.detect.params import RegistrationParams
from agent.car.detect.stallframe import StallGeometry


def _shift_grid(params: RegistrationParams) -> np.ndarray:
    k = int(round(params.max_shift_m / params.step_m))
    return np.arange(-k, k + 1) * params.step_m


class _Counts:
    """The (weighted) number of a side's points below s, smoothed: a point is spread over a
    Gaussian of ``soft_m`` (radar noise and the reference point's wander), so that counts
    in a stall change smoothly as the stall slides past points instead of jumping - the
    likelihood over shifts is then smooth, and its noise does not pick the shift."""

    def __init__(self, ps: np.ndarray, w: np.ndarray | None, bin_m: float, soft_m: float):
        self.ps = ps
        self.bin_m = bin_m
        if ps.size == 0:
            self.lo, self.c = 0.0, np.zeros(2)
            return
        pad = 4 * soft_m + 1.0
        self.lo = float(ps.min()) - pad
        n = int(np.ceil((float(ps.max()) + pad - self.lo) / bin_m)) + 1
        idx = ((ps - self.lo) / bin_m).astype(int)
        h = np.bincount(idx, weights=w, minlength=n)[:n].astype(float)
        half = int(4 * soft_m / bin_m)
        k = np.arange(-half, half + 1) * bin_m
        g = np.exp(-0.5 * (k / soft_m) ** 2)
        self.c = np.concatenate([[0.0], np.cumsum(np.convolve(h, g / g.sum(), mode="same"))])

    def below(self, s: np.ndarray) -> np.ndarray:
        i = (np.asarray(s, float) - self.lo) / self.bin_m
        return np.interp(i, np.arange(self.c.size), self.c)


def _tile(a: float, b: float, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """Boxes of about ``pitch`` tiling [a, b] (none if it is shorter than half a pitch)."""
    g = b - a
    if g < 0.5 * pitch:
        return np.empty(0), np.empty(0)
    m = max(1, int(round(g / pitch)))
    e = a + np.arange(m + 1) * (g / m)
    return e[:-1], e[1:]


@dataclass
class _Row:
    """One side of the path as the registration models it: boxes that tile the row (in
    the map's s), each occupied with its prior probability, and the points (GPS s)."""

    s0: np.ndarray  # boxes, sorted, end to end
    s1: np.ndarray
    log_p: np.ndarray  # log P(occupied) per box
    log_q: np.ndarray  # log P(free)
    real: np.ndarray  # index of the box's stall in the geometry, -1 for an unmapped box
    lo: float  # the stretch of points that takes part (GPS s)
    hi: float
    ps: np.ndarray  # the side's points in the stretch, sorted
    counts: _Counts
    lam_on: float = 1.0
    temper: float = 1.0
    pitch: float = 2.6
    spill: float = 0.1  # the density over a free box, relative to an occupied one


def _row_model(
    geo: StallGeometry,
    side: int,
    use: np.ndarray,
    pt_s: np.ndarray,
    pt_w: np.ndarray,
    shifts: np.ndarray,
    params: RegistrationParams,
    p_prior: np.ndarray | None,
    cover: tuple[float, float] | None = None,
) -> _Row | None:
    """The boxes of one side: every stall of the row nearest the path (a stall hidden
    behind another is not what the points are seen against), with its prior - the
    ``p_prior`` from an earlier pass where there is one, else the share of occupied
    stalls; and, where the map has no stall (beyond the row's ends, a driveway, a hydrant
    zone, an island), boxes of the neighbouring stalls' pitch with the prior
    ``p_unmapped`` (see RegistrationParams): no shift can then explain a car away by
    leaving it between boxes, where only clutter would be. The boxes tile the row end to
    end (a painted line's width between two stalls goes half to each), so that every
    point is in exactly one box whatever the shift."""
    st = np.flatnonzero((geo.side == side) & ~geo.hidden_mask())
    used = st[use[st]]
    if used.size == 0:
        return None
    st = st[np.argsort(geo.s0[st])]
    # The row's ends tell pitch aliases apart, where one is within the search's reach. A
    # row of long stalls (parallel: 6.5 m) has none there, and its ends would only add an
    # island's and a corner's clutter: the stretch stops inside the row, as far as the
    # bias may move where the row ends among the points.
    pitch_used = float(np.median(geo.extent[used]))
    end_m = params.row_end_m
    if pitch_used > params.max_shift_m:
        end_m = -params.end_inside_m
    lo = float(geo.s0[used].min()) - end_m
    hi = float(geo.s1[used].max()) + end_m
    if cover is not None:
        # only what the sensors swept: an unseen stretch holds no points whatever stands
        # there, and would read as empty stalls
        lo, hi = max(lo, float(cover[0])), min(hi, float(cover[1]))
    if hi - lo < 1.0:
        return None
    reach = float(np.abs(shifts).max()) + 1.0
    s0, s1 = geo.s0[st].copy(), geo.s1[st].copy()
    ext = np.maximum(s1 - s0, 0.5)
    p = np.full(st.size, params.p_occupied)
    if p_prior is not None:
        pp = p_prior[st]
        p = np.where(np.isfinite(pp), pp, p)
    # Between two stalls: less than half a pitch apart they meet in the middle (overlaps
    # of a drawn map, painted lines); farther apart the stretch between is unmapped.
    gap = s0[1:] - s1[:-1]
    small = gap < 0.5 * 0.5 * (ext[:-1] + ext[1:])
    mid = 0.5 * (s0[1:] + s1[:-1])
    s1[:-1] = np.where(small, mid, s1[:-1])
    s0[1:] = np.where(small, mid, s0[1:])
    b0, b1, bp, br = [s0], [s1], [p], [st]
    # past the row's ends, and in the gaps between its stalls (see RegistrationParams)
    pe, pu = params.p_row_end, params.p_unmapped
    edges = [(lo - reach - ext[0], s0[0], ext[0], pe)]
    edges += [(s1[i], s0[i + 1], 0.5 * (ext[i] + ext[i + 1]), pu) for i in np.flatnonzero(~small)]
    edges.append((s1[-1], hi + reach + ext[-1], ext[-1], pe))
    for a, b, pitch, p_box in edges:
        t0, t1 = _tile(a, b, pitch)
        b0.append(t0)
        b1.append(t1)
        bp.append(np.full(t0.size, p_box))
        br.append(np.full(t0.size, -1))
    s0, s1, p, real = (np.concatenate(v) for v in (b0, b1, bp, br))
    order = np.argsort(s0)
    s0, s1, p, real = s0[order], s1[order], p[order], real[order]
    p = np.clip(p, 1e-3, 1 - 1e-3)
    mine = (pt_s >= lo) & (pt_s <= hi)
    order = np.argsort(pt_s[mine])
    ps = pt_s[mine][order]
    row = _Row(
        s0,
        s1,
        np.log(p),
        np.log1p(-p),
        real,
        lo,
        hi,
        ps,
        _Counts(ps, pt_w[mine][order], params.bin_m, params.soft_m),
    )
    # Point density (per metre of row) over an occupied stall, from the data: the fuller
    # of the stall-aligned boxes, whatever the shift.
    box_lo = geo.s0[used][None, :] + shifts[:, None]
    box_hi = geo.s1[used][None, :] + shifts[:, None]
    n = row.counts.below(box_hi) - row.counts.below(box_lo)
    dens = (n / np.maximum(box_hi - box_lo, 1e-9)).max(axis=0)
    row.lam_on = max(0.8 * float(np.percentile(dens, 75)), 1e-3)
    row.pitch = float(np.median(geo.extent[used]))
    row.spill = params.spill
    # The returns of one car are far from independent (the same face, cycle after cycle),
    # so a stall's points are tempered to a few effective observations.
    row.temper = params.n_eff_stall / max(row.lam_on * row.pitch, params.n_eff_stall)
    return row


def _row_loglik(row: _Row, shifts: np.ndarray, temper_scale: float = 1.0) -> tuple[np.ndarray, ...]:
    """Log-likelihood of the row's points (the stretch [lo, hi], GPS s) per box and shift,
    under the stall-occupancy model with the boxes moved by each shift: (ll, and the
    boxes' extents lo, hi in GPS s, clipped to the stretch; each (shifts, boxes)). Boxes
    that the stretch does not reach at a shift have ll 0.

    The model: the points along the row are a Poisson process, dense (lam_on per metre)
    over an occupied box, sparse (lam_off: clutter, and a neighbour's returns spilling
    over its edge) over a free one. Each box is occupied or not with its prior, both
    summed over. Under the right shift occupied stalls are full and empty ones empty;
    under a wrong one the boxes straddle a car and a void and fit neither, or a car lands
    in a box where the map has no stall. The stretch is the same for every shift - the
    same points, the same length - so that the shifts compete fairly; the boxes reach
    past it for every shift, and no box is split. The data terms are tempered (see
    _row_model), the priors are not: they are not data."""
    lo = np.clip(row.s0[None, :] + shifts[:, None], row.lo, row.hi)
    hi = np.clip(row.s1[None, :] + shifts[:, None], row.lo, row.hi)
    length = hi - lo
    n = row.counts.below(hi) - row.counts.below(lo)
    lam_on = row.lam_on
    lam_off = row.spill * lam_on
    T = row.temper * temper_scale
    on = row.log_p[None, :] + T * (n * np.log(lam_on) - lam_on * length)
    off = row.log_q[None, :] + T * (n * np.log(lam_off) - lam_off * length)
    # a box clipped to nothing has no say: logaddexp(log p, log q) = 0 there
    ll = np.logaddexp(on, off)
    return ll, lo, hi


def _rows(pt_s, pt_side, pt_w, geo, use, shifts, params, p_prior, cover=None) -> list[_Row]:
    out = []
    for side in (1, -1):
        m = pt_side == side
        cv = None if cover is None else cover.get(side)
        row = _row_model(geo, side, use, pt_s[m], pt_w[m], shifts, params, p_prior, cv)
        if row is not None and row.ps.size:
            out.append(row)
    return out


def _window_logliks(
    rows: list[_Row], edges: np.ndarray, shifts: np.ndarray, temper_scale: float = 1.0
) -> tuple[np.ndarray, int]:
    """Both sides' log-likelihood over shifts per window of the path (GPS s, ``edges``):
    each box's term is shared among the windows by how much of the box (where the shift
    puts it) lies in each, so that a window's likelihood changes smoothly with the shift
    and the windows add up to the whole. And the number of points that took part."""
    n_win = edges.size - 1
    ll = np.zeros((n_win, shifts.size))
    used = 0
    for row in rows:
        b, lo, hi = _row_loglik(row, shifts, temper_scale)
        length = np.maximum(hi - lo, 1e-9)
        if n_win == 1:
            ll[0] += b.sum(axis=1)
        else:
            for j in range(n_win):
                a_, b_ = edges[j], edges[j + 1]
                if j == 0:
                    a_ = -np.inf
                if j == n_win - 1:
                    b_ = np.inf
                frac = np.clip(np.minimum(hi, b_) - np.maximum(lo, a_), 0.0, None) / length
                ll[j] += (b * frac).sum(axis=1)
        used += int(row.ps.size)
    return ll, used


def _weights(pt_w: np.ndarray | None, n: int) -> np.ndarray:
    return np.ones(n) if pt_w is None else np.asarray(pt_w, float)


def register_along(
    pt_s: np.ndarray,
    pt_side: np.ndarray,
    geo: StallGeometry,
    use: np.ndarray,
    params: RegistrationParams,
    pt_w: np.ndarray | None = None,
) -> tuple[float, dict]:
    """One shift (m, along the path) to add to the stalls' s so that they match the
    points, and diagnostics. ``use``: the stalls near the stretch the pass covered."""
    info = {"shift_along_m": 0.0, "confidence": 0.0, "points_used": 0}
    if not params.enabled or not use.any() or pt_s.size == 0:
        return 0.0, info
    shifts = _shift_grid(params)
    rows = _rows(pt_s, pt_side, _weights(pt_w, pt_s.size), geo, use, shifts, params, None)
    if not rows:
        return 0.0, info
    ll, used = _window_logliks(rows, np.array([-np.inf, np.inf]), shifts)
    ll = ll[0]
    if used == 0:
        return 0.0, info
    post = ll - 0.5 * (shifts / params.prior_sigma_m) ** 2
    best = int(np.argmax(post))
    w = np.exp(post - post[best])
    w /= w.sum()
    near = np.abs(shifts - shifts[best]) <= 0.5
    info.update(
        shift_along_m=round(float(shifts[best]), 3),
        confidence=round(float(w[near].sum()), 3),
        points_used=int(used),
    )
    return float(shifts[best]), info


def _logsumexp_cols(a: np.ndarray) -> np.ndarray:
    """log(sum(exp(a), axis=0)), shifted by each column's maximum so that nothing
    overflows or underflows; a column of -inf gives -inf. What scipy's logsumexp computes,
    without its per-call overhead (~0.5 ms, 40 % of a registration's chain on a small
    grid)."""
    m = a.max(axis=0)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):  # log(0) = -inf for a column of -inf
        return np.log(np.exp(a - m).sum(axis=0)) + m


def _chain(
    ll: np.ndarray,
    mu: np.ndarray,
    sig0: float,
    sig: float,
    rho: np.ndarray,
    grid: np.ndarray,
    mask: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """The bias as a Gauss-Markov chain over the windows, on ``grid`` (shifts): the most
    likely sequence (indices into grid, Viterbi) and the log evidence (the sum over all
    sequences, the forward algorithm). ``ll``: (n_win, grid.size); ``mask`` (the same
    shape): the shifts each window may take (a tube around one pitch alias), else all.
    The first window's prior is N(mu[0], sig0); then (x_k - mu_k) = rho_k (x_{k-1} -
    mu_{k-1}) + N(0, sig^2 (1 - rho_k^2))."""
    n_win = ll.shape[0]
    if mask is not None:
        ll = np.where(mask, ll, -np.inf)
    first = ll[0] - 0.5 * ((grid - mu[0]) / sig0) ** 2 - np.log(sig0)
    vit = first.copy()
    fwd = first.copy()
    back = np.zeros((n_win, grid.size), dtype=int)
    for k in range(1, n_win):
        step = sig * np.sqrt(max(1.0 - rho[k] * rho[k], 1e-4))
        # [from, to]: (to - mu) = rho (from - mu) + step noise
        d = (grid[None, :] - mu[k] - rho[k] * (grid[:, None] - mu[k - 1])) / step
        trans = -0.5 * d * d - np.log(step)
        cand = vit[:, None] + trans
        back[k] = np.argmax(cand, axis=0)
        vit = cand[back[k], np.arange(grid.size)] + ll[k]
        fwd = _logsumexp_cols(fwd[:, None] + trans) + ll[k]
    path = np.zeros(n_win, dtype=int)
    path[-1] = int(np.argmax(vit))
    for k in range(n_win - 1, 0, -1):
        path[k - 1] = back[k, path[k]]
    return path, float(logsumexp(fwd))


@dataclass
class Hypothesis:
    """A prior for the registration (see SegmentPriors.hypotheses): its log
    weight, the bias's mean along the path (a number or a function of s) and spread, and
    P(occupied) per stall of the geometry (None: no stall seen before)."""

    log_weight: float = 0.0
    prior_along: object = 0.0
    prior_sigma_m: float | None = None
    p_prior: np.ndarray | None = None
    prior_t: float | None = None  # when the prior held (see RegistrationHypothesis)


def register_along_path(
    pt_s: np.ndarray,
    pt_side: np.ndarray,
    geo: StallGeometry,
    use: np.ndarray,
    pass_s: np.ndarray,
    pass_t: np.ndarray,
    params: RegistrationParams,
    prior_along=0.0,
    pt_w: np.ndarray | None = None,
    p_prior: np.ndarray | None = None,
    prior_sigma_m: float | None = None,
    hypotheses: list[Hypothesis] | None = None,
    cover: dict[int, tuple[float, float]] | None = None,
    rigid_track: bool = True,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """The along-path shift as it varies along the pass: (s_knots, shift_knots, info).

    The GPS bias wanders (a Gauss-Markov process: ~1-1.5 m rms, correlation time about a
    minute), so over a long pass one shift does not fit. The stretch of stalls is cut into
    windows of ``window_m``; a place is seen within a few seconds of the probe
    passing it, so each window's points carry the bias of that moment. Each window gives
    a likelihood over shifts (``_row_loglik``); the bias process - an Ornstein-Uhlenbeck
    prior: each shift is rho times the last plus a step, rho = exp(-dt / tau) with dt the
    time the probe took from one window to the next (``pass_s``, ``pass_t``: where the
    probe was when) - links them.

    A row of equal stalls is periodic: the windows alone cannot tell a shift from the same
    shift plus one pitch. So the shifts are split into pitch aliases - bands one pitch wide
    around the best constant shift and its neighbours a pitch away - and each alias's
    evidence is the sum over every bias sequence inside its band (the forward algorithm);
    the most likely sequence inside the best alias (Viterbi) is the registration. What
    tells the aliases apart is the prior on the bias (``prior_along``, its mean: a number
    or a function of s, from earlier segments; ``prior_sigma_m``), the map's irregularities
    (unmapped boxes, see _row_model) and the stalls' occupancy seen on an earlier pass
    (``p_prior``, per stall of the geometry: cars do not move between two passes minutes
    apart, and the pattern of full and empty stalls does not repeat with the pitch). With
    ``hypotheses`` (several such priors, weighted: the aliases an earlier pass left open)
    each alias's evidence is summed over them, so that an earlier pass's doubt is not
    taken for certainty. ``info["aliases"]``: [(offset from the chosen shift, posterior
    weight)], for judging the stalls under each alias. ``pt_w``: per point weights (see
    the registration stage: a standing probe's repeated returns count as one). ``rigid_track``:
    the poses are the velocity-integrated track (agent.car.geo.track_smoothing), not raw fixes."""
    info = {"shift_along_m": 0.0, "confidence": 0.0, "points_used": 0, "windows": 0}
    none = (np.zeros(1), np.zeros(1), info)
    if not params.enabled or not use.any() or pt_s.size == 0:
        return none
    if not hypotheses:
        hypotheses = [Hypothesis(0.0, prior_along, prior_sigma_m, p_prior)]
    shifts = _shift_grid(params)
    w_pt = _weights(pt_w, pt_s.size)
    rows0 = _rows(pt_s, pt_side, w_pt, geo, use, shifts, params, None, cover)
    if not rows0:
        return none
    lo = min(r.lo for r in rows0)
    hi = max(r.hi for r in rows0)
    W = params.window_m
    n_win = max(1, int(np.ceil((hi - lo) / W)))
    edges = lo + np.arange(n_win + 1) * (hi - lo) / n_win
    centres = 0.5 * (edges[:-1] + edges[1:])
    t_c = np.interp(centres, pass_s, pass_t)
    sig = params.prior_sigma_m
    rho = np.ones(n_win)
    # along the pass, the placement error of a velocity-integrated track changes as slowly
    # as its integration drifts; of a track from the raw fixes, as the bias wanders
    tau = params.track_tau_s if rigid_track else params.bias_tau_s
    rho[1:] = np.exp(-np.abs(np.diff(t_c)) / tau)
    pitch = min(r.pitch for r in rows0)
    per_h = []  # (hypothesis, ll, ll_alias, mu, sig0)
    used = 0
    for h in hypotheses:
        rows = (
            rows0
            if h.p_prior is None
            else _rows(pt_s, pt_side, w_pt, geo, use, shifts, params, h.p_prior, cover)
        )
        ll, used = _window_logliks(rows, edges, shifts)
        ll_alias, _ = _window_logliks(rows, edges, shifts, params.n_eff_alias / params.n_eff_stall)
        pa = h.prior_along
        mu = np.broadcast_to(
            np.asarray(pa(centres) if callable(pa) else pa, float), (n_win,)
        ).copy()
        sig0 = h.prior_sigma_m if h.prior_sigma_m is not None else sig
        if h.prior_t is not None:
            # the bias process from then to when the probe passed each window
            r = np.exp(-np.maximum(t_c - h.prior_t, 0.0) / params.bias_tau_s)
            mu = r * mu
            sig0 = float(np.sqrt(sig * sig * (1 - r[0] ** 2) + (r[0] * sig0) ** 2))
        per_h.append((h, ll, ll_alias, mu, sig0))
    if used == 0:
        return none
    # The aliases. First the most likely sequence of shifts over the whole grid: the
    # bias's own course along the pass (it may wander by more than half a pitch in a long
    # pass); a jump of a pitch between neighbouring windows costs the chain far more than
    # any window's points can pay, so the sequence keeps to one alias. Then tubes one
    # pitch wide around that sequence and around it moved by whole pitches: each tube is
    # an alias, its evidence the sum over the sequences inside it.
    top = max(range(len(per_h)), key=lambda i: per_h[i][0].log_weight)
    _, ll_top, _, mu_top, sig0_top = per_h[top]
    free, _ = _chain(ll_top, mu_top, sig0_top, sig, rho, shifts)
    course = shifts[free]
    glob = float(np.median(course))
    half = 0.5 * pitch
    reach = float(shifts.max()) + 0.25 * pitch
    kmax = int(np.ceil(2 * float(shifts.max()) / pitch))
    cands = []  # (offset, log evidence, knots)
    evidence = []  # (offset, log evidence per hypothesis), for diagnostics
    for j in range(-kmax, kmax + 1):
        c = course + j * pitch
        if np.any(np.abs(c) > reach):
            continue
        tube = np.abs(shifts[None, :] - c[:, None]) <= half + 1e-9  # (n_win, grid)
        if tube.sum(axis=1).min() < 3:
            continue
        cols = np.flatnonzero(tube.any(axis=0))
        sl = slice(int(cols[0]), int(cols[-1]) + 1)
        grid, tube = shifts[sl], tube[:, sl]
        zs_h = []
        for h, _, ll_alias, mu, sig0 in per_h:
            _, z = _chain(ll_alias[:, sl], mu, sig0, sig, rho, grid, tube)
            zs_h.append(h.log_weight + z)
        # the sequence inside the tube under the hypothesis that explains it best
        hb = int(np.argmax(zs_h))
        _, ll, _, mu, sig0 = per_h[hb]
        path, _ = _chain(ll[:, sl], mu, sig0, sig, rho, grid, tube)
        cands.append((j * pitch, float(logsumexp(zs_h)), grid[path]))
        evidence.append((round(j * pitch, 3), [round(float(z), 2) for z in zs_h]))

    if not cands:  # stalls too short for a band of shifts: one constant shift
        cands.append((0.0, 0.0, np.full(n_win, glob)))
    zs = np.array([z for _, z, _ in cands])
    w = np.exp(zs - zs.max())
    w /= w.sum()
    best = int(np.argmax(zs))
    off0, _, knots = cands[best]
    aliases = sorted(
        ((round(off - off0, 3), float(wk)) for (off, _, _), wk in zip(cands, w, strict=True)),
        key=lambda a: -a[1],
    )
    info.update(
        shift_along_m=round(float(np.median(knots)), 3),
        shift_whole_pass_m=round(glob, 3),
        shift_range_m=[round(float(knots.min()), 2), round(float(knots.max()), 2)],
        shift_end_m=round(float(knots[-1]), 3),
        t_end=float(t_c[-1]),
        confidence=round(float(w[best]), 3),
        aliases=[(o, round(wk, 4)) for o, wk in aliases if wk >= 1e-4],
        pitch_m=round(pitch, 3),
        points_used=int(used),
        windows=int(n_win),
        alias_evidence=evidence,
    )
    return centres, knots, info


def register_lateral(
    pt_s: np.ndarray,
    pt_l: np.ndarray,
    geo: StallGeometry,
    use: np.ndarray,
    shift_along: float,
    max_shift_m: float,
    inset_m: float,
) -> float:
    """The signed lateral shift (m, to the left) to add to the stalls' l: the points'
    nearest face against the stalls' fronts (plus the bumper inset), per side, averaged
    over the sides seen (the inset's sign differs by side, so two sides cancel it).

    Cars park at varying depth in their stalls, so this is a rough estimate, clipped to
    ``max_shift_m``: it only places the window in which a stall's returns are counted and
    the poses from which the sensors' view is computed, both tolerant of a decimetre or
    two."""
    est = []
    for side in (1, -1):
        st = use & (geo.side == side)
        if not st.any():
            continue
        # the row nearest the path only: a second row behind it is not what the faces
        # of the points are seen against
        st &= geo.front <= np.min(geo.front[st]) + 1.5
        lo, hi = geo.s0[st].min() + shift_along, geo.s1[st].max() + shift_along
        sel = (np.sign(pt_l) == side) & (pt_s >= lo) & (pt_s <= hi)
        if sel.sum() < 10:
            continue
        face = float(np.percentile(np.abs(pt_l[sel]), 10))
        front = float(np.median(geo.front[st]))
        # the map's front must move by (face - inset - front) away from the path
        est.append(side * (face - inset_m - front))
    if not est:
        return 0.0
    return float(np.clip(np.mean(est), -max_shift_m, max_shift_m))


def coarse_lateral_profile(
    pt_s: np.ndarray,
    pt_l: np.ndarray,
    geo: StallGeometry,
    max_shift_m: float,
    window_m: float,
    step_m: float = 0.1,
    band_m: tuple[float, float] = (-0.5, 0.7),
    aisle_m: float = 1.2,
    min_support: int = 30,
) -> tuple[np.ndarray, np.ndarray]:
    """A first lateral alignment of the map to the points, before anything is filtered or
    assigned to a side by the map: knots (s, shift to add to the stalls' signed l).

    A consumer receiver's bias can put the track metres across a row for a minute and then
    wander back; where it exceeds the row's distance from the path, the biased path runs
    through the parked cars and the map's row lies on the other side of it. Everything
    that goes by the side of a stall (the map-margin filter, the per-side registration,
    the view) then compares the cars with the wrong row. So the rows are first moved
    across the path to where the points' faces are. The faces are a row's leading edge:
    many returns in the band ``band_m`` around the front line (bumpers, flanks), few in
    the ``aisle_m`` in front of it (the aisle or the lane is empty), however many come
    from deeper (flanks seen at a slant, the cars behind). So a shift d scores the points
    it puts in a stall's band minus those it puts in the aisle before it; a point lies in
    stall k's band for d in [l - band_hi, l - band_lo], an interval, and the score over a
    grid of ``step_m`` is exact interval counting. Per window of ``window_m`` along the
    path the best shift wins (the smallest among equals) where it scores at least
    ``min_support``; a running median of three smooths the windows. No side is assumed."""
    if pt_s.size == 0 or geo.side.size == 0 or window_m <= 0:
        return np.array([0.0]), np.array([0.0])
    front_l = geo.side * geo.front
    b0, b1 = band_m
    left = geo.side > 0
    # (weight, signed l of the zone's low and high edge): each stall's band, and the aisle
    # strip in front of it (toward the path)
    zones = (
        (
            1.0,
            np.where(left, front_l + b0, front_l - b1),
            np.where(left, front_l + b1, front_l - b0),
        ),
        (
            -1.0,
            np.where(left, front_l + b0 - aisle_m, front_l - b0),
            np.where(left, front_l + b0, front_l - b0 + aisle_m),
        ),
    )
    order = np.argsort(pt_s, kind="stable")
    ss, ll = pt_s[order], pt_l[order]
    a = np.searchsorted(ss, geo.s0, side="left")
    b = np.searchsorted(ss, geo.s1, side="right")
    cnt = np.maximum(b - a, 0)
    if cnt.sum() == 0:
        return np.array([0.0]), np.array([0.0])
    k, j = run_positions(cnt)  # every (stall, point in its extent) pair
    idx = a[k] + j
    nbin = int(round(2 * max_shift_m / step_m)) + 1
    s_min = float(ss[0])
    nw = max(1, int(np.ceil((float(ss[-1]) - s_min) / window_m)))
    w = np.minimum(((ss[idx] - s_min) / window_m).astype(np.int64), nw - 1)
    # the interval ends counted per (window, bin): whole numbers, so exact in any order
    diff = np.zeros(nw * (nbin + 1))
    for weight, lo, hi in zones:
        d_lo, d_hi = ll[idx] - hi[k], ll[idx] - lo[k]
        j0 = np.ceil((d_lo + max_shift_m) / step_m - 1e-9).astype(np.int64)
        j1 = np.floor((d_hi + max_shift_m) / step_m + 1e-9).astype(np.int64)
        j0, j1 = np.clip(j0, 0, nbin), np.clip(j1, -1, nbin - 1)
        ok = j0 <= j1
        row = w[ok] * (nbin + 1)
        diff += weight * np.bincount(row + j0[ok], minlength=diff.size)
        diff -= weight * np.bincount(row + j1[ok] + 1, minlength=diff.size)
    score = np.cumsum(diff.reshape(nw, nbin + 1), axis=1)[:, :nbin]
    grid = -max_shift_m + step_m * np.arange(nbin)
    ks, kv = [], []
    for i in range(nw):
        best = score[i].max()
        if best < min_support:
            continue
        cand = np.flatnonzero(score[i] == best)
        kv.append(float(grid[cand[np.argmin(np.abs(grid[cand]))]]))
        ks.append(s_min + (i + 0.5) * window_m)
    if not ks:
        return np.array([0.0]), np.array([0.0])
    v = np.array(kv)
    if v.size >= 3:
        pad = np.concatenate([[v[0]], v, [v[-1]]])
        v = np.median(np.stack([pad[:-2], pad[1:-1], pad[2:]]), axis=0)
    return np.array(ks), v
