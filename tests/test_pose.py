"""PoseTrack (agent/geo/pose.py) and ClockSync (agent/geo/clock.py): the pose of the car on
the GPS clock, and the host clock mapped onto it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pyproj import Geod

from agent.geo.clock import ClockSync
from agent.geo.pose import R_NO_HEADING, R_NOT_INCREASING, PoseTrack
from agent.geo.projection import UtmProjection
from agent.gps.fixes import Fixes

ANN_ARBOR = (42.2808, -83.7430)
PROJ = UtmProjection.for_point(*ANN_ARBOR)
X0, Y0 = (float(v) for v in PROJ.forward(*ANN_ARBOR))
T0 = 1_700_000_000.0


def fixes_from_grid(t, x, y, speed, heading_rad=None, true_heading_rad=None, t_host=None):
    """Fixes for a car whose antenna is at UTM (x, y), moving along grid heading heading_rad
    (counter-clockwise from east); the course written into the fix is the *true* course,
    i.e. with the meridian convergence put back in, as a receiver reports it."""
    t = np.asarray(t, float)
    n = t.size
    lon, lat = PROJ.inverse(np.asarray(x, float), np.asarray(y, float))
    conv = PROJ.convergence_deg(lat, lon)

    def course(h):
        if h is None:
            return np.full(n, np.nan)
        return (90.0 - np.degrees(np.broadcast_to(h, (n,))) + conv) % 360.0

    return Fixes(
        t_utc=t,
        t_host=np.full(n, np.nan) if t_host is None else np.asarray(t_host, float),
        lat_deg=lat,
        lon_deg=lon,
        speed_mps=np.broadcast_to(np.asarray(speed, float), (n,)).copy(),
        course_deg=course(heading_rad),
        heading_deg=course(true_heading_rad),
        quality=np.ones(n, np.int8),
        hdop=np.ones(n),
    )


def drive_north(n=50, hz=10.0, v=10.0):
    t = T0 + np.arange(n) / hz
    y = Y0 + v * (t - T0)
    return fixes_from_grid(t, np.full(n, X0), y, v, heading_rad=math.pi / 2)


# -- interpolation -----------------------------------------------------------------------


def test_interpolation_at_and_between_fixes():
    track = PoseTrack(PROJ)
    poses = track.extend(drive_north())
    assert len(poses) == 50
    assert poses.x_m == pytest.approx(np.full(50, X0), abs=1e-6)
    assert poses.y_m == pytest.approx(Y0 + np.arange(50) * 1.0, abs=1e-6)
    assert poses.heading_rad == pytest.approx(np.full(50, math.pi / 2), abs=1e-9)
    x, y, h, v, ok = track.interpolate(poses.t)  # exactly at the fixes
    assert ok.all() and np.allclose(y, poses.y_m, atol=1e-9) and np.allclose(v, 10.0)
    tq = poses.t[:-1] + np.array([0.025, 0.05, 0.075] * 17)[:49]  # between fixes
    x, y, h, v, ok = track.interpolate(tq)
    assert ok.all()
    assert y == pytest.approx(Y0 + (tq - T0) * 10.0, abs=1e-6)
    assert x == pytest.approx(np.full(tq.size, X0), abs=1e-6)


def test_tolerance_drops_times_far_from_any_fix_and_gaps():
    f = drive_north()
    keep = np.ones(50, bool)
    keep[20:22] = False  # two fixes lost: a 0.3 s hole between t19 and t22
    keep[30:44] = False  # fourteen lost: a 1.5 s outage between t29 and t44
    track = PoseTrack(PROJ)
    track.extend(f.take(keep))
    assert track.tolerance_s == pytest.approx(0.1)  # 10 Hz receiver
    t = f.t_utc
    q = np.array([t[19] + 0.05, t[19] + 0.15, t[22] - 0.05, t[29] + 0.05, t[29] + 0.75])
    *_, ok = track.interpolate(q)
    assert ok.tolist() == [True, False, True, False, False]
    x, *_ = track.interpolate(q)
    assert np.isnan(x[~ok]).all()


def test_slow_receiver_gets_a_wider_tolerance():
    f = drive_north(n=10, hz=1.0)
    track = PoseTrack(PROJ)
    track.extend(f)
    assert track.tolerance_s == pytest.approx(0.6)  # 0.6 * the 1 s interval
    *_, ok = track.interpolate(f.t_utc[:-1] + 0.5)  # every mid-point is usable
    assert ok.all()
    fixed = PoseTrack(PROJ, tolerance_s=0.1)
    fixed.extend(f)
    *_, ok = fixed.interpolate(f.t_utc[:-1] + 0.5)
    assert not ok.any()


def test_just_past_the_end_is_dead_reckoned_within_tolerance():
    track = PoseTrack(PROJ)
    f = drive_north(n=5)
    track.extend(f)
    assert track.covered_until == f.t_utc[-1]
    x, y, h, v, ok = track.interpolate([f.t_utc[-1] + 0.05, f.t_utc[-1] + 0.5, T0 - 0.05])
    assert ok.tolist() == [True, False, True]
    assert y[0] == pytest.approx(Y0 + 4.0 + 0.5, abs=1e-6)
    assert y[2] == pytest.approx(Y0 - 0.5, abs=1e-6)
    empty = PoseTrack(PROJ)
    assert empty.covered_until == -math.inf
    assert not empty.interpolate([T0])[4].any()
    # Scalars and 2-d arrays keep their shape.
    x, y, h, v, ok = track.interpolate(f.t_utc[1])
    assert np.shape(x) == () and bool(ok) and float(y) == pytest.approx(Y0 + 1.0, abs=1e-6)
    *_, ok = track.interpolate(f.t_utc[:4].reshape(2, 2))
    assert ok.shape == (2, 2) and ok.all()


# -- position and heading ----------------------------------------------------------------


@pytest.mark.parametrize(
    "heading, dx, dy",
    [
        (math.pi / 2, 0.5, -1.5),  # north: the centre is 1.5 m south, 0.5 m east of it
        (0.0, -1.5, -0.5),  # east: 1.5 m west, 0.5 m south
        (math.pi, 1.5, 0.5),  # west
    ],
)
def test_antenna_offset_is_removed(heading, dx, dy):
    n = 20
    t = T0 + np.arange(n) / 10.0
    xa = X0 + 10.0 * math.cos(heading) * (t - T0)
    ya = Y0 + 10.0 * math.sin(heading) * (t - T0)
    track = PoseTrack(PROJ, antenna_x_m=1.5, antenna_y_m=0.5)
    p = track.extend(fixes_from_grid(t, xa, ya, 10.0, heading_rad=heading))
    assert p.x_m - xa == pytest.approx(np.full(n, dx), abs=1e-6)
    assert p.y_m - ya == pytest.approx(np.full(n, dy), abs=1e-6)


def test_heading_from_true_course_takes_out_the_convergence():
    """A car driven due *true* north in Ann Arbor (course 0) moves 1.85 deg east of grid
    north: the track's heading must match the direction of its own UTM positions."""
    geod = Geod(ellps="WGS84")
    n = 30
    lon = np.empty(n)
    lat = np.empty(n)
    lat[0], lon[0] = ANN_ARBOR
    for i in range(1, n):
        lon[i], lat[i], _ = geod.fwd(lon[i - 1], lat[i - 1], 0.0, 1.0)
    f = Fixes(
        t_utc=T0 + np.arange(n) / 10.0,
        t_host=np.full(n, np.nan),
        lat_deg=lat,
        lon_deg=lon,
        speed_mps=np.full(n, 10.0),
        course_deg=np.zeros(n),
        heading_deg=np.full(n, np.nan),
        quality=np.ones(n, np.int8),
        hdop=np.ones(n),
    )
    p = PoseTrack(None).extend(f)
    moved = math.atan2(p.y_m[-1] - p.y_m[0], p.x_m[-1] - p.x_m[0])
    assert p.heading_rad == pytest.approx(np.full(n, moved), abs=1e-5)
    assert math.degrees(moved) == pytest.approx(88.15, abs=0.02)


def test_true_heading_wins_over_course():
    n = 10
    t = T0 + np.arange(n) / 10.0
    # Crabbing (or reversing): moving east, nose pointing north. Also at standstill.
    f = fixes_from_grid(t, X0 + np.arange(n), np.full(n, Y0), 10.0, 0.0, math.pi / 2)
    p = PoseTrack(PROJ).extend(f)
    assert p.heading_rad == pytest.approx(np.full(n, math.pi / 2), abs=1e-9)
    still = fixes_from_grid(t, np.full(n, X0), np.full(n, Y0), 0.0, 2.0, math.pi / 2)
    p = PoseTrack(PROJ).extend(still)
    assert len(p) == n and p.heading_rad == pytest.approx(np.full(n, math.pi / 2), abs=1e-9)


def test_low_speed_holds_the_last_good_heading():
    rng = np.random.default_rng(0)
    moving = drive_north(n=20)
    t = T0 + 2.0 + np.arange(30) / 10.0
    # Stopped: speed 0.2 m/s and the course over ground anywhere, positions jittering.
    stopped = fixes_from_grid(
        t, X0 + rng.normal(0, 0.3, 30), Y0 + 20.0 + rng.normal(0, 0.3, 30), 0.2,
        heading_rad=rng.uniform(-math.pi, math.pi, 30),
    )  # fmt: skip
    t2 = t[-1] + 0.1 + np.arange(20) / 10.0
    east = fixes_from_grid(t2, X0 + 10 * (t2 - t2[0]), np.full(20, Y0 + 20.0), 10.0, 0.0)
    track = PoseTrack(PROJ)
    track.extend(moving)
    p = track.extend(stopped)
    assert p.heading_rad == pytest.approx(np.full(30, math.pi / 2), abs=1e-9)
    p = track.extend(east)
    assert p.heading_rad == pytest.approx(np.zeros(20), abs=1e-9)


def test_no_pose_before_the_first_heading():
    n = 10
    t = T0 + np.arange(n) / 10.0
    still = fixes_from_grid(t, np.full(n, X0), np.full(n, Y0), 0.0, heading_rad=1.0)
    track = PoseTrack(PROJ)
    assert len(track.extend(still)) == 0
    assert track.skips.counts[R_NO_HEADING] == n
    assert track.covered_until == -math.inf
    go = drive_north(n=5)
    go = fixes_from_grid(go.t_utc + 1.0, *PROJ.forward(go.lat_deg, go.lon_deg), 10.0, math.pi / 2)
    assert len(track.extend(go)) == 5


def test_creeping_from_the_start_gets_a_first_heading_from_the_fixes():
    # 1 mph north from the start, the course over ground noise (drifting anywhere), the
    # fixes 0.1 m apart and jittering by decimetres: after 5 m of chord, north.
    rng = np.random.default_rng(4)
    n = 300  # 30 s, 13 m
    t = T0 + np.arange(n) / 10.0
    y = Y0 + 0.45 * (t - T0) + rng.normal(0, 0.2, n)
    x = X0 + rng.normal(0, 0.2, n)
    crawl = fixes_from_grid(t, x, y, 0.45, heading_rad=rng.uniform(-math.pi, math.pi, n))
    track = PoseTrack(PROJ)
    p = track.extend(crawl)
    assert 0 < len(p) < n and track.skips.counts[R_NO_HEADING] == n - len(p)
    assert p.t[0] - T0 == pytest.approx(5.0 / 0.45, abs=3.0)
    # the course never agrees with itself: each further 5 m chord sets it, or it is held
    assert np.unique(p.heading_rad).size <= 3
    assert np.all(np.abs(p.heading_rad - math.pi / 2) < math.radians(8))
    # standing with the same jitter for a minute: no chord of 5 m, no heading
    still = fixes_from_grid(
        T0 + np.arange(600) / 10.0, X0 + rng.normal(0, 0.2, 600), Y0 + rng.normal(0, 0.2, 600),
        0.05, heading_rad=rng.uniform(-math.pi, math.pi, 600),
    )  # fmt: skip
    assert len(PoseTrack(PROJ).extend(still)) == 0


def test_a_creeping_probe_follows_its_course_through_a_u_turn():
    # 0.6 m/s all the way, a 6 m radius U-turn in the middle, the Doppler course a few
    # degrees off per fix: the heading turns with it (a held heading would keep the first
    # direction and place every detection after the turn mirrored across the path)
    rng = np.random.default_rng(5)
    v, r = 0.6, 6.0
    t = T0 + np.arange(0, 900) / 10.0
    s = v * (t - T0)
    straight = 15.0
    turn_len = math.pi * r
    h = np.where(s < straight, math.pi / 2, math.pi / 2 + np.clip((s - straight) / r, 0.0, math.pi))
    x = X0 + np.concatenate([[0.0], np.cumsum(v * np.cos(h[1:]) * 0.1)])
    y = Y0 + np.concatenate([[0.0], np.cumsum(v * np.sin(h[1:]) * 0.1)])
    course = h + rng.normal(0, math.radians(5.0), h.size)
    p = PoseTrack(PROJ).extend(fixes_from_grid(t, x, y, v, heading_rad=course))
    after = (p.t - T0) * v > straight + turn_len + 1.0
    assert after.sum() > 50
    back = np.degrees(p.heading_rad[after] - 3 * math.pi / 2)
    assert np.all(np.abs((back + 180) % 360 - 180) < 20)


def test_gga_only_heading_and_speed_from_displacement():
    n = 40
    t = T0 + np.arange(n) / 10.0
    d = 10.0 * (t - T0) / math.sqrt(2)
    f = fixes_from_grid(t, X0 + d, Y0 + d, np.nan)  # no speed, no course: a GGA receiver
    p = PoseTrack(PROJ).extend(f)
    # A heading needs a 2 m chord: the first fix at 2 m gives it, the ones before have none.
    assert len(p) == n - 2
    assert p.heading_rad == pytest.approx(np.full(n - 2, math.pi / 4), abs=1e-6)
    assert p.speed_mps == pytest.approx(np.full(n - 2, 10.0), abs=1e-6)


def test_heading_is_unwrapped_around_circles():
    n = 400  # two laps of a 20 m radius circle, counter-clockwise, at 10 Hz and ~6.3 m/s
    t = T0 + np.arange(n) / 10.0
    a = np.linspace(0, 4 * math.pi, n)
    h = a + math.pi / 2
    f = fixes_from_grid(t, X0 + 20 * np.cos(a), Y0 + 20 * np.sin(a), 6.3, h)
    p = PoseTrack(PROJ).extend(f)
    assert np.all(np.diff(p.heading_rad) > 0)  # never jumps back by 2 pi
    assert p.heading_rad[-1] - p.heading_rad[0] == pytest.approx(4 * math.pi, abs=1e-6)
    # Interpolating across the +-pi seam stays on the short way.
    track = PoseTrack(PROJ)
    track.extend(f)
    *_, hq, _, ok = track.interpolate((t[:-1] + t[1:]) / 2)
    assert ok.all() and np.all(np.diff(hq) > 0)


def test_non_increasing_times_are_dropped_and_counted():
    f = drive_north(n=10)
    idx = np.array([0, 1, 2, 2, 1, 3, 4])
    track = PoseTrack(PROJ)
    p = track.extend(f.take(idx))
    assert p.t.tolist() == f.t_utc[[0, 1, 2, 3, 4]].tolist()
    assert track.skips.counts[R_NOT_INCREASING] == 2


def test_projection_is_fixed_by_the_first_fix_across_a_zone_edge():
    # Driving east across 84 W, the 16/17 zone boundary: the trip stays in zone 16.
    n = 30
    lon = -84.0001 + np.arange(n) * 1e-5
    f = Fixes(
        t_utc=T0 + np.arange(n) / 10.0,
        t_host=np.full(n, np.nan),
        lat_deg=np.full(n, 42.0),
        lon_deg=lon,
        speed_mps=np.full(n, 8.3),
        course_deg=np.full(n, 90.0),
        heading_deg=np.full(n, np.nan),
        quality=np.ones(n, np.int8),
        hdop=np.ones(n),
    )
    track = PoseTrack(None)
    p = track.extend(f)
    assert track.projection.epsg == 32616
    assert np.all(np.diff(p.x_m) == pytest.approx(0.83, abs=0.01))  # no jump at the edge


# -- incremental and memory --------------------------------------------------------------


def test_extend_in_pieces_equals_all_at_once():
    rng = np.random.default_rng(5)
    n = 300
    t = T0 + np.arange(n) / 10.0
    h = np.cumsum(rng.normal(0, 0.05, n))
    speed = np.clip(5 + np.cumsum(rng.normal(0, 0.5, n)), 0, 15)
    x = X0 + np.cumsum(speed * 0.1 * np.cos(h))
    y = Y0 + np.cumsum(speed * 0.1 * np.sin(h))
    f = fixes_from_grid(t, x, y, speed, h)
    whole = PoseTrack(None, 1.2, -0.3)
    a = whole.extend(f)
    parts = PoseTrack(None, 1.2, -0.3)
    cuts = np.unique(rng.integers(0, n, 40))
    got = [parts.extend(f.take(slice(i, j))) for i, j in zip([0, *cuts], [*cuts, n], strict=True)]
    b = parts.poses
    for name in ("t", "x_m", "y_m", "heading_rad", "speed_mps"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert sum(len(g) for g in got) == len(a)
    tq = rng.uniform(t[0], t[-1], 500)
    for u, w in zip(whole.interpolate(tq), parts.interpolate(tq), strict=True):
        assert np.array_equal(u, w, equal_nan=True)


def test_trim_keeps_what_is_needed_and_bounds_memory():
    f = drive_north(n=100)
    track = PoseTrack(PROJ)
    track.extend(f)
    cut = f.t_utc[40] + 0.05
    track.trim(cut)
    assert len(track) == 60  # fix 40 (the last one before the cut) and after
    *_, ok = track.interpolate([cut, f.t_utc[39], f.t_utc[38]])
    assert ok.tolist() == [True, True, False]  # t39: within tolerance of the kept t40
    # Hours of 10 Hz driving, trimmed as the pipeline goes: the buffer stays small.
    long = PoseTrack(PROJ)
    for k in range(400):
        t = T0 + k * 5.0 + np.arange(50) / 10.0
        long.extend(fixes_from_grid(t, np.full(50, X0), Y0 + (t - T0), 10.0, math.pi / 2))
        long.trim(t[-1] - 10.0)
    assert len(long) <= 102
    assert long._buf.shape[1] <= 4096


# -- the clock ---------------------------------------------------------------------------


def _stamped(t_utc, t_host):
    n = len(t_utc)
    return Fixes(
        t_utc=np.asarray(t_utc, float),
        t_host=np.asarray(t_host, float),
        lat_deg=np.full(n, ANN_ARBOR[0]),
        lon_deg=np.full(n, ANN_ARBOR[1]),
        speed_mps=np.zeros(n),
        course_deg=np.zeros(n),
        heading_deg=np.full(n, np.nan),
        quality=np.ones(n, np.int8),
        hdop=np.ones(n),
    )


def test_clock_without_host_time_is_utc():
    c = ClockSync()
    c.update(_stamped([T0, T0 + 0.1], [np.nan, np.nan]))
    assert not c.has_host_time and c.offset_s == 0.0
    assert c.to_gps(np.array([T0 + 5.0]))[0] == T0 + 5.0


def test_clock_offset_is_the_low_edge_of_the_latency():
    rng = np.random.default_rng(1)
    t = T0 + np.arange(600) / 10.0
    latency = 0.030 + rng.exponential(0.025, t.size)  # 30 ms minimum, jittery, positive
    c = ClockSync()
    c.update(_stamped(t, t + 3.0 + latency))  # host clock 3 s ahead of GPS
    assert c.has_host_time
    assert c.offset_s == pytest.approx(3.030, abs=0.003)
    # A mean would be off by the mean jitter (25 ms): the estimate is not.
    assert abs(c.offset_s - 3.0 - latency.mean()) > 0.02
    # Radar frames stamped by the same host clock land on the GPS clock.
    assert c.to_gps(np.array([T0 + 10.0 + 3.030]))[0] == pytest.approx(T0 + 10.0, abs=0.003)
    floor = ClockSync(latency_floor_s=0.030)
    floor.update(_stamped(t, t + 3.0 + latency))
    assert floor.offset_s == pytest.approx(3.0, abs=0.003)


def test_clock_ignores_a_few_bad_samples_and_follows_drift_and_steps():
    rng = np.random.default_rng(2)
    t = T0 + np.arange(6000) / 10.0  # 10 minutes
    drift = 100e-6 * (t - T0)  # 100 ppm: 60 ms over the run
    d = 3.0 + drift + 0.02 + rng.exponential(0.02, t.size)
    d[1000] -= 0.5  # a receiver time glitch: one sample half a second low
    c = ClockSync()
    for k in range(0, 6000, 7):  # incremental, in uneven pieces
        c.update(_stamped(t[k : k + 7], t[k : k + 7] + d[k : k + 7]))
        if k == 1001:  # just after the glitch: not pulled down by it
            assert c.offset_s == pytest.approx(3.0 + drift[k] + 0.02, abs=0.008)
    # Drift is followed, lagging by at most the drift over the window (6 ms here).
    assert c.offset_s == pytest.approx(3.0 + drift[-1] + 0.02, abs=0.008)
    # NTP steps the host clock by +5 s: followed after a few samples, not after the window.
    t2 = t[-1] + 0.1 + np.arange(20) / 10.0
    c.update(_stamped(t2, t2 + 8.0 + 0.02 + drift[-1]))
    assert c.steps == 1
    assert c.offset_s == pytest.approx(8.0 + 0.02 + drift[-1], abs=0.005)


# -- real receivers ----------------------------------------------------------------------


def test_every_corpus_log_gives_a_sane_track():
    """The 114 real receiver logs through parser and track: increasing times, finite
    poses, and where a car drives steadily (rst39.log: an OxTS unit at ~9 m/s, RMC at
    1 Hz and GGA at 10 Hz) the heading follows the direction of travel."""
    from agent.errors import SkipCounter
    from agent.io.nmealog import read_nmea_log

    corpus = Path(__file__).resolve().parent / "data" / "gpsd-nmea"
    logs = sorted(corpus.glob("*.log"))
    assert len(logs) == 114
    with_poses = 0
    for log in logs:
        track = PoseTrack(None)
        p = track.extend(read_nmea_log(log, SkipCounter()))
        assert np.all(np.diff(p.t) > 0), log.name
        assert np.isfinite(p.x_m).all() and np.isfinite(p.heading_rad).all(), log.name
        assert np.all(np.abs(np.diff(p.heading_rad)) <= math.pi + 1e-9), log.name
        with_poses += len(p) > 0
    # Most of these receivers sat on a bench (speed < 1 m/s, no heading): no poses there.
    assert with_poses >= 20
    track = PoseTrack(None)
    p = track.extend(read_nmea_log(corpus / "rst39.log", SkipCounter()))
    assert len(p) == 41 and track.tolerance_s == pytest.approx(0.1)
    travel = np.arctan2(np.diff(p.y_m), np.diff(p.x_m))
    mid = (p.heading_rad[1:] + p.heading_rad[:-1]) / 2
    err = np.degrees(np.abs(np.remainder(travel - mid + np.pi, 2 * np.pi) - np.pi))
    # The car turns ~20 deg/s; between its 1 Hz courses the heading comes from 2 m chords.
    assert np.median(err) < 12 and err.max() < 25
