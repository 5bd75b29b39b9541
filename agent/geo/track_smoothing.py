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
heading), plus the fixes' offset from it averaged over a centred window of ``window_s``.
What the window keeps is the slow part of the bias, which the map registration takes out
(agent.detect.matching); what it removes is the noise and the drift faster than the window.
An error of the integration that grows linearly (a speed scale, a held heading a few
degrees off while creeping) is a linear trend of the offset, which a centred average
keeps exactly, so it does not bend the track. Near the segment's ends the window shrinks
to stay centred.

The paper places detections from the raw fixes (and its formula drops the position).
"""

from __future__ import annotations

import numpy as np

from agent.points import Poses


def cumulative_integral(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The integral of ``y`` over ``t`` from ``t[0]`` to every ``t`` (trapezoids): the
    distance driven from a speed, the displacement from a velocity."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t))])


def _centred_mean(v: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Mean of v[i - half[i] : i + half[i] + 1] for every i (prefix sums)."""
    c = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(v.size)
    return (c[i + half + 1] - c[i - half]) / (2 * half + 1)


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
    half_w = max(int(round(0.5 * window_s / max(step, 1e-3))), 0)
    i = np.arange(n)
    half = np.minimum(np.minimum(i, n - 1 - i), half_w)
    return dx + _centred_mean(x - dx, half), dy + _centred_mean(y - dy, half)
