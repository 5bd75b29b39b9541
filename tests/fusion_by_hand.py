"""Beliefs computed by hand for the fusion service's HTTP and browser tests: a calibration
file of round rates and what it makes of a stall's judgements, Bayes' rule and the Markov
decay written out (not the service's code)."""

from __future__ import annotations

import math

CALIBRATION = """\
schema = "parkagent.calibration/1"
[kinds.perpendicular]
type1 = 0.1
type2 = 0.2
prior_occupancy = 0.5
turnover_per_h = 2.0
"""
PRIOR = 0.5
RATE = 2.0 / 3600.0 / (2 * 0.5 * 0.5)  # turnover / (2 pi (1 - pi)): Markov.from_turnover
# judged occupied / free: (p(z | occupied), p(z | free)) from type1 = 0.1, type2 = 0.2
LIK = {True: (0.9, 0.2), False: (0.1, 0.8)}


def by_hand(obs: list[tuple[float, bool]], t: float) -> float:
    """P(occupied) at t after the judgements (time, occupied): between two, the belief
    relaxes toward the prior, prior + (p - prior) exp(-rate dt); each multiplies in its
    likelihood, p' = p L_occ / (p L_occ + (1 - p) L_free). No judgement: the prior."""
    p, last = PRIOR, None
    for ti, occ in sorted(obs):
        if last is not None:
            p = PRIOR + (p - PRIOR) * math.exp(-RATE * (ti - last))
        lo, lf = LIK[occ]
        p = p * lo / (p * lo + (1 - p) * lf)
        last = ti
    return p if last is None else PRIOR + (p - PRIOR) * math.exp(-RATE * (t - last))
