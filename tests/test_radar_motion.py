"""Velocity physics per signal kind (agent.car.radar.motion): a stationary scene seen from a moving
car, at every mounting angle, has no speed over the ground whatever part of the velocity the
radar measures; a moving object keeps the part of its speed that the radar can see."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.car.radar.motion import (
    VEL_FULL,
    VEL_LAT,
    VEL_LONG,
    VEL_MIXED,
    VEL_NONE,
    VEL_POLAR,
    VEL_RADIAL,
    ground_speed,
    sensor_velocity,
    velocity_kind,
)

NAN = np.nan


def _scene():
    """Stationary points all over a sensor's view: azimuth -70..70 deg, range 0.5..25 m."""
    az = np.radians(np.linspace(-70.0, 70.0, 29))
    rng = np.linspace(0.5, 25.0, 12)
    A, R = np.meshgrid(az, rng)
    return R * np.cos(A), R * np.sin(A), A.ravel(), R.ravel()


def _measure(x, y, vx, vy):
    """What each kind of radar measures of the relative velocity (vx, vy)."""
    r = np.hypot(x, y)
    a = np.arctan2(y, x)
    rr = (vx * x + vy * y) / r
    tg = -vx * np.sin(a) + vy * np.cos(a)
    n = np.full_like(x, NAN)
    return {
        "full": ((vx, vy, n, n), VEL_FULL),
        "longitudinal": ((vx, n, n, n), VEL_LONG),
        "lateral": ((n, vy, n, n), VEL_LAT),
        "radial": ((n, n, rr, n), VEL_RADIAL),
        "radial+tangential": ((n, n, rr, tg), VEL_POLAR),
        "longitudinal+radial": ((vx, n, rr, n), VEL_MIXED),
    }


@pytest.mark.parametrize("yaw_deg", list(range(-180, 181, 15)))
def test_a_stationary_scene_from_a_moving_car_is_stationary_at_every_mount(yaw_deg):
    speed, yaw_rate = 7.0, 0.4  # m/s, rad/s: a car turning through a lot
    mx, my = 1.9, -0.8
    x, y, _, _ = _scene()
    x, y = x.ravel(), y.ravel()
    ex, ey = sensor_velocity(speed, yaw_rate, mx, my, math.radians(yaw_deg))
    # A stationary point's velocity relative to the sensor is minus the sensor's own (the
    # rotation of the sensor's frame moves it only across the line of sight, which the
    # radial part does not see and the tracker's full velocity leaves out).
    for name, (m, kind) in _measure(x, y, -ex + 0 * x, -ey + 0 * x).items():
        gs, k = ground_speed(x, y, *m, ex, ey)
        assert np.nanmax(gs) < 1e-9, (name, yaw_deg)
        assert (k == kind).all(), name


def test_radial_speed_taken_as_the_whole_velocity_would_make_parked_cars_move():
    """The mistake this guards against: a side radar, a parked car beside it, the range rate
    split along the azimuth as if it were the velocity, plus the ego velocity."""
    x, y, _, _ = _scene()
    x, y = x.ravel(), y.ravel()
    ex, ey = sensor_velocity(5.0, 0.0, 0.2, 0.92, math.radians(90.0))
    (_, _, rr, _), _ = _measure(x, y, -ex + 0 * x, -ey + 0 * x)["radial"]
    r = np.hypot(x, y)
    wrong = np.hypot(rr * x / r + ex, rr * y / r + ey)
    right, _ = ground_speed(x, y, NAN, NAN, rr, NAN, ex, ey)
    assert np.median(wrong) > 3.0  # most of the car's 5 m/s: "moving"
    assert np.nanmax(right) < 1e-9


def test_a_moving_object_keeps_what_the_radar_can_see_of_its_speed():
    """An oncoming car in the aisle (5 m/s over the ground against the probe's 4 m/s), seen
    by a front corner radar: full and polar velocities give its 5 m/s; the range rate alone
    gives its radial part; the longitudinal speed alone its part along the boresight."""
    yaw = math.radians(45.0)
    ex, ey = sensor_velocity(4.0, 0.0, 2.25, 0.76, yaw)
    # its ground velocity (-5, 0) in the vehicle frame, in the sensor's frame
    gx, gy = -5.0 * math.cos(yaw), 5.0 * math.sin(yaw)
    x, y = np.array([6.0, 3.0]), np.array([1.0, -2.0])
    meas = _measure(x, y, gx - ex + 0 * x, gy - ey + 0 * x)
    full, _ = ground_speed(x, y, *meas["full"][0], ex, ey)
    polar, _ = ground_speed(x, y, *meas["radial+tangential"][0], ex, ey)
    radial, _ = ground_speed(x, y, *meas["radial"][0], ex, ey)
    longit, _ = ground_speed(x, y, *meas["longitudinal"][0], ex, ey)
    assert full == pytest.approx([5.0, 5.0]) and polar == pytest.approx([5.0, 5.0])
    u = np.stack([x, y]) / np.hypot(x, y)
    assert radial == pytest.approx(np.abs(gx * u[0] + gy * u[1]))
    assert longit == pytest.approx([abs(gx)] * 2)
    # Nothing measured: unknown, not zero.
    none, kind = ground_speed(x, y, NAN, NAN, NAN, NAN, ex, ey)
    assert np.isnan(none).all() and (kind == VEL_NONE).all()


def test_sensor_velocity_is_the_mounts_velocity_in_its_frame():
    """Finite differences of the mount's world position on a turning car."""
    v, w, mx, my, yaw = 6.0, 0.3, 2.0, -0.9, math.radians(-60.0)

    def mount_world(t):
        h = w * t  # the car drives a circle of radius v / w
        cx, cy = (v / w) * math.sin(h), (v / w) * (1 - math.cos(h))
        return cx + mx * math.cos(h) - my * math.sin(h), cy + mx * math.sin(h) + my * math.cos(h)

    dt = 1e-6
    (x0, y0), (x1, y1) = mount_world(-dt), mount_world(dt)
    wx, wy = (x1 - x0) / (2 * dt), (y1 - y0) / (2 * dt)  # at t = 0 the car heads along x
    sx, sy = math.cos(yaw) * wx + math.sin(yaw) * wy, -math.sin(yaw) * wx + math.cos(yaw) * wy
    ex, ey = sensor_velocity(v, w, mx, my, yaw)
    assert (float(ex), float(ey)) == pytest.approx((sx, sy), abs=1e-6)


def test_velocity_kind_of_detections():
    a = np.array([1.0, NAN, NAN, 1.0])
    b = np.array([1.0, NAN, 2.0, NAN])
    n = np.full(4, NAN)
    k = velocity_kind(a, b, n, n)
    assert k.tolist() == [VEL_FULL, VEL_NONE, VEL_LAT, VEL_LONG]
