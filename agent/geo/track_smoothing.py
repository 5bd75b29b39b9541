"""The probe's track within a segment: the receiver's velocity integrated, held to its fixes
over a window. Pure.

A consumer receiver's fix carries two errors (the receivers of tests/data/gpsd-nmea, and the
simulator's model of them): white noise of a few decimetres from one fix to the next, and a
bias of a metre or more that drifts with a correlation time of about a minute. Its Doppler velocity
is far better: a few cm/s. Every detection is placed from the pose at its time, so the
fix-to-fix noise scatters a parked car's returns by the same decimetres, and the drift
smears them along the row by as much as the bias moves while the car is in view: 3 s at
10 mph, but 14 s at 2 mph, over which the bias moves by a metre - enough to fill the free
stall beside the car with its returns (a 1-2 mph pass along a lot was judged ~30-55 % free
stalls occupied).

So, as a GNSS/odometry filter does, the relative geometry comes from the velocity and the
absolute place from the fixes: the track is the velocity integrated (speed along the pose
heading), plus the fixes' offset from it averaged over a window of ``window_s``. What the
window keeps is the slowest part of the bias, which the map registration takes out
(agent.detect.registration); what it removes is the noise and the bias's wander, however fast.
The Doppler velocity carries no bias, so the integrated track is rigid over a pass: the
longer the window the better, up to where the integration's own drift (a course a few
tenths of a degree off) adds up; a pass is shorter than the window, and the offset is
then one constant. Near the segment's ends the window keeps its width (a window that
shrank to stay centred would end on the raw fixes, bias and all).

The paper places detections from the raw fixes (and its formula drops the position).
"""

from __future__ import annotations

import numpy as np

from agent.points import Poses


def cumulative_integral(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The integral of ``y`` over ``t`` from ``t[0]`` to every ``t`` (trapezoids): the
    distance driven from a speed, the displacement from a velocity."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t))])


def _window_mean(v: np.ndarray, width: int) -> np.ndarray:
    """Mean of v over a window of ``width`` samples around every i: centred where it fits,
    held at full width against the ends (prefix sums); the whole series' mean when it is
    shorter than the window."""
    n = v.size
    width = int(min(max(width, 1), n))
    c = np.concatenate([[0.0], np.cumsum(v)])
    start = np.clip(np.arange(n) - width // 2, 0, n - width)
    return (c[start + width] - c[start]) / width


def smoothed_positions(poses: Poses, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(x_m, y_m) of each pose on the velocity-integrated track held to the fixes."""
    n = len(poses)
    x = np.asarray(poses.x_m, float)
    y = np.asarray(poses.y_m, float)
    if n < 3 or window_s <= 0:
        return x.copy(), y.copy()
    t = np.asarray(poses.t, float)
    v = np.nan_to_num(np.asarray(poses.speed_mps, float), nan=0.0)
    h = np.asarray(poses.heading_rad, float)
    dx = cumulative_integral(t, v * np.cos(h))
    dy = cumulative_integral(t, v * np.sin(h))
    # the window in fixes (the fixes come at a steady rate within a segment)
    dt = np.diff(t)
    step = float(np.median(dt)) if dt.size else 0.1
    width = int(round(window_s / max(step, 1e-3))) + 1
    return dx + _window_mean(x - dx, width), dy + _window_mean(y - dy, width)


def smoothed_headings(poses: Poses, travel_m: float, max_half_s: float) -> np.ndarray:
    """Each pose's heading (rad, unwrapped) as the direction of the velocity-integrated
    track across a centred window of ``travel_m`` of travel (at most ``max_half_s`` either
    side): the course's noise grows as the speed falls (the Doppler velocity's few cm/s
    against the speed), and a detection 5 m out moves by 9 cm per degree of it. Where the
    probe moved less than that within the window (standing, creeping), the pose's own
    heading stays."""
    n = len(poses)
    h = np.asarray(poses.heading_rad, float).copy()
    if n < 3 or travel_m <= 0:
        return h
    t = np.asarray(poses.t, float)
    v = np.nan_to_num(np.asarray(poses.speed_mps, float), nan=0.0)
    dist = cumulative_integral(t, v)
    dx = cumulative_integral(t, v * np.cos(h))
    dy = cumulative_integral(t, v * np.sin(h))
    # window ends: travel_m / 2 of travel back and ahead, clipped to max_half_s
    lo = np.searchsorted(dist, dist - 0.5 * travel_m, side="right") - 1
    hi = np.searchsorted(dist, dist + 0.5 * travel_m, side="left")
    lo = np.maximum(np.maximum(lo, 0), np.searchsorted(t, t - max_half_s, side="left"))
    hi = np.minimum(np.minimum(hi, n - 1), np.searchsorted(t, t + max_half_s, side="right") - 1)
    chord = np.hypot(dx[hi] - dx[lo], dy[hi] - dy[lo])
    ok = chord >= 0.5 * travel_m
    a = np.arctan2(dy[hi] - dy[lo], dx[hi] - dx[lo])
    # onto the unwrapped branch of the pose's own heading
    a = h + (a - h + np.pi) % (2 * np.pi) - np.pi
    return np.where(ok, a, h)
