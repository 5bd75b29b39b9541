"""agent.detect.memory: what one segment leaves for the next segment's registration."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.detect.memory import RegistrationMemory
from agent.detect.occupancy import SegmentResult, StallJudgement, detect_segment
from agent.detect.params import DetectParams, RegistrationParams, SegmentPriors
from agent.detect.synthetic import Row, six_srr_vehicle, stall_map, synth_segment
from agent.points import Poses, ProjectedPoints, Segment

VEHICLE = six_srr_vehicle()
ROW = [True, True, True, False, True, True, False, True, True, True, False, False, True, True]


def _segment(t0: float, t1: float) -> Segment:
    t = np.array([t0, t1])
    poses = Poses(t, np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2))
    return Segment(0, ProjectedPoints.empty(), poses, "end")


def _result(bias_xy, t_end, aliases, stalls, pitch=2.6) -> SegmentResult:
    return SegmentResult(
        stalls=[StallJudgement(k, p >= 0.5, p) for k, p in stalls.items()],
        diagnostics={
            "registration": {
                "points_used": 100,
                "bias_end_xy_m": list(bias_xy),
                "t_end": t_end,
                "tangent_end": [1.0, 0.0],
                "aliases": [(o, w) for o, w, _ in aliases],
                "pitch_m": pitch,
                "confidence": max(w for _, w, _ in aliases),
            },
            "judged_under_aliases": [{"offset_m": o, "weight": w, "p": p} for o, w, p in aliases],
        },
    )


def test_nothing_known_gives_no_priors():
    assert RegistrationMemory().priors_for(_segment(0.0, 10.0)) == SegmentPriors()


def test_the_bias_and_the_stalls_are_carried_on():
    mem = RegistrationMemory()
    res = _result((1.2, -0.4), 100.0, [(0.0, 1.0, {"A": 0.99, "B": 0.02})], {"A": 0.99})
    mem.update(_segment(60.0, 101.0), res)
    rp = RegistrationParams()
    priors = mem.priors_for(_segment(130.0, 160.0), rp)
    (h,) = priors.hypotheses
    assert h.weight == pytest.approx(1.0)
    # the bias as it was, and when: the registration carries it on to each stretch
    assert h.prior_xy == pytest.approx((1.2, -0.4)) and h.prior_t == 100.0
    # the single-prior fields: decayed to this segment's start, the spread grown
    rho = np.exp(-30.0 / rp.bias_tau_s)
    assert priors.prior_xy == pytest.approx((1.2 * rho, -0.4 * rho))
    assert mem.registration_sd_m < priors.prior_xy_sigma_m < rp.prior_sigma_m
    prior = dict(h.stall_prior)
    # kept off certainty (an earlier judgement errs now and then), a little turnover
    assert 0.85 < prior["A"] < 0.9 and 0.1 < prior["B"] < 0.15
    # an hour later a stall has about even odds of having changed... towards 0.5
    later = dict(mem.priors_for(_segment(3700.0, 3710.0)).hypotheses[0].stall_prior)
    assert abs(later["A"] - 0.5) < abs(prior["A"] - 0.5)


def test_a_segment_that_registered_nothing_does_not_erase_the_bias():
    mem = RegistrationMemory()
    mem.update(_segment(0.0, 30.0), _result((0.8, 0.1), 30.0, [(0.0, 1.0, {})], {}))
    stub = SegmentResult(diagnostics={"registration": {"points_used": 0}})
    mem.update(_segment(30.0, 36.0), stub)
    assert mem.bias == pytest.approx((0.8, 0.1, 30.0))


def test_an_unsure_pass_leaves_each_alias_as_a_hypothesis():
    mem = RegistrationMemory()
    aliases = [(0.0, 0.6, {"A": 0.9}), (2.6, 0.4, {"A": 0.1}), (-2.6, 0.001, {"A": 0.5})]
    mem.update(_segment(0.0, 30.0), _result((-1.0, 0.0), 30.0, aliases, {"A": 0.58}))
    hs = mem.priors_for(_segment(40.0, 60.0)).hypotheses
    assert len(hs) == 2  # the negligible alias is dropped
    assert sum(h.weight for h in hs) == pytest.approx(1.0)
    (a, b) = sorted(hs, key=lambda h: -h.weight)
    # each alias's bias, carried on alike (here: standing still, the bias process's decay)
    assert a.prior_xy[0] < 0.0 < b.prior_xy[0]
    assert 0.8 * 2.6 < b.prior_xy[0] - a.prior_xy[0] <= 2.6 + 1e-9
    assert dict(a.stall_prior)["A"] > 0.8 and dict(b.stall_prior)["A"] < 0.2
    # folded into one: the chosen alias, its doubt in the spread
    one = dataclasses.replace(mem, alias_hypotheses=False)
    (h,) = one.priors_for(_segment(40.0, 60.0)).hypotheses
    assert h.prior_xy[0] == pytest.approx(-1.0) and h.prior_sigma_m > 1.0


def test_old_stalls_are_forgotten():
    mem = RegistrationMemory(max_age_s=100.0)
    mem.update(_segment(0.0, 10.0), _result((0.0, 0.0), 10.0, [(0.0, 1.0, {})], {"A": 0.9}))
    mem.update(_segment(500.0, 510.0), _result((0.0, 0.0), 510.0, [(0.0, 1.0, {})], {"B": 0.9}))
    prior = dict(mem.priors_for(_segment(520.0, 530.0)).hypotheses[0].stall_prior)
    assert "B" in prior and "A" not in prior


def test_a_second_pass_with_a_bias_past_half_a_pitch():
    """Two passes along the same row 25 s apart; between them the GPS bias has moved from
    0.2 m to 1.6 m, past half a pitch (2.6 m). Where the row's ends cannot speak (the
    stretch compared stops inside the row), the second pass alone, even with the carried
    bias as its prior, takes the nearer alias, 1.6 - 2.6 m; the first pass's stalls,
    carried by the memory, pin it to 1.6 m. Where the ends are seen, the row's end cars
    pin it even alone (the tiling stops there)."""
    rows = [Row(1, "perpendicular", 10.0, len(ROW), 2.5, ROW, "A")]
    m, truth = stall_map(rows)
    s1 = synth_segment(rows, 0.0, 55.0, seed=1, gps_bias_xy=(0.2, 0.2))
    s2 = synth_segment(rows, 0.0, 55.0, seed=2, gps_bias_xy=(1.6, 0.2), t0=1_700_000_025.0)

    def wrong(res):
        return sum(1 for s in res.stalls if s.occupied != truth[s.id])

    # a receiver of 1 m rms: the prior that makes the nearer alias the likelier one
    base = DetectParams(registration=RegistrationParams(prior_sigma_m=1.0))
    mem = RegistrationMemory()
    r1 = detect_segment(s1, VEHICLE, m, base, mem.priors_for(s1, base.registration))
    mem.update(s1, r1)
    assert wrong(r1) == 0
    pr2 = mem.priors_for(s2, base.registration)
    r2 = detect_segment(s2, VEHICLE, m, base, pr2)
    assert abs(r2.diagnostics["registration"]["shift_along_m"] - 1.6) < 0.3
    assert wrong(r2) == 0
    # the row's ends alone do it too
    alone = detect_segment(s2, VEHICLE, m, base)
    assert abs(alone.diagnostics["registration"]["shift_along_m"] - 1.6) < 0.3
    # without the ends, the carried bias alone does not do it, the carried stalls do
    cut = dataclasses.replace(
        base, registration=dataclasses.replace(base.registration, row_end_m=-2.0)
    )
    bias_only = dataclasses.replace(pr2, hypotheses=())
    alone = detect_segment(s2, VEHICLE, m, cut, bias_only)
    assert abs(alone.diagnostics["registration"]["shift_along_m"] - (1.6 - 2.6)) < 0.3
    assert wrong(alone) >= 3
    r2 = detect_segment(s2, VEHICLE, m, cut, pr2)
    assert abs(r2.diagnostics["registration"]["shift_along_m"] - 1.6) < 0.3
    assert wrong(r2) == 0


def test_the_receivers_velocity_measures_how_the_bias_moved():
    """Positions less the integrated (Doppler) velocity are the bias plus a constant."""
    t = np.arange(0.0, 30.0, 0.1)
    true_x = 3.0 * t  # 3 m/s east
    bias = np.where(t < 10, 0.5, 0.5 + 0.1 * (t - 10))  # drifts 2 m over the last 20 s
    rng = np.random.default_rng(0)
    poses = Poses(
        t,
        true_x + bias + rng.normal(0, 0.1, t.size),
        np.full(t.size, 4.0),
        np.zeros(t.size),
        np.full(t.size, 3.0) + rng.normal(0, 0.03, t.size),
    )
    from agent.detect.memory import bias_change

    d, path = bias_change(poses, 5.0, 29.0)
    assert abs(d[0] - 1.9) < 0.15 and abs(d[1]) < 0.1
    assert abs(path - 72.0) < 3.0
    assert bias_change(poses, 5.0, 40.0) is None  # the poses do not reach that far


def test_the_measured_change_tightens_the_carried_bias():
    mem = RegistrationMemory()
    t = np.arange(0.0, 20.0, 0.1)
    # the probe drives east; the bias moves by +1.5 m east between 5 s and 15 s
    bias = np.clip((t - 5.0) * 0.15, 0.0, 1.5)
    poses = Poses(t, 3.0 * t + bias, np.zeros_like(t), np.zeros_like(t), np.full_like(t, 3.0))
    first = Segment(0, ProjectedPoints.empty(), poses.take(t < 10.0), "heading")
    res = _result((0.2, 0.0), 4.0, [(0.0, 1.0, {})], {})
    mem.update(first, res)
    nxt = Segment(1, ProjectedPoints.empty(), poses.take(t >= 10.0), "end")
    mem.update(nxt, SegmentResult(diagnostics={"registration": {"points_used": 0}}))
    later = Segment(2, ProjectedPoints.empty(), poses.take(t >= 15.0), "end")
    (h,) = mem.priors_for(later).hypotheses
    assert h.prior_t == pytest.approx(15.0)
    # the bias process alone expects the 0.2 m it was, decayed; the velocity measured
    # a change of ~1.5 m; fused, the prior moves most of the way
    assert 1.0 < h.prior_xy[0] < 1.8
    assert h.prior_sigma_m < 0.6
    # a gap in the track (an outage) leaves the path between unknown: no measurement
    gap = Segment(2, ProjectedPoints.empty(), poses.take(t >= 18.0), "end")
    mem2 = RegistrationMemory()
    mem2.update(first, res)
    (h2,) = mem2.priors_for(gap).hypotheses
    assert h2.prior_xy[0] == pytest.approx(0.2) and h2.prior_t == pytest.approx(4.0)


def test_the_measured_change_weighs_the_last_passs_aliases():
    """The last pass could not tell 0.3 m from 0.3 + 2.6 m. The bias process pulls a bias
    towards zero, so over 20 s (rho ~ 0.72) a 2.9 m bias should have shrunk by ~0.8 m; the
    receiver's velocity says it did not move. That favours the small alias; a measured
    shrink of 0.8 m favours the large one."""
    t = np.arange(0.0, 30.0, 0.1)

    def weights(change_m):
        bias = np.clip((t - 5.0) / 20.0, 0.0, 1.0) * change_m
        poses = Poses(t, 3.0 * t + bias, np.zeros_like(t), np.zeros_like(t), np.full_like(t, 3.0))
        mem = RegistrationMemory()
        first = Segment(0, ProjectedPoints.empty(), poses.take(t < 5.5), "heading")
        mem.update(first, _result((0.3, 0.0), 5.0, [(0.0, 0.5, {}), (2.6, 0.5, {})], {}))
        turn = Segment(1, ProjectedPoints.empty(), poses.take((t >= 5.5) & (t < 25.0)), "turn")
        mem.update(turn, SegmentResult(diagnostics={"registration": {"points_used": 0}}))
        later = Segment(2, ProjectedPoints.empty(), poses.take(t >= 25.0), "end")
        # the bias process of a 1 m rms receiver (the figures above are its)
        hs = mem.priors_for(later, RegistrationParams(prior_sigma_m=1.0)).hypotheses
        return {bool(h.prior_xy[0] > 1.5): h.weight for h in hs}  # True: the 2.9 m alias

    held = weights(0.0)
    # a weak term (the step and the measurement's spread are ~0.9 m over 20 s and 60 m)
    assert 0.55 < held[False] < 0.7 and held[True] == pytest.approx(1 - held[False])
    shrunk = weights(-0.8)
    assert shrunk[True] > 0.55
