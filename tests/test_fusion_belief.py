"""The per-stall Bayesian update: hand-computed cases, the Markov decay toward the prior,
and order independence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.model.belief import (
    P_MAX,
    Belief,
    BeliefMap,
    Markov,
    Measurement,
    StallModel,
    observe,
    p_at,
    predict_array,
    prior_belief,
    replay,
    update,
)

M = Measurement(type1=0.1, type2=0.2)  # P(judged free | occ), P(judged occ | free)
HOUR = 3600.0


def test_update_occupied_judgement_by_hand():
    # p' = 0.5 * 0.9 / (0.5 * 0.9 + 0.5 * 0.2) = 0.45 / 0.55
    assert update(0.5, True, M) == pytest.approx(0.45 / 0.55, abs=1e-15)


def test_update_free_judgement_by_hand():
    # p' = 0.5 * 0.1 / (0.5 * 0.1 + 0.5 * 0.8) = 0.05 / 0.45 = 1/9
    assert update(0.5, False, M) == pytest.approx(1 / 9, abs=1e-15)


def test_two_updates_by_hand():
    # From 0.7: "occupied" -> 0.63 / (0.63 + 0.06) = 21/23; then "free" ->
    # (21/23 * 0.1) / (21/23 * 0.1 + 2/23 * 0.8) = 2.1 / 3.7 = 21/37.
    p1 = update(0.7, True, M)
    assert p1 == pytest.approx(21 / 23, abs=1e-14)
    assert update(p1, False, M) == pytest.approx(21 / 37, abs=1e-14)


def test_a_judgement_as_likely_either_way_changes_nothing_and_errors_weigh():
    # A better detector (lower Type II) makes the same "occupied" judgement weigh more.
    good = Measurement(0.1, 0.01)
    assert update(0.5, True, good) > update(0.5, True, M)
    # Bayes with equal likelihoods is the identity: type1 = 1 - type2 is refused, since
    # it carries no information at all.
    with pytest.raises(ValueError):
        Measurement(0.5, 0.5)
    with pytest.raises(ValueError):
        Measurement(0.0, 0.2)


def test_markov_rates_from_turnover_by_hand():
    # prior 0.7, turnover 0.42 changes per stall-hour: rate = 0.42 / (2 * 0.7 * 0.3) = 1/h.
    mk = Markov.from_turnover(0.7, 0.42)
    assert mk.rate_per_s == pytest.approx(1 / HOUR)
    assert mk.arrival_per_s == pytest.approx(0.7 / HOUR)
    assert mk.departure_per_s == pytest.approx(0.3 / HOUR)
    assert mk.turnover_per_h == pytest.approx(0.42)
    # Mean occupied stay 1/departure = 3.33 h, free 1/arrival = 1.43 h: pi = 3.33 / 4.76.
    assert (1 / mk.departure_per_s) / (1 / mk.departure_per_s + 1 / mk.arrival_per_s) == (
        pytest.approx(0.7)
    )


def test_decay_toward_the_prior_by_hand():
    mk = Markov(0.7, 1 / HOUR)
    assert mk.predict(1.0, HOUR) == pytest.approx(0.7 + 0.3 * math.exp(-1.0))
    assert mk.predict(0.0, HOUR * math.log(2.0)) == pytest.approx(0.35)
    assert mk.predict(0.7, 5 * HOUR) == pytest.approx(0.7)  # the prior is stationary
    assert mk.predict(0.2, 0.0) == 0.2
    assert mk.predict(0.2, -10.0) == 0.2  # never predicts backwards


def test_decay_is_monotone_from_both_sides_and_reaches_the_prior():
    mk = Markov.from_turnover(0.6, 1.0)
    dt = np.linspace(0, 48 * HOUR, 200)
    for p0 in (0.0, 1.0):
        p = predict_array(np.full(dt.size, p0), dt, np.full(dt.size, 0.6), mk.rate_per_s)
        d = np.abs(p - 0.6)
        assert np.all(np.diff(d) <= 1e-15)  # always closer to the prior
        assert d[0] == pytest.approx(abs(p0 - 0.6))
        assert d[-1] < 1e-9


def test_closed_form_matches_the_two_state_chain():
    """p(t) = pi + (p0 - pi) exp(-(a + d) t) solves dp/dt = a (1 - p) - d p."""
    mk = Markov.from_turnover(0.65, 2.0)
    a, d = mk.arrival_per_s, mk.departure_per_s
    p, h = 0.05, 1.0
    for _ in range(3600):  # one hour in 1 s steps (RK4)
        f = lambda q: a * (1 - q) - d * q  # noqa: E731
        k1 = f(p)
        k2 = f(p + h / 2 * k1)
        k3 = f(p + h / 2 * k2)
        k4 = f(p + h * k3)
        p += h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert mk.predict(0.05, HOUR) == pytest.approx(p, abs=1e-12)


def test_observe_predicts_then_updates_by_hand():
    model = StallModel(M, Markov(0.7, 1 / HOUR))
    b = Belief(0.9, 1000.0, observations=3)
    # ln 2 hours later the belief has come halfway back: 0.7 + 0.2 / 2 = 0.8; then a
    # "free" judgement: 0.8 * 0.1 / (0.8 * 0.1 + 0.2 * 0.8) = 1/3.
    t = 1000.0 + HOUR * math.log(2.0)
    b2 = observe(b, t, False, model)
    assert b2.p_occupied == pytest.approx(1 / 3)
    assert b2.t == t and b2.observations == 4 and b2.last_judged is False
    # Read later, it is again on its way to the prior.
    assert p_at(b2, t + HOUR * math.log(2.0), model) == pytest.approx(0.7 + (1 / 3 - 0.7) / 2)


def test_an_unseen_stall_is_at_the_prior():
    model = StallModel(M, Markov(0.42, 1 / HOUR))
    b = prior_belief(model)
    assert b.t is None and b.observations == 0
    assert p_at(b, 1e9, model) == 0.42
    # The first observation updates the prior itself.
    assert observe(b, 5.0, True, model).p_occupied == pytest.approx(
        0.42 * 0.9 / (0.42 * 0.9 + 0.58 * 0.2)
    )


def test_agreeing_passes_never_make_a_belief_certain():
    model = StallModel(Measurement(0.01, 0.01), Markov(0.5, 0.0))
    b = replay(((float(i), True) for i in range(50)), model)
    assert b.p_occupied == P_MAX < 1.0
    # ... so that contrary evidence still moves it.
    b2 = replay(((100.0 + i, False) for i in range(5)), model, start=b)
    assert b2.p_occupied < 0.5


def test_a_contrary_pass_is_outvoted_only_while_the_agreeing_ones_are_fresh():
    model = StallModel(Measurement(0.05, 0.05), Markov.from_turnover(0.7, 0.5))
    agreeing = [(i * 600.0, True) for i in range(5)]
    b5 = replay(agreeing, model)
    # With passes 10 minutes apart the belief settles where one pass's evidence balances
    # ten minutes of decay (rate 0.5 / (2 * 0.7 * 0.3) = 1.19/h): ~0.997, not 1.
    assert 0.99 < b5.p_occupied < P_MAX
    # By hand: a minute later it has relaxed to 0.7 + 0.2969 * exp(-0.01984) = 0.9910,
    # odds 110.4; a "free" judgement (likelihood ratio 0.05 / 0.95) -> odds 5.81, p 0.853.
    soon = replay([*agreeing, (2460.0, False)], model)
    assert soon.p_occupied == pytest.approx(0.8531, abs=1e-4)
    # Ten minutes on: 0.7 + 0.2969 * exp(-0.1984) = 0.9435, odds 16.7 -> 0.879, p 0.467.
    # The car may well have left since: the past counts as much as it is fresh.
    late = replay([*agreeing, (3000.0, False)], model)
    assert late.p_occupied == pytest.approx(0.4674, abs=1e-4)
    assert replay([(0.0, False)], model).p_occupied < 0.15


def test_belief_map_out_of_order_equals_in_order():
    model = StallModel(Measurement(0.08, 0.12), Markov.from_turnover(0.6, 1.0))
    rng = np.random.default_rng(3)
    obs = [
        (float(t), bool(j))
        for t, j in zip(np.sort(rng.uniform(0, 4 * HOUR, 40)), rng.random(40) < 0.6, strict=True)
    ]
    in_order = BeliefMap(lambda sid: model)
    for t, j in obs:
        in_order.observe("A-001", t, j)
    shuffled = BeliefMap(lambda sid: model)
    for i in rng.permutation(len(obs)):
        shuffled.observe("A-001", *obs[i])
    assert shuffled.recomputed > 0
    a, b = in_order.belief("A-001"), shuffled.belief("A-001")
    assert a.p_occupied == pytest.approx(b.p_occupied, abs=1e-12)
    assert a.t == b.t == obs[-1][0]
    assert a.observations == b.observations == 40
    assert replay(obs, model).p_occupied == pytest.approx(a.p_occupied, abs=1e-12)


def test_belief_map_forgets_beyond_the_horizon():
    model = StallModel(M, Markov.from_turnover(0.5, 1.0))  # rate 2/h: horizon ~4.6 h
    bm = BeliefMap(lambda sid: model)
    bm.observe("S-001", 0.0, True)
    bm.observe("S-001", 10 * HOUR, False)
    assert [t for t, _ in bm.history["S-001"]] == [10 * HOUR]
    # A late observation from before the horizon has (almost) no influence any more.
    late = bm.observe("S-001", 1.0, True)
    assert late.p_occupied == pytest.approx(update(0.5, False, M), abs=1e-3)


def test_observe_message_uses_the_segment_end():
    model = StallModel(M, Markov(0.5, 1 / HOUR))
    bm = BeliefMap(lambda sid: model)
    msg = {
        "segment": {"t_start": 100.0, "t_end": 130.0},
        "stalls": [{"id": "A-001", "occupied": True}, {"id": "A-002", "occupied": False}],
    }
    out = dict(bm.observe_message(msg))
    assert out["A-001"].t == 130.0
    assert out["A-001"].p_occupied == pytest.approx(0.45 / 0.55)
    assert out["A-002"].p_occupied == pytest.approx(1 / 9)
    assert bm.p_at("A-003", 130.0) == 0.5  # never seen: the prior
