"""The stalls' P(occupied) from the rays' counts (agent.detect.judgement)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from agent.detect import judgement
from agent.detect.freespace import StallEvidence
from agent.detect.judgement import JudgeParams

P = JudgeParams()


def ev(hits, passes, exposure, spread=2.0) -> StallEvidence:
    a = np.atleast_1d
    return StallEvidence(
        a(np.asarray(hits, float)),
        a(np.asarray(passes, float)),
        np.broadcast_to(a(np.asarray(spread, float)), a(hits).shape),
        a(np.asarray(exposure, float)),
    )


def p_of(e: StallEvidence) -> np.ndarray:
    return judgement.p_occupied(judgement.ray_log_odds(e, P), np.zeros(len(e.hits)), P)


def test_negative_binomial_is_scipys():
    k = np.arange(0, 40)
    mean, r = 7.5, 2.5
    want = stats.nbinom.logpmf(k, r, r / (r + mean))
    assert judgement.nb_logpmf(k, mean, r) == pytest.approx(want, abs=1e-9)


def test_a_cars_face_in_view_is_occupied_and_rays_through_an_empty_stall_are_free():
    x = 150.0  # cycles in view
    car = p_of(ev(0.27 * x, 0.02 * x, x))
    empty_behind = p_of(ev(0.01 * x, 0.4 * x, x))  # the next row's cars seen through it
    empty_nothing = p_of(ev(0.0, 0.0, x))  # nothing behind: no return at all
    assert car[0] > 0.9
    assert empty_behind[0] < 0.1 and empty_nothing[0] < 0.1


def test_a_stall_barely_seen_stays_near_the_prior():
    p = p_of(ev(0.0, 0.0, 0.0))
    assert abs(p[0] - P.prior_occupied) < 0.1


def test_one_pass_is_never_certain():
    # the misread share bounds the odds, however many returns
    z = judgement.ray_log_odds(ev([1000.0, 0.0], [0.0, 1000.0], [2000.0, 2000.0]), P)
    m, pi = P.misread_share, P.prior_occupied
    # a misread stall's evidence is any stall's: it stays possible, whatever is seen
    top = np.log((1 - m * (1 - pi)) / (m * (1 - pi)))
    bottom = np.log(m * pi / (1 - m * pi))
    assert z[0] == pytest.approx(top, abs=0.01) and z[1] == pytest.approx(bottom, abs=0.01)
    assert 0.9 < 1 / (1 + np.exp(-z[0])) < 0.999 and 0.001 < 1 / (1 + np.exp(-z[1])) < 0.1


def test_a_spot_gives_no_car_hits():
    x = 150.0
    spot = p_of(ev(0.27 * x, 0.0, x, spread=0.1))  # a pole: a car's count, one spot
    face = p_of(ev(0.27 * x, 0.0, x, spread=1.8))
    assert spot[0] < 0.1 < 0.9 < face[0]
