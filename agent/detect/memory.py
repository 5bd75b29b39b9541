"""What one segment's detection leaves for the next: the GPS bias it registered and the
stalls it saw. Pure state, no I/O; the pipeline's segment processor owns one.

Along a row of equal stalls the map fixes the GPS bias only modulo one stall pitch (see
agent.detect.matching). Two things from earlier segments tell the aliases apart:

- The bias itself. It drifts slowly (a Gauss-Markov process with a correlation time of a
  minute or so), so the bias registered at the end of the last segment, decayed towards
  zero by rho = exp(-dt / tau), is the prior's mean for this one, and its spread grows
  with dt towards the bias's own: sigma^2 (1 - rho^2) + rho^2 sigma_last^2. A U-turn of
  ten seconds leaves it within about half a metre; but a bias can wander by a pitch in a
  minute, and then the prior alone picks the wrong alias.
- The stalls seen before. Parked cars do not move between two passes minutes apart, so
  the pattern of full and empty stalls seen on the first pass is a fingerprint that does
  not repeat with the pitch: the second pass's points fit it under the right alias only.
  Each stall's earlier P(occupied), with what can have changed since (a car leaving or
  arriving: a stall turns over about once an hour in a busy lot) and the earlier
  judgement's own error rate, is the occupancy prior of its box in the registration.
  It enters the registration only: each segment's judgement stays its own observation, so
  that fusing the messages downstream does not count a pass twice.

Between two registrations the receiver itself measures how the bias moved: its velocity
comes from the carrier's Doppler shift, accurate to a few cm/s and free of the position's
slowly drifting bias, so the positions less the integrated velocity are the bias plus a
constant (``bias_change``). Over a U-turn of fifteen seconds that measures the bias's
change to a few decimetres, where the bias process alone allows it half a metre or more;
the two are fused (a receiver whose velocity were the positions' own differences would
show no change, and the prior would fall back to the bias process's).

The last segment may itself have been unsure of its alias. Then each of its aliases is a
hypothesis, with the weight it had: under it the bias was that alias's, and the stalls
were as judged under it. The next segment's registration sums its evidence over them
(SegmentPriors.hypotheses), so that a first pass that guessed its alias does not
drag the second pass onto the same wrong one: the two passes' evidence, and the prior on
both biases, decide together.

Wiring, in the segment processor::

    memory = RegistrationMemory()
    ...
    priors = memory.priors_for(segment, params.registration)
    result = detect_segment(segment, vehicle, stall_map_utm, params, priors)
    memory.update(segment, result)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from agent.detect.params import RegistrationHypothesis, RegistrationParams, SegmentPriors
from agent.geo.track_smoothing import cumulative_integral
from agent.points import Poses, Segment


def bias_change(
    poses: Poses, t_a: float, t_b: float, avg_s: float = 1.0, max_gap_s: float = 1.0
) -> tuple[np.ndarray, float] | None:
    """The change (east, north m) of the GPS position's bias from ``t_a`` to ``t_b``, as the
    positions less the velocity integrated over the poses (speed along the heading),
    averaged over ``avg_s`` around either end (the fix-to-fix noise); and the path
    length (m) driven in between. None when the poses do not span the two times."""
    t = np.asarray(poses.t, float)
    if t.size < 2 or t[0] > t_a + 0.5 or t[-1] < t_b - 0.5:
        return None
    inside = (t >= t_a - avg_s) & (t <= t_b + avg_s)
    if np.any(np.diff(t[inside]) > max_gap_s):
        return None  # not tracked all the way (an outage): the path between is unknown
    rx = cumulative_integral(t, poses.speed_mps * np.cos(poses.heading_rad))
    ry = cumulative_integral(t, poses.speed_mps * np.sin(poses.heading_rad))
    ex, ey = poses.x_m - rx, poses.y_m - ry  # the bias, plus a constant

    def around(tc: float, lo: float, hi: float) -> np.ndarray | None:
        m = (t >= tc + lo) & (t <= tc + hi)
        if not m.any():
            return None
        return np.array([ex[m].mean(), ey[m].mean()])

    a = around(t_a, -avg_s, avg_s)
    b = around(t_b, -avg_s, avg_s)
    if a is None or b is None:
        return None
    m = (t >= t_a) & (t <= t_b)
    path = (
        float(np.sum(np.hypot(np.diff(poses.x_m[m]), np.diff(poses.y_m[m]))))
        if m.sum() > 1
        else 0.0
    )
    return b - a, path


@dataclass
class _Pass:
    """The last segment that registered: its bias (chosen alias) at its end, where the
    path pointed there, when, and its aliases as (offset m, weight, {stall id: p})."""

    bias_xy: tuple[float, float]
    tangent: tuple[float, float]
    t: float
    aliases: list[tuple[float, float, dict[str, float]]]
    pitch: float = 0.0
    judged_avg: dict[str, float] = field(default_factory=dict)  # over the aliases


@dataclass
class RegistrationMemory:
    # A registration's own error (m) within its alias: the windows' noise.
    registration_sd_m: float = 0.3
    # Mean time (s) for a stall to change state (a car leaves, another arrives); a busy
    # lot's stalls turn over about once an hour.
    stall_turnover_s: float = 3600.0
    # How far an earlier judgement is trusted: it was wrong in a few percent of stalls, so
    # its P(occupied) is kept inside [floor, 1 - floor].
    judgement_floor: float = 0.1
    # Aliases of the last pass lighter than this are dropped.
    min_alias_weight: float = 0.01
    # False: only the last pass's most likely alias is carried on, its doubt folded into
    # the bias prior's spread (about a pitch times the chance it was wrong).
    alias_hypotheses: bool = True
    # Stalls seen longer ago than this are forgotten (bounded memory on a long drive).
    max_age_s: float = 1800.0
    max_stalls: int = 20000
    # The bias change the receiver's velocity measured: its error, a floor (the ends'
    # averaging) and a share of the path driven (a course or speed scale error).
    dead_reckoning_sd_m: float = 0.15
    dead_reckoning_sd_per_m: float = 0.01
    _last: _Pass | None = None
    _stalls: dict[str, tuple[float, float]] = field(default_factory=dict)  # id -> (p, t)
    _trail: Poses | None = None  # the poses since the last registration

    @property
    def bias(self) -> tuple[float, float, float] | None:
        """(east, north, t) of the last registered bias (its most likely alias), or None."""
        if self._last is None:
            return None
        return (*self._last.bias_xy, self._last.t)

    def update(self, segment: Segment, result) -> None:
        """Takes what ``result`` (an agent.detect.occupancy.SegmentResult) registered and
        judged over ``segment``."""
        reg = result.diagnostics.get("registration") or {}
        bias = reg.get("bias_end_xy_m") or reg.get("bias_xy_m")
        # A segment that registered on nothing (a U-turn stub, a stretch with no stalls)
        # has no opinion on the bias: the last one that had stands.
        if bias is not None and reg.get("points_used", 0) > 0:
            judged = result.diagnostics.get("judged_under_aliases") or []
            if judged:
                aliases = [(float(a["offset_m"]), float(a["weight"]), dict(a["p"])) for a in judged]
            else:
                aliases = [(float(o), float(w), {}) for o, w in reg.get("aliases", [(0.0, 1.0)])]
            tx, ty = reg.get("tangent_end", (1.0, 0.0))
            self._last = _Pass(
                (float(bias[0]), float(bias[1])),
                (float(tx), float(ty)),
                float(reg.get("t_end", segment.t_end)),
                aliases,
                float(reg.get("pitch_m", 0.0)),
                {s.id: float(s.p_occupied) for s in result.stalls},
            )
            self._trail = None
        if self._last is not None:
            # the poses from the last registration on, for the bias change (bounded: after
            # a few correlation times the last bias says nothing anyway)
            parts = [p for p in (self._trail, segment.poses) if p is not None and len(p)]
            trail = Poses.concat(parts)
            keep = trail.t >= self._last.t - 2.0
            _, first = np.unique(trail.t, return_index=True)
            mask = np.zeros(len(trail), bool)
            mask[first] = True
            self._trail = trail.take(keep & mask)
        t_seen = 0.5 * (segment.t_start + segment.t_end)
        for s in result.stalls:
            self._stalls[s.id] = (float(s.p_occupied), t_seen)
        self._forget(segment.t_end)

    def priors_for(
        self, segment: Segment, params: RegistrationParams | None = None
    ) -> SegmentPriors:
        """The registration's priors for ``segment`` (``params``: the registration's, for
        the bias process)."""
        params = params or RegistrationParams()
        t0 = segment.t_start
        if self._last is None and not self._stalls:
            return SegmentPriors()
        older = {sid: self._carry(p, ts, t0) for sid, (p, ts) in self._stalls.items()}
        if self._last is None:
            hyp = (RegistrationHypothesis(1.0, None, None, tuple(older.items())),)
            return SegmentPriors(hypotheses=hyp)
        last = self._last
        kept = [a for a in last.aliases if a[1] >= self.min_alias_weight] or last.aliases[:1]
        sd_last = self.registration_sd_m
        if not self.alias_hypotheses:
            top = max(kept, key=lambda a: a[1])
            doubt = 1.0 - top[1]
            sd_last = float(np.hypot(sd_last, np.sqrt(doubt) * abs(last.pitch)))
            kept = [(top[0], 1.0, last.judged_avg)]
        total = sum(w for _, w, _ in kept) or 1.0
        carry = self._carried(segment, params, sd_last)
        hyps = []
        log_w = []
        for off, w, judged in kept:
            bx = last.bias_xy[0] + off * last.tangent[0]
            by = last.bias_xy[1] + off * last.tangent[1]
            prior = dict(older)
            prior.update({sid: self._carry(p, last.t, t0) for sid, p in judged.items()})
            lw = float(np.log(max(w / total, 1e-300)))
            if carry is None:
                # the bias as it was at the last pass's end: the registration carries it
                # on to the time the probe passes each stretch of this one
                xy, sd, t_ref = (bx, by), sd_last, last.t
            else:
                gain, shift, sd, t_ref, d, rho, var_d = carry
                xy = (gain * bx + shift[0], gain * by + shift[1])
                # How well this alias's bias predicts the change the receiver measured:
                # the bias process pulls a bias towards zero (b0 = rho b_last + step), so
                # the measured change is N((rho - 1) b_last, q + r) - a large bias that
                # did not shrink is a little less likely than a small one that held.
                pred = (rho - 1.0) * np.array([bx, by])
                lw += float(-0.5 * np.sum((np.asarray(d) - pred) ** 2) / var_d)
            log_w.append(lw)
            hyps.append(RegistrationHypothesis(w / total, xy, sd, tuple(prior.items()), t_ref))
        lw = np.array(log_w)
        wn = np.exp(lw - lw.max())
        wn /= wn.sum()
        hyps = [dataclasses.replace(h, weight=float(x)) for h, x in zip(hyps, wn, strict=True)]
        # the most likely one also in the single-prior fields, carried to this segment's
        # start, for whoever reads them
        best = max(hyps, key=lambda h: h.weight)
        rho = float(np.exp(-max(0.0, t0 - best.prior_t) / params.bias_tau_s))
        sig = params.prior_sigma_m
        sd = float(np.sqrt(sig * sig * (1 - rho * rho) + (rho * best.prior_sigma_m) ** 2))
        return SegmentPriors(
            prior_xy=(rho * best.prior_xy[0], rho * best.prior_xy[1]),
            prior_xy_sigma_m=sd,
            hypotheses=tuple(hyps),
        )

    def _carried(self, segment: Segment, params: RegistrationParams, sd_last: float):
        """The bias at this segment's start from the last one's and the change the
        receiver's velocity measured since, fused with the bias process (a Kalman
        update): b0 = gain * b_last + shift, with its spread, and the time it holds; and
        the measured change d, rho and d's variance about (rho - 1) b_last, for weighing
        the last pass's aliases by it. None without the poses to measure it."""
        last = self._last
        if last is None or self._trail is None:
            return None
        poses = Poses.concat([self._trail, segment.poses])
        _, first = np.unique(poses.t, return_index=True)
        poses = poses.take(np.sort(first))
        t0 = segment.t_start
        got = bias_change(poses, last.t, t0)
        if got is None:
            return None
        d, path = got
        rho = float(np.exp(-max(0.0, t0 - last.t) / params.bias_tau_s))
        sig = params.prior_sigma_m
        q = max(sig * sig * (1 - rho * rho), 1e-6)  # the bias process's step
        r = self.dead_reckoning_sd_m**2 + (self.dead_reckoning_sd_per_m * path) ** 2
        # b0 | b_last: prior N(rho b_last, q), measured N(b_last + d, r)
        k = (1 / r) / (1 / q + 1 / r)
        gain = (1 - k) * rho + k
        shift = k * d
        sd = float(np.sqrt(1 / (1 / q + 1 / r) + (gain * sd_last) ** 2))
        # the measured change's spread about its prediction, per axis: the step, the
        # measurement, and the last bias's own error carried into the prediction
        var_d = q + r + ((1 - rho) * sd_last) ** 2
        return gain, shift, sd, t0, d, rho, var_d

    def _carry(self, p: float, t_seen: float, t_now: float) -> float:
        """An earlier P(occupied), kept off certainty, and what may have changed since (a
        two-state Markov chain: the chance the stall changed state in between)."""
        lo = self.judgement_floor
        p = min(max(float(p), lo), 1.0 - lo)
        e = 0.5 * (1.0 - np.exp(-2.0 * max(0.0, t_now - t_seen) / self.stall_turnover_s))
        return round(float(p * (1 - e) + (1 - p) * e), 4)

    def _forget(self, now: float) -> None:
        old = [k for k, (_, t) in self._stalls.items() if now - t > self.max_age_s]
        for k in old:
            del self._stalls[k]
        if len(self._stalls) > self.max_stalls:
            keep = sorted(self._stalls.items(), key=lambda kv: kv[1][1])[-self.max_stalls :]
            self._stalls = dict(keep)
