"""agent.car.detect.thinning: each sensor's cycles kept one per stretch of travel."""

from __future__ import annotations

import numpy as np

from agent.car.detect.thinning import keep_by_travel
from agent.car.points import Poses


def _poses(t: np.ndarray, speed: np.ndarray) -> Poses:
    x = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])
    # the fixes wander by decimetres whatever the probe does: travel must not follow them
    rng = np.random.default_rng(0)
    return Poses(t, x + rng.normal(0, 0.3, t.size), np.zeros(t.size), np.zeros(t.size), speed)


def _cycles(t_end: float, hz: float, sensors=(0, 1), per_cycle: int = 3):
    tc = np.arange(0.0, t_end, 1.0 / hz)
    t = np.repeat(np.tile(tc, len(sensors)), per_cycle)
    # two sensors, not in step
    t = t + np.repeat(np.repeat(np.arange(len(sensors)) * 0.013, tc.size), per_cycle)
    sensor = np.repeat(np.repeat(np.array(sensors), tc.size), per_cycle)
    return t, sensor


def test_at_speed_every_cycle_is_kept():
    t, sensor = _cycles(10.0, 15.0)
    poses = _poses(np.arange(0.0, 10.05, 0.1), np.full(101, 4.5))  # 10 mph: 0.3 m a cycle
    assert keep_by_travel(t, sensor, poses, 0.1).all()


def test_standing_keeps_one_cycle_per_sensor_whole():
    t, sensor = _cycles(60.0, 15.0)  # a minute at a red light
    poses = _poses(np.arange(0.0, 60.05, 0.1), np.zeros(601))
    keep = keep_by_travel(t, sensor, poses, 0.1)
    for s in (0, 1):
        kept_t = np.unique(t[keep & (sensor == s)])
        assert kept_t.size == 1  # the first cycle, all three of its detections
        assert (keep & (sensor == s)).sum() == 3
        assert kept_t[0] == t[sensor == s].min()


def test_creeping_keeps_a_cycle_per_stretch():
    t, sensor = _cycles(60.0, 15.0)
    poses = _poses(np.arange(0.0, 60.05, 0.1), np.full(601, 0.45))  # 1 mph: 27 m
    keep = keep_by_travel(t, sensor, poses, 0.1)
    for s in (0, 1):
        n = np.unique(t[keep & (sensor == s)]).size
        assert 260 <= n <= 272  # one per 0.1 m of the 27 m driven, of 900 cycles
    # off: everything
    assert keep_by_travel(t, sensor, poses, 0.0).all()
