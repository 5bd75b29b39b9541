import numpy as np

from agent.car.points import Poses, ProjectedPoints
from agent.car.segmenter import Segmenter, SegmenterParams


def path_poses(t, x, y, heading_rad, speed=3.0):
    n = len(t)
    return Poses(
        t=np.asarray(t, float),
        x_m=np.asarray(x, float),
        y_m=np.asarray(y, float),
        heading_rad=np.asarray(heading_rad, float),
        speed_mps=np.full(n, speed),
    )


def points_at(t):
    t = np.asarray(t, float)
    n = len(t)
    z = np.zeros(n)
    return ProjectedPoints(
        t=t,
        x_m=z,
        y_m=z,
        fwd_m=z,
        left_m=z,
        sensor=np.zeros(n, np.int16),
        dyn_prop=np.ones(n, np.int8),
        ground_speed_mps=z,
        rcs_dbsm=z,
        prob_exist=z,
    )


def u_turn_trip(dt=0.1, v=3.0, straight_m=60.0, radius_m=6.0):
    """East along y=0, a left U-turn of radius r, west along y=2r."""
    t, x, y, h = [], [], [], []
    s = 0.0
    total = straight_m * 2 + np.pi * radius_m
    while s <= total:
        if s <= straight_m:
            px, py, ph = s, 0.0, 0.0
        elif s <= straight_m + np.pi * radius_m:
            a = (s - straight_m) / radius_m
            px, py, ph = straight_m + radius_m * np.sin(a), radius_m * (1 - np.cos(a)), a
        else:
            d = s - straight_m - np.pi * radius_m
            px, py, ph = straight_m - d, 2 * radius_m, np.pi
        t.append(len(t) * dt)
        x.append(px)
        y.append(py)
        h.append(ph)
        s += v * dt
    return path_poses(t, x, y, h, v)


def test_u_turn_gives_two_segments_and_no_stub():
    poses = u_turn_trip()
    seg = Segmenter()
    seg.push_points(points_at(poses.t))
    seg.push_poses(poses)
    out = seg.close()
    assert [s.close_reason for s in out] == ["heading", "end"]
    first, second = out
    # The first pass ends in the turn, once the heading has passed 90 degrees.
    assert np.degrees(first.poses.heading_rad[-1]) > 90
    assert np.degrees(first.poses.heading_rad[-2]) <= 90
    # The second starts where the first ended and runs to the end of the west pass.
    assert second.poses.t[0] == first.poses.t[-1]
    assert second.poses.x_m[-1] < 1.0
    # Every point lies in a segment.
    assert len(first.points) + len(second.points) >= len(poses)


def test_incremental_equals_all_at_once():
    poses = u_turn_trip()
    a = Segmenter()
    a.push_poses(poses)
    whole = a.close()
    b = Segmenter()
    for i in range(0, len(poses), 7):
        b.push_poses(poses.take(slice(i, i + 7)))
    pieces = b.close()
    assert len(whole) == len(pieces)
    for s1, s2 in zip(whole, pieces, strict=True):
        np.testing.assert_array_equal(s1.poses.t, s2.poses.t)
        assert s1.close_reason == s2.close_reason


def test_gps_outage_cuts_and_drops_points_in_the_gap():
    t = np.concatenate([np.arange(0, 10, 0.1), np.arange(20, 30, 0.1)])
    poses = path_poses(t, t * 3.0, np.zeros_like(t), np.zeros_like(t))
    seg = Segmenter(SegmenterParams(max_gap_s=3.0))
    seg.push_points(points_at(np.arange(0, 30, 0.05)))
    seg.push_poses(poses)
    out = seg.close()
    assert [s.close_reason for s in out] == ["gps_outage", "end"]
    assert out[0].t_end < 10 and out[1].t_start >= 20
    for s in out:
        assert np.all((s.points.t >= s.t_start) & (s.points.t <= s.t_end))


def test_max_length_and_duration():
    t = np.arange(0, 100, 0.1)
    poses = path_poses(t, t * 10.0, np.zeros_like(t), np.zeros_like(t), 10.0)
    seg = Segmenter(SegmenterParams(max_length_m=250.0))
    seg.push_poses(poses)
    out = seg.close()
    assert len(out) == 4  # 1000 m in pieces of at most 250 m
    # The cut pose is shared by both sides, so a piece may overrun by one GPS step.
    assert all(np.ptp(s.poses.x_m) <= 250.0 + 1.0 + 1e-9 for s in out)
    seg = Segmenter(SegmenterParams(max_duration_s=30.0))
    seg.push_poses(path_poses(t, t, np.zeros_like(t), np.zeros_like(t), 1.0))
    out = seg.close()
    assert [s.close_reason for s in out] == ["max_duration"] * 3 + ["end"]


def test_segment_waits_for_its_points():
    poses = u_turn_trip()
    seg = Segmenter()
    seg.push_poses(poses)
    # Nothing is handed out before the watermark passes the first segment's end.
    assert seg.pop_ready(watermark_t=1.0) == []
    ready = seg.pop_ready(watermark_t=float(poses.t[-1]))
    assert len(ready) == 1
    t_cut = ready[0].t_end
    assert t_cut < poses.t[-1]


def test_straight_drive_with_heading_noise_is_not_cut():
    rng = np.random.default_rng(1)
    t = np.arange(0, 60, 0.1)
    h = np.radians(rng.normal(0, 5, t.size))
    poses = path_poses(t, t * 3, np.zeros_like(t), h)
    seg = Segmenter()
    seg.push_poses(poses)
    assert [s.close_reason for s in seg.close()] == ["end"]
