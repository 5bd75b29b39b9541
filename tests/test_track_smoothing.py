"""agent.geo.track_smoothing: the integrated velocity held to the fixes."""

from __future__ import annotations

import numpy as np

from agent.geo.track_smoothing import smoothed_headings, smoothed_positions
from agent.points import Poses


def _drive(speed_scale: float = 1.0, seed: int = 0, turn: bool = True):
    """A 60 s drive (with a turn), 10 Hz fixes with white noise and a drifting bias."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 60.0, 0.1)
    v = np.full(t.size, 4.0)
    h = np.where(t < 30, 0.0, np.minimum((t - 30) * 0.1, np.pi / 2))  # a 90 degree turn
    h = h if turn else np.zeros(t.size)
    x = np.concatenate([[0.0], np.cumsum(v[1:] * np.cos(h[1:]) * 0.1)])
    y = np.concatenate([[0.0], np.cumsum(v[1:] * np.sin(h[1:]) * 0.1)])
    bias = 1.2 + 0.6 * np.sin(t / 9.0)  # ~1 m, moving by decimetres a second
    noise = rng.normal(0, 0.25, (2, t.size))
    poses = Poses(t, x + bias + noise[0], y - bias + noise[1], h, v * speed_scale)
    return poses, x, y


def _fast(err: np.ndarray, k: int = 50) -> float:
    """The error's part that changes within 10 s: what smears a car's returns."""
    slow = np.convolve(err, np.ones(2 * k + 1) / (2 * k + 1), mode="same")
    return float(np.abs(err - slow)[k:-k].mean())


def test_the_fix_noise_and_fast_drift_are_taken_out():
    poses, x, y = _drive()
    sx, sy = smoothed_positions(poses, 30.0)
    raw = _fast(poses.x_m - x) + _fast(poses.y_m - y)
    smooth = _fast(sx - x) + _fast(sy - y)
    assert raw > 0.3 and smooth < 0.1 * raw
    # what stays is the slow bias, for the map registration (about the raw's mean)
    assert abs(np.mean(sx - x) - np.mean(poses.x_m - x)) < 0.1


def test_a_speed_scale_error_does_not_bend_the_track():
    # A speed 3 % high along a straight: the integration drifts linearly, and the
    # window's mean of the fixes' offset follows a linear drift exactly. (Through a turn
    # the drift changes direction and bends the track by ~1 % of the window's travel:
    # 0.4 m here; a Doppler speed has no scale error of that size.)
    poses, x, y = _drive(speed_scale=1.03, turn=False)
    sx, sy = smoothed_positions(poses, 30.0)
    good, _, _ = _drive(turn=False)
    gx, gy = smoothed_positions(good, 30.0)
    mid = slice(150, -150)  # the ends: the window shrinks there
    assert np.max(np.hypot(sx - gx, sy - gy)[mid]) < 0.05


def test_no_window_is_the_raw_fixes():
    poses, _, _ = _drive()
    sx, sy = smoothed_positions(poses, 0.0)
    assert np.array_equal(sx, poses.x_m) and np.array_equal(sy, poses.y_m)


def test_a_pass_shorter_than_the_window_is_one_offset_from_the_fixes_to_its_ends():
    # a receiver whose bias wanders by 2 m within seconds (multipath in a lot): the Doppler
    # track is rigid, so the whole pass is placed by one offset, ends included
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 40.0, 0.1)
    x, y = 3.5 * t, np.zeros(t.size)
    bias = np.zeros((2, t.size))
    for i in range(1, t.size):  # Gauss-Markov, tau 5 s, 2 m rms per axis
        bias[:, i] = 0.98 * bias[:, i - 1] + rng.normal(0, 2.0 * np.sqrt(1 - 0.98**2), 2)
    poses = Poses(t, x + bias[0], y + bias[1], np.zeros(t.size), np.full(t.size, 3.5))
    sx, sy = smoothed_positions(poses, 120.0)
    ex, ey = sx - x, sy - y
    assert np.ptp(ex) < 1e-9 and np.ptp(ey) < 1e-9  # one offset: the fixes' mean bias
    assert abs(ex[0] - bias[0].mean()) < 1e-6
    assert np.ptp(poses.x_m - x) > 3.0  # what the raw fixes did over the pass


def test_headings_of_a_creeping_probe_are_its_direction_over_metres_of_travel():
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 60.0, 0.1)
    v = np.where(t < 20.0, 0.5, np.where(t < 30.0, 0.0, 0.5))  # creeping, a stop, creeping
    true_h = np.where(t < 30.0, 0.3, 0.3 + 0.02 * (t - 30.0))  # then a slow turn
    noisy = true_h + rng.normal(0, np.radians(6.0), t.size)  # the course at 0.5 m/s
    x = np.concatenate([[0.0], np.cumsum(v[1:] * np.cos(true_h[1:]) * 0.1)])
    y = np.concatenate([[0.0], np.cumsum(v[1:] * np.sin(true_h[1:]) * 0.1)])
    poses = Poses(t, x, y, noisy, v)
    sh = smoothed_headings(poses, 3.0, 5.0)
    moving = (v > 0) & (t > 6.0) & (t < 54.0)
    assert np.degrees(np.std(sh[moving] - true_h[moving])) < 2.0
    assert np.degrees(np.std(noisy[moving] - true_h[moving])) > 5.0
    # standing: less than half the travel in the window, the pose's own heading stays
    still = (t > 24.0) & (t < 26.0)
    assert np.array_equal(sh[still], noisy[still])
