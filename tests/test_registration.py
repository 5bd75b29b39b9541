"""agent.detect.registration: registering a biased GPS to the map; and the gaps' judgement
(agent.detect.judgement.gap_log_odds)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.detect import judgement, registration, stallframe
from agent.detect.judgement import GapParams
from agent.detect.occupancy import detect_segment
from agent.detect.params import DetectParams, RegistrationParams, SegmentPriors
from agent.detect.pathframe import PathFrame
from agent.detect.synthetic import Row, six_srr_vehicle, stall_map, synth_segment
from agent.points import Poses

VEHICLE = six_srr_vehicle()


def judged(res):
    return {s.id: s.occupied for s in res.stalls}


def wrong(res, truth):
    return sum(1 for sid, occ in judged(res).items() if occ != truth[sid])


@pytest.mark.parametrize(
    "kind, bias, tol",
    [
        ("perpendicular", (1.2, 0.4), 0.3),
        ("perpendicular", (-1.1, -0.5), 0.3),
        # a parallel car has ~2 m of kerb to spare in its stall: the points pin the shift
        # down only to within that, and the prior pulls it towards zero inside it
        ("parallel", (2.0, 0.0), 0.9),
    ],
)
def test_a_biased_gps_is_registered_to_the_map(kind, bias, tol):
    n = 16 if kind == "perpendicular" else 7
    rng = np.random.default_rng(int(10 * bias[0]) + 50)
    occ = list(rng.random(n) < 0.65)
    occ[0] = occ[-1] = True
    rows = [Row(1, kind, 10.0, n, 2.5 if kind == "perpendicular" else 2.2, occ, "A")]
    end = rows[0].x0 + n * rows[0].pitch_m + 10.0
    seg = synth_segment(rows, 0.0, end, seed=9, gps_bias_xy=bias)
    m, truth = stall_map(rows)
    res = detect_segment(seg, VEHICLE, m, DetectParams())
    reg = res.diagnostics["registration"]
    assert abs(reg["shift_along_m"] - bias[0]) < tol
    assert abs(reg["shift_left_m"] - bias[1]) < 0.5
    # no stall judged wrong with any confidence; at most one left in doubt (a parallel
    # stall beside a car, seen for few cycles through the gaps between the wedges)
    doubt = [s for s in res.stalls if s.occupied != truth[s.id]]
    assert len(doubt) <= (1 if kind == "parallel" else 0)
    assert all(0.3 < s.p_occupied < 0.7 for s in doubt)
    # reported positions are corrected into the map's frame: a cluster sits over a car
    car_x = [10.0 + (i + 0.5) * rows[0].pitch_m for i, o in enumerate(occ) if o]
    for c in res.clusters:
        assert min(abs(c.center_xy[0] - x) for x in car_x) < rows[0].pitch_m


def test_without_registration_half_a_pitch_of_bias_is_wrong():
    occ = [True, False, True, True, False, False, True, True, False, True, True, True]
    rows = [Row(1, "perpendicular", 10.0, len(occ), 2.5, occ, "A")]
    seg = synth_segment(rows, 0.0, 50.0, seed=10, gps_bias_xy=(1.3, 0.0))
    m, truth = stall_map(rows)
    off = detect_segment(
        seg, VEHICLE, m, DetectParams(registration=RegistrationParams(enabled=False))
    )
    on = detect_segment(seg, VEHICLE, m, DetectParams())
    assert wrong(off, truth) >= 2
    assert wrong(on, truth) == 0


def test_beyond_half_a_pitch_the_prior_decides():
    """A bias of 2.2 m is one 2.6 m pitch minus 0.4 m: inside a row of equal stalls either
    explains the points as well, so where the row's ends do not speak (the stretch
    compared stops inside the row) the points alone register it as -0.4 m (the smaller
    shift). The bias known from an earlier segment, given as the prior, picks the right
    one; and so do the row's ends where they are seen (the end car a pitch past the row
    under the wrong alias)."""
    occ = [True, True, True, False, True, True, False, True, True, True]
    rows = [Row(1, "perpendicular", 10.0, len(occ), 2.5, occ, "A")]
    seg = synth_segment(rows, 0.0, 45.0, seed=11, gps_bias_xy=(2.2, 0.0))
    m, truth = stall_map(rows)
    inside = DetectParams(registration=RegistrationParams(row_end_m=-2.0))
    alone = detect_segment(seg, VEHICLE, m, inside)
    assert abs(alone.diagnostics["registration"]["shift_along_m"] - (2.2 - 2.6)) < 0.3
    assert wrong(alone, truth) >= 2
    ends = detect_segment(seg, VEHICLE, m, DetectParams())
    assert abs(ends.diagnostics["registration"]["shift_along_m"] - 2.2) < 0.3
    assert wrong(ends, truth) == 0
    told = detect_segment(seg, VEHICLE, m, inside, SegmentPriors(prior_xy=(1.9, 0.1)))
    reg = told.diagnostics["registration"]
    assert abs(reg["shift_along_m"] - 2.2) < 0.3
    assert abs(reg["bias_xy_m"][0] - 2.2) < 0.3  # for the next segment's prior
    assert wrong(told, truth) == 0


def test_register_along_directly():
    # points from cars in stalls 0, 1, 3 of a 2.6 m row, the map 0.9 m behind them
    geo = stallframe.StallGeometry(
        side=np.ones(6, int),
        s0=np.arange(6) * 2.6,
        s1=np.arange(6) * 2.6 + 2.6,
        front=np.full(6, 2.5),
        depth=np.full(6, 5.0),
    )
    rng = np.random.default_rng(0)
    cars = [0, 1, 3, 5]
    pts = np.concatenate([i * 2.6 + 1.3 + rng.uniform(-0.9, 0.9, 80) for i in cars]) + 0.9
    shift, info = registration.register_along(
        pts, np.ones(pts.size, int), geo, np.ones(6, bool), RegistrationParams()
    )
    assert abs(shift - 0.9) < 0.15 and info["confidence"] > 0.5
    off, _ = registration.register_along(
        pts, np.ones(pts.size, int), geo, np.ones(6, bool), RegistrationParams(enabled=False)
    )
    assert off == 0.0


def test_judge_is_smooth_in_the_evidence():
    geo = stallframe.StallGeometry(
        side=np.ones(3, int),
        s0=np.array([0.0, 2.6, 5.2]),
        s1=np.array([2.6, 5.2, 7.8]),
        front=np.full(3, 2.5),
        depth=np.full(3, 5.0),
    )
    rng = np.random.default_rng(1)
    # a car in stall 0, nothing in stall 1, a lone bollard in stall 2
    s = np.concatenate([rng.uniform(0.4, 2.2, 60), rng.normal(6.5, 0.05, 30)])
    lft = np.concatenate([rng.uniform(2.8, 3.2, 60), np.full(30, 2.7)])
    gaps = {1: [(2.2, 6.4)]}
    z, ev = judgement.gap_log_odds(geo, np.arange(3), 0.0, gaps, s, lft, {1: 50.0}, GapParams())
    p = 1 / (1 + np.exp(-z))
    assert p[0] > 0.95  # a car
    assert p[1] < 0.05  # free: in the gap, no returns
    assert p[0] > p[2] > p[1]  # half in the gap, a spot of returns: in between
    assert ev["free_fraction"].min() >= 0.0 and ev["free_fraction"].max() <= 1.0
    assert ev["support"][2] < ev["support"][0]
    # a stronger gap weight sharpens, not flips, the judgement
    sharp = GapParams(gap_weight=16.0)
    z2, _ = judgement.gap_log_odds(geo, np.arange(3), 0.0, gaps, s, lft, {1: 50.0}, sharp)
    p2 = 1 / (1 + np.exp(-z2))
    assert p2[1] < p[1] and p2[0] >= 0.95


def test_covered_fraction_and_union():
    u = judgement.union([(3.0, 4.0), (0.0, 1.0), (0.5, 2.0)])
    assert u == [(0.0, 2.0), (3.0, 4.0)]
    assert judgement.covered_fraction(1.0, 3.0, u) == pytest.approx(0.5)
    assert judgement.covered_fraction(5.0, 6.0, u) == 0.0
    assert judgement.covered_fraction(0.0, 4.0, u) == pytest.approx(0.75)


ALIAS_ROW = [True, True, True, False, True, True, False, True, True, True, False, False, True, True]


def _alias_case(bias: float, seed: int = 11):
    rows = [Row(1, "perpendicular", 10.0, len(ALIAS_ROW), 2.5, ALIAS_ROW, "A")]
    seg = synth_segment(rows, 0.0, 55.0, seed=seed, gps_bias_xy=(bias, 0.0))
    m, truth = stall_map(rows)
    return seg, m, truth


def test_the_stalls_seen_before_pin_the_pitch_alias():
    """Cars do not move between two passes minutes apart: the pattern of full and empty
    stalls seen before is a fingerprint that does not repeat with the pitch. Given as the
    registration's occupancy prior, it finds a bias of 2.2 m where the points and the bias
    prior alone pick 2.2 - 2.6 m (the row's ends left out: the stretch compared stops
    inside the row)."""
    seg, m, truth = _alias_case(2.2)
    inside = DetectParams(registration=RegistrationParams(row_end_m=-2.0))
    alone = detect_segment(seg, VEHICLE, m, inside)
    assert abs(alone.diagnostics["registration"]["shift_along_m"] - (2.2 - 2.6)) < 0.3
    assert wrong(alone, truth) >= 3
    seen = tuple((sid, 0.9 if occ else 0.1) for sid, occ in truth.items())
    told = detect_segment(seg, VEHICLE, m, inside, SegmentPriors(stall_prior=seen))
    reg = told.diagnostics["registration"]
    assert abs(reg["shift_along_m"] - 2.2) < 0.3
    assert reg["confidence"] > 0.95 and reg["aliases"][0][0] == 0.0
    assert wrong(told, truth) == 0


def test_an_unsure_alias_makes_an_unsure_judgement():
    """Half a pitch of bias: the two aliases explain the row about equally. Each stall is
    judged under both, weighted: inside a run of equal stalls the aliases agree and the
    judgement stays sure; where a free stall meets an occupied one it falls towards 0.5."""
    seg, m, truth = _alias_case(1.3)
    # the row's ends left out (they would tell the aliases apart)
    res = detect_segment(
        seg, VEHICLE, m, DetectParams(registration=RegistrationParams(row_end_m=-2.0))
    )
    reg = res.diagnostics["registration"]
    w = sorted((a[1] for a in reg["aliases"]), reverse=True)
    assert abs(sum(w) - 1.0) < 0.01 and w[0] < 0.8 and w[1] > 0.2
    p = {s.id: s.p_occupied for s in res.stalls}
    ids = sorted(p)
    # a run: the stall and its neighbours share the state, so every alias agrees
    sure = [
        ids[i]
        for i in range(1, len(ids) - 1)
        if ALIAS_ROW[i - 1] == ALIAS_ROW[i] == ALIAS_ROW[i + 1]
    ]
    assert sure and all(abs(p[k] - 0.5) > 0.35 for k in sure)
    unsure = [k for k in ids if abs(p[k] - 0.5) < 0.2]
    assert len(unsure) >= 3
    for s in res.stalls:
        assert s.occupied == (s.p_occupied >= 0.5)


def test_a_standing_probe_does_not_outweigh_the_row():
    """A probe waiting at a stop sign reports the same pole thousands of times; with the
    points weighted by the probe's speed they count as what they are, a few cycles."""
    rows = [Row(1, "perpendicular", 10.0, 12, 2.5, [True, False, True] * 4, "A")]
    geo = stallframe.StallGeometry(
        side=np.ones(12, int),
        s0=10.0 + np.arange(12) * 2.6,
        s1=10.0 + np.arange(12) * 2.6 + 2.6,
        front=np.full(12, 2.5),
        depth=np.full(12, 5.0),
    )
    rng = np.random.default_rng(3)
    cars = [i for i, o in enumerate(rows[0].occupied) if o]
    bias = 0.8
    cars_s = np.concatenate([10 + i * 2.6 + 1.3 + rng.uniform(-0.9, 0.9, 60) for i in cars])
    # a pole at the edge of a free stall, seen 3000 times while standing
    pole_s = rng.normal(10 + 4 * 2.6 + 0.3, 0.05, 3000)
    pts = np.concatenate([cars_s, pole_s]) + bias
    w = np.concatenate([np.ones(cars_s.size), np.full(pole_s.size, 0.01)])
    side = np.ones(pts.size, int)
    use = np.ones(12, bool)
    t = np.linspace(0, 20, 50)
    s_path = np.linspace(0, 50, 50)
    # the weighting under test, with the prior held at 1 m (a wider one lets each window
    # follow its own points more, the pole's included)
    # and each window's shift as free to wander as a raw GPS track's bias (a rigid track's
    # chain holds the windows together, which hides the pole's tug)
    p = RegistrationParams(prior_sigma_m=1.0)
    _, kv, _ = registration.register_along_path(
        pts, side, geo, use, s_path, t, p, pt_w=w, rigid_track=False
    )
    # still worth 30 points at a stall's edge: it tugs its window a little
    assert np.all(np.abs(kv - bias) < 0.5)
    _, kv_raw, _ = registration.register_along_path(
        pts, side, geo, use, s_path, t, p, rigid_track=False
    )
    assert np.max(np.abs(kv_raw - bias)) > 1.5  # unweighted, it drags the row a pitch over


def test_a_car_where_the_map_has_no_stall_does_not_break_the_registration():
    """Two groups of stalls with a driveway between them, and a car standing in the
    driveway: the map has no stall there, but a car there is possible (an unmapped box),
    so the shift is still found."""
    a = Row(-1, "parallel", 10.0, 4, 2.2, [True, False, True, True], "A")
    b = Row(-1, "parallel", 10.0 + 4 * 6.5 + 8.0, 4, 2.2, [True, True, False, True], "B")
    blocker = Row(-1, "parallel", 10.0 + 4 * 6.5 + 1.0, 1, 2.2, [True], "X")
    seg = synth_segment([a, b, blocker], 0.0, 80.0, seed=5, gps_bias_xy=(1.4, 0.0))
    m, truth = stall_map([a, b])
    res = detect_segment(seg, VEHICLE, m, DetectParams())
    assert abs(res.diagnostics["registration"]["shift_along_m"] - 1.4) < 0.8
    assert wrong(res, truth) == 0


def test_row_angle():
    """The row of a stall is the line to its nearest neighbour: along the path it is at
    0 degrees, across it at 90, whatever the stalls' kind."""
    rows = [Row(1, "perpendicular", 0.0, 5, 2.5, [False] * 5, "A")]
    m, _ = stall_map(rows)
    t = np.arange(0, 10, 0.1)
    along = Poses(t, t * 2.0, np.zeros_like(t), np.zeros_like(t), np.full_like(t, 2.0))
    fr = PathFrame.from_poses(along)
    assert np.all(stallframe.row_angle_deg(m, stallframe.stall_geometry(m, fr), fr) < 5.0)
    across = Poses(t, np.full_like(t, 6.0), t * 2.0 - 12.0, np.full_like(t, np.pi / 2), t * 0 + 2)
    fr = PathFrame.from_poses(across)
    assert np.all(stallframe.row_angle_deg(m, stallframe.stall_geometry(m, fr), fr) > 80.0)


@pytest.mark.parametrize("bias, seed", [(1.5, 3), (-1.5, 4)])
def test_the_rows_ends_tell_the_pitch_aliases_apart(bias, seed):
    """A bias of 1.5 m on a 2.6 m pitch: inside the row, 1.5 - 2.6 m explains the points as
    well, and the prior prefers it. But the tiling stops at the row's ends: under the wrong
    alias the end car stands a pitch past the row, where the map has no stall. With the
    row's ends in the comparison the right alias wins; with them cut off, the wrong one."""
    occ = [True, True, False, True, True, True, False, True, False, True, True, False, True, True]
    rows = [Row(1, "perpendicular", 10.0, len(occ), 2.5, occ, "A")]
    seg = synth_segment(rows, 0.0, 10.0 + len(occ) * 2.6 + 10.0, seed=seed, gps_bias_xy=(bias, 0))
    m, truth = stall_map(rows)
    res = detect_segment(seg, VEHICLE, m, DetectParams())
    assert abs(res.diagnostics["registration"]["shift_along_m"] - bias) < 0.3
    assert wrong(res, truth) == 0
    cut = detect_segment(
        seg, VEHICLE, m, DetectParams(registration=RegistrationParams(row_end_m=-2.0))
    )
    other = bias - np.sign(bias) * 2.6  # the nearer alias
    assert abs(cut.diagnostics["registration"]["shift_along_m"] - other) < 0.3
    assert wrong(cut, truth) >= 3


def test_coarse_lateral_profile_finds_a_row_that_crossed_the_path():
    # A parallel row whose front the map puts 2 m right of the path; the GPS track runs 3 m
    # right of the truth, so the cars' flanks come out 1 m LEFT of the path; deeper returns
    # (the cars' ends, the kerb) lie beyond the flanks as the probe really saw them.
    from agent.detect.registration import coarse_lateral_profile
    from agent.detect.stallframe import StallGeometry

    n = 12
    s0 = np.arange(n) * 6.5
    geo = StallGeometry(
        side=-np.ones(n, int), s0=s0, s1=s0 + 6.5, front=np.full(n, 2.0), depth=np.full(n, 2.5)
    )
    rng = np.random.default_rng(3)
    s_face = rng.uniform(0, n * 6.5, 600)
    l_face = 1.0 + rng.normal(0, 0.15, 600)  # flanks: the leading edge
    s_deep = rng.uniform(0, n * 6.5, 400)
    l_deep = 1.0 - rng.uniform(0.5, 3.0, 400)  # deeper, away from the true path
    ks, kv = coarse_lateral_profile(
        np.concatenate([s_face, s_deep]), np.concatenate([l_face, l_deep]), geo, 5.0, 40.0
    )
    # the stalls' signed front (-2) must move to the flanks (+1): +3 m, within the band's
    # half width (the registration that follows does the rest)
    assert ks.size >= 2 and np.all(np.abs(kv - 3.0) <= 0.4), kv
    # no points near any stall: no shift
    ks0, kv0 = coarse_lateral_profile(np.array([500.0]), np.array([1.0]), geo, 5.0, 40.0)
    assert kv0.tolist() == [0.0]
