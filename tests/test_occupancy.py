"""agent.car.detect.occupancy: one segment in, stall judgements, gaps and clusters out.

The segments are synthetic passes (agent.car.detect.synthetic) with known answers: rows of
parked cars as radar point clouds with noise, clutter, poles and moving cars.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.car.detect.occupancy import detect_segment
from agent.car.detect.params import DetectParams, RegistrationParams
from agent.car.detect.pathframe import PathFrame
from agent.car.detect.synthetic import Row, six_srr_vehicle, stall_map, synth_segment
from agent.car.points import Poses, ProjectedPoints, Segment

VEHICLE = six_srr_vehicle()


def errors(result, truth):
    """(Type I, Type II, occupied observed, free observed), counted as docs/formats.md §8
    (error rates) counts them."""
    t1 = sum(1 for s in result.stalls if truth[s.id] and not s.occupied)
    t2 = sum(1 for s in result.stalls if not truth[s.id] and s.occupied)
    occ = sum(1 for s in result.stalls if truth[s.id])
    return t1, t2, occ, len(result.stalls) - occ


def lot_and_street(seed=0):
    rng = np.random.default_rng(seed)
    left = [True, True, False, True, True, True, True, False, False, True] * 2
    right = [True, False, True, True, False, True, True, True]
    rows = [
        Row(1, "perpendicular", 10.0, len(left), 2.5, left, "A"),
        Row(-1, "parallel", 12.0, len(right), 2.2, right, "B"),
    ]
    return rows, rng


def test_rows_with_a_map_are_judged():
    rows, _ = lot_and_street()
    seg = synth_segment(
        rows,
        0.0,
        75.0,
        seed=1,
        poles=[(30.0, -2.5)],
        # an oncoming car the radar flags, and one it wrongly calls stationary
        movers=[(80.0, 1.8, -5.0, True), (95.0, -1.6, -4.0, False)],
        gps_bias_xy=(0.8, 0.3),
    )
    m, truth = stall_map(rows)
    res = detect_segment(seg, VEHICLE, m, DetectParams())
    t1, t2, occ, free = errors(res, truth)
    assert len(res.stalls) == len(truth)  # every stall was in view
    assert occ > 10 and free > 5
    assert t1 == 0 and t2 == 0
    for s in res.stalls:
        assert 0.0 <= s.p_occupied <= 1.0 and s.occupied == (s.p_occupied >= 0.5)
    removed = res.diagnostics["removed"]
    assert removed["moving (DynProp)"] > 5
    assert removed["moving (ground speed)"] > 5  # the mislabelled mover
    # clusters on both sides, in UTM metres near the rows
    sides = {c.side for c in res.clusters}
    assert sides == {"left", "right"}
    for c in res.clusters:
        y = c.center_xy[1]
        assert (2.0 < y < 6.0) if c.side == "left" else (-5.0 < y < -1.5)


def test_one_step_method_fails_where_cars_are_close():
    """The seed paper's point: assigning mean-shift clusters to stalls (all other stalls
    free) misses cars parked side by side, which one 2 m bandwidth cluster swallows
    two at a time; the SVM gaps between clusters do not."""
    occ = [True, True, False, True, True, True, False, False, True, True, True, True]
    rows = [Row(1, "perpendicular", 10.0, len(occ), 2.5, occ, "A")]
    seg = synth_segment(rows, 0.0, 55.0, seed=4)
    m, truth = stall_map(rows)
    res = detect_segment(seg, VEHICLE, m)
    t1, t2, _, _ = errors(res, truth)
    assert t1 == 0 and t2 == 0
    # one-step: each cluster marks its nearest stall occupied, the rest are free
    centres = np.array([c.center_xy for c in res.clusters])
    nearest = np.argmin(np.linalg.norm(m.centers_m[:, None] - centres[None], axis=2), axis=0)
    one_step = {m.ids[i] for i in nearest}
    one_step_t1 = sum(1 for sid, o in truth.items() if o and sid not in one_step)
    assert len(res.clusters) < sum(occ)  # clusters are not cars
    assert one_step_t1 >= 2


def test_without_a_map_gaps_and_clusters_are_reported():
    occ = [True, True, False, True, True, False, False, True, True, True]
    rows = [Row(1, "perpendicular", 10.0, len(occ), 2.5, occ, "A")]
    seg = synth_segment(rows, 0.0, 50.0, seed=2)
    res = detect_segment(seg, VEHICLE, None)
    assert res.stalls == []
    assert res.clusters and all(c.side == "left" for c in res.clusters)
    left = [g for g in res.gaps if g.side == "left"]

    def gap_over(x_lo, x_hi):
        for g in left:
            a, b = sorted((g.start_xy[0], g.end_xy[0]))
            if a <= x_lo + 0.3 and b >= x_hi - 0.3:
                return g
        return None

    # the lone empty stall [15.2, 17.8] and the pair [23.0, 28.2]
    g1 = gap_over(15.2, 17.8)
    g2 = gap_over(23.0, 28.2)
    assert g1 is not None and g1.free_spaces == 1
    assert g2 is not None and g2.free_spaces == 2
    # between neighbours there is no free stall
    inner = [g for g in left if 10.0 < min(g.start_xy[0], g.end_xy[0]) < 33.0]
    assert sum(g.free_spaces for g in inner) == 3
    # the stretches before the first and after the last car are gaps up to the view's end
    assert any(g.free_spaces >= 3 and min(g.start_xy[0], g.end_xy[0]) < 5.0 for g in left)


def test_only_observed_stalls_are_reported():
    near = Row(1, "perpendicular", 10.0, 8, 2.5, [True, False] * 4, "A")
    behind = Row(1, "perpendicular", 10.0, 8, 8.0, [False] * 8, "C")  # a second row
    beyond = Row(1, "perpendicular", 120.0, 5, 2.5, [False] * 5, "D")  # after the pass
    far = Row(-1, "parallel", 10.0, 4, 12.0, [False] * 4, "E")  # out of range
    rows = [near, behind, beyond, far]
    seg = synth_segment(rows, 0.0, 40.0, seed=3)
    m, truth = stall_map(rows)
    res = detect_segment(seg, VEHICLE, m)
    ids = {s.id for s in res.stalls}
    assert {sid for sid in truth if sid.startswith("A")} <= ids
    assert not any(sid.startswith(("C", "D", "E")) for sid in ids)
    assert res.diagnostics["stalls_hidden"] >= 1


def test_a_silent_sensor_observes_nothing():
    rows, _ = lot_and_street()
    seg = synth_segment(rows, 0.0, 75.0, seed=5)
    right_sensors = [s.id for s in VEHICLE.sensors if s.y_m < 0]
    keep = ~np.isin(seg.points.sensor, right_sensors)
    seg = Segment(0, seg.points.take(keep), seg.poses, "end")
    m, truth = stall_map(rows)
    res = detect_segment(seg, VEHICLE, m)
    ids = {s.id for s in res.stalls}
    assert not any(sid.startswith("B") for sid in ids)  # no right-side stall is called free
    assert any(sid.startswith("A") for sid in ids)


def test_a_pole_in_an_empty_stall_does_not_fill_it():
    occ = [True, True, False, True, True]
    rows = [Row(-1, "perpendicular", 10.0, len(occ), 2.5, occ, "A")]
    pole = (10.0 + 2.5 * 2.6, -2.7)  # at the front of the empty stall
    kerb = (10.0 + 4 * 2.6, -2.6)  # and one between two cars
    seg = synth_segment(rows, 0.0, 35.0, seed=6, poles=[pole, kerb])
    m, truth = stall_map(rows)
    res = detect_segment(seg, VEHICLE, m)
    t1, t2, _, _ = errors(res, truth)
    assert t1 == 0 and t2 == 0
    assert {s.id: s.occupied for s in res.stalls}["A-003"] is False


def test_degenerate_segments():
    m, _ = stall_map([Row(1, "perpendicular", 0.0, 3, 2.5, [True] * 3)])
    one_pose = Poses(*(np.zeros(1) for _ in range(5)))
    res = detect_segment(Segment(0, ProjectedPoints.empty(), one_pose, "end"), VEHICLE, m)
    assert res.stalls == [] and res.diagnostics["skipped"]
    t = np.arange(0, 5, 0.1)
    poses = Poses(t, t * 2.0, np.zeros_like(t), np.zeros_like(t), np.full_like(t, 2.0))
    res = detect_segment(Segment(0, ProjectedPoints.empty(), poses, "end"), VEHICLE, m)
    assert res.stalls == [] and res.clusters == []  # no sensor spoke: nothing observed


def test_slow_and_fast_passes_keep_their_cars():
    """The clutter threshold follows the segment: a fast pass gives fewer points per car
    and must not lose its cars."""
    rows, _ = lot_and_street()
    m, truth = stall_map(rows)
    for speed in (1.5, 7.0):
        seg = synth_segment(rows, 0.0, 75.0, speed_mps=speed, seed=7)
        res = detect_segment(seg, VEHICLE, m)
        t1, t2, _, _ = errors(res, truth)
        assert t1 <= 1 and t2 <= 1, speed
        exp = res.diagnostics["sides"]["left"]["expected_points_per_car"]
        assert (exp > 60) if speed < 2 else (exp < 25)


def test_path_frame_follows_a_bend():
    a = np.linspace(0, np.pi / 3, 200)  # a 60 degree bend of radius 40 m
    t = np.arange(a.size) * 0.1
    poses = Poses(t, 40 * np.sin(a), 40 * (1 - np.cos(a)), a, np.full(a.size, 4.0))
    frame = PathFrame.from_poses(poses)
    assert abs(frame.length_m - 40 * np.pi / 3) < 0.5
    s = np.array([5.0, 20.0, 35.0])
    for lft in (3.0, -4.0):
        xy = frame.point(s, lft)
        s2, l2 = frame.project(xy[:, 0], xy[:, 1])
        assert np.allclose(s2, s, atol=0.1) and np.allclose(l2, lft, atol=0.05)
    # a point 3 m to the left of the path's middle lies towards the bend's centre
    mid = frame.point(np.array([20.0]), 3.0)[0]
    assert np.hypot(mid[0], mid[1] - 40) < 40


def test_params_are_frozen_dataclasses_per_stage():
    p = DetectParams()
    assert p.clustering.bandwidth("perpendicular") == 2.0
    assert p.clustering.bandwidth("parallel") == 4.5
    assert p.margins.pitch("perpendicular") == 2.6 and p.margins.pitch("parallel") == 6.5
    assert p.filters.row_depth("angled") == 5.0
    q = dataclasses.replace(p, default_kind="parallel")
    assert q.default_kind == "parallel" and p.default_kind == "perpendicular"
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.clustering.min_void_m = 1.0  # type: ignore[misc]


def test_a_turn_reports_no_stalls():
    """While the probe turns (a U-turn at a row's end) its sensors sweep the stalls at a
    slant: the method's gaps along the row mean nothing there, and the stalls are not
    reported - nor gaps in front of them."""
    rows = [Row(1, "perpendicular", 0.0, 8, 2.5, [True, False] * 4, "A")]
    m, _ = stall_map(rows)
    seg = synth_segment(rows, 0.0, 25.0, seed=8)
    straight = detect_segment(seg, VEHICLE, m)
    assert len(straight.stalls) >= 6 and straight.diagnostics["stalls_slanted"] == 0
    # the same returns, the probe swinging through 90 degrees in front of the row
    a = np.linspace(-np.pi / 4, np.pi / 4, seg.poses.t.size)
    turn = Poses(
        seg.poses.t,
        10.0 + 6.0 * np.sin(a),
        -6.0 + 6.0 * np.cos(a),
        np.pi / 2 - a,
        seg.poses.speed_mps,
    )
    res = detect_segment(Segment(0, seg.points, turn, "heading"), VEHICLE, m)
    assert res.stalls == [] and res.diagnostics["stalls_slanted"] >= 1
    assert all(g.free_spaces == 0 for g in res.gaps)


def test_with_a_map_gaps_hold_only_mapped_stalls():
    """Free kerb before a row, after it and across a side with no parking is no parking
    space: with a map, gaps are cut to the rows."""
    rows = [
        Row(
            -1,
            "perpendicular",
            20.0,
            8,
            2.5,
            [True, True, False, True, True, False, True, True],
            "A",
        )
    ]
    m, truth = stall_map(rows)
    seg = synth_segment(rows, 0.0, 60.0, seed=9)
    with_map = detect_segment(seg, VEHICLE, m)
    without = detect_segment(seg, VEHICLE, None)
    row_lo, row_hi = 20.0, 20.0 + 8 * 2.6
    for g in with_map.gaps:
        assert g.side == "right"
        for x in (g.start_xy[0], g.end_xy[0]):
            assert row_lo - 0.6 <= x <= row_hi + 0.6
    assert sum(g.free_spaces for g in with_map.gaps) == sum(not o for o in truth.values())
    # without a map the approach and the far side count as free kerb
    assert sum(g.free_spaces for g in without.gaps) > sum(g.free_spaces for g in with_map.gaps)


def test_a_large_lateral_bias_keeps_the_stalls_on_their_side():
    """A GPS 2 m off to the side puts the biased path over the aisle half of a parallel
    row: the stalls still lie on the side where their centres are, and are judged."""
    occ = [True, False, True, True, False, True]
    rows = [Row(-1, "parallel", 10.0, len(occ), 2.0, occ, "B")]
    seg = synth_segment(rows, 0.0, 60.0, seed=12, gps_bias_xy=(0.5, -2.2))
    m, truth = stall_map(rows)
    res = detect_segment(seg, VEHICLE, m)
    t1, t2, occ_n, free_n = errors(res, truth)
    assert occ_n + free_n >= len(occ) - 1
    assert t1 + t2 == 0
    assert abs(res.diagnostics["registration"]["shift_left_m"] - (-2.2)) < 0.6
    # the row came near the biased path: it was moved across first, and what the message
    # places (cluster centres, gap ends) is still given in the map's frame, on the row
    assert res.diagnostics["prealign_left_m"]["applied"]
    ys = [c.center_xy[1] for c in res.clusters] + [
        p[1] for g in res.gaps for p in (g.start_xy, g.end_xy)
    ]
    # the row's front (the side facing the path)
    front_y = max(float(poly[:, 1].max()) for poly in m.polygons_m)
    assert ys and all(abs(y - front_y) < 0.8 for y in ys), (ys, front_y)  # not 2.2 m off


@pytest.mark.parametrize("bias, seed", [(1.3, 3), (-1.3, 4)])
def test_what_stands_on_the_islands_past_a_rows_ends_is_no_car(bias, seed):
    """A hedge (a line of returns) on the island past either end of a row, 2.75 m behind
    the cars' fronts. Taken as cars' faces, it stands where the map has no stall and pulls
    the registration a pitch over when the bias is past half a pitch; the registration
    compares only what lies near the row's faces."""
    occ = [True, True, False, True, True, True, False, True, False, True, True, False, True, True]
    rows = [Row(1, "perpendicular", 10.0, len(occ), 2.5, occ, "A")]
    x_end = 10.0 + len(occ) * 2.6
    hedge = np.arange(0.6, 2.4, 0.3)
    poles = [(10.0 - x, 2.5 + 2.75) for x in hedge] + [(x_end + x, 2.5 + 2.75) for x in hedge]
    seg = synth_segment(rows, 0.0, x_end + 10.0, seed=seed, gps_bias_xy=(bias, 0.0), poles=poles)
    m, truth = stall_map(rows)
    res = detect_segment(seg, VEHICLE, m)
    assert abs(res.diagnostics["registration"]["shift_along_m"] - bias) < 0.3
    assert res.diagnostics["registration_points_dropped"] > 100
    assert errors(res, truth)[:2] == (0, 0)
    naive = detect_segment(
        seg, VEHICLE, m, DetectParams(registration=RegistrationParams(max_depth_m=0.0))
    )
    assert abs(naive.diagnostics["registration"]["shift_along_m"] - bias) > 2.0


@pytest.mark.parametrize("speed", [1.5, 4.0])
def test_cell_seeds_judge_as_every_point_seeds(speed):
    """Mean-shift seeded a cell of an eighth of the bandwidth judges the stalls as seeded
    at every point (scikit-learn's default), on a lot row with long runs of cars (where the flat
    kernel's modes settle where the seeds lead them) and a parallel row."""
    rows, _ = lot_and_street()
    m, truth = stall_map(rows)
    seg = synth_segment(rows, 0.0, 75.0, speed_mps=speed, seed=3, poles=[(30.0, -2.5)])
    every = dataclasses.replace(
        DetectParams(),
        clustering=dataclasses.replace(DetectParams().clustering, seed_cell_fraction=0.0),
    )
    a = detect_segment(seg, VEHICLE, m)
    b = detect_segment(seg, VEHICLE, m, every)
    assert len(a.stalls) == len(truth) and len(a.clusters) > 10
    assert [s.occupied for s in a.stalls] == [s.occupied for s in b.stalls]
    assert (
        max(abs(s.p_occupied - t.p_occupied) for s, t in zip(a.stalls, b.stalls, strict=True))
        < 0.05
    )
    assert errors(a, truth)[:2] == errors(b, truth)[:2]
