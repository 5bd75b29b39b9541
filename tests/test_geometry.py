"""agent/car/geo/transform.py and the meridian convergence, by hand-computed cases.

Frames: sensor (DistLong along the boresight, DistLat to its left), vehicle (forward, left
of the reference point), UTM (east, north; heading counter-clockwise from grid east).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pyproj import Geod

from agent.car.geo.transform import (
    course_to_grid_heading_rad,
    rotate,
    sensor_to_vehicle,
    vehicle_to_world,
    world_to_vehicle,
)
from agent.model.projection import UtmProjection

R3 = math.sqrt(3.0)
D = math.radians
# A pose far from the origin, as UTM poses are: any formula that forgets it is off by km.
PX, PY = 277_000.0, 4_683_000.0

# Mounts on the four corners of a 4.6 m car (reference point at its centre), looking out.
FL = (3.6, 0.9, 90.0)  # front left, boresight to the left
FR = (3.6, -0.9, -90.0)  # front right, boresight to the right
RL = (-1.0, 0.9, 90.0)
RR = (-1.0, -0.9, -90.0)


def test_rotate_quarter_turns():
    assert rotate(1.0, 0.0, D(90)) == pytest.approx((0.0, 1.0), abs=1e-12)
    assert rotate(1.0, 0.0, D(180)) == pytest.approx((-1.0, 0.0), abs=1e-12)
    assert rotate(0.0, 1.0, D(-90)) == pytest.approx((1.0, 0.0), abs=1e-12)
    assert rotate(2.0, 0.0, D(30)) == pytest.approx((R3, 1.0), abs=1e-12)


@pytest.mark.parametrize(
    "mount, det, expect",
    [
        # Straight out of the boresight, 5 m.
        (FR, (5.0, 0.0), (3.6, -5.9)),
        (FL, (5.0, 0.0), (3.6, 5.9)),
        (RR, (5.0, 0.0), (-1.0, -5.9)),
        (RL, (5.0, 0.0), (-1.0, 5.9)),
        # DistLat is to the boresight's left: for a right-looking sensor that is forward.
        (FR, (5.0, 1.0), (4.6, -5.9)),
        (FL, (5.0, 1.0), (2.6, 5.9)),
        (RR, (5.0, -2.0), (-3.0, -5.9)),
        (RL, (5.0, -2.0), (1.0, 5.9)),
        # Forward- and rear-looking, and corner sensors at 45 deg.
        ((3.9, 0.0, 0.0), (10.0, 1.0), (13.9, 1.0)),
        ((-2.3, 0.0, 180.0), (10.0, 1.0), (-12.3, -1.0)),
        ((3.6, -0.9, -45.0), (2.0 * math.sqrt(2), 0.0), (5.6, -2.9)),
        ((-1.0, 0.9, 135.0), (2.0 * math.sqrt(2), 0.0), (-3.0, 2.9)),
    ],
)
def test_sensor_to_vehicle(mount, det, expect):
    fwd, left = sensor_to_vehicle(det[0], det[1], mount[0], mount[1], D(mount[2]))
    assert (float(fwd), float(left)) == pytest.approx(expect, abs=1e-9)


@pytest.mark.parametrize(
    "heading_deg, p_vehicle, expect_offset",
    [
        (0.0, (2.0, 1.0), (2.0, 1.0)),  # facing east: forward is +x, left is +y
        (90.0, (2.0, 1.0), (-1.0, 2.0)),  # north: forward +y, left -x (west)
        (180.0, (2.0, 1.0), (-2.0, -1.0)),  # west
        (270.0, (2.0, 1.0), (1.0, -2.0)),  # south
        (-90.0, (2.0, 1.0), (1.0, -2.0)),  # the same, unwrapped the other way
        (30.0, (2.0, 0.0), (R3, 1.0)),  # first quadrant
        (150.0, (2.0, 0.0), (-R3, 1.0)),  # second
        (210.0, (0.0, 2.0), (1.0, -R3)),  # third: left of a car heading 210 deg
        (-60.0, (2.0, 2.0), (1.0 + R3, 1.0 - R3)),  # fourth
        (450.0, (2.0, 1.0), (-1.0, 2.0)),  # 450 = 90: unwrapped headings work
    ],
)
def test_vehicle_to_world(heading_deg, p_vehicle, expect_offset):
    x, y = vehicle_to_world(p_vehicle[0], p_vehicle[1], PX, PY, D(heading_deg))
    assert float(x) == pytest.approx(PX + expect_offset[0], abs=1e-9)
    assert float(y) == pytest.approx(PY + expect_offset[1], abs=1e-9)


@pytest.mark.parametrize(
    "mount, heading_deg, east, north",
    [
        # A detection 5 m out of a right-side sensor (yaw -90) of a car heading north lands
        # 5 m east of the sensor; of a left-side one, 5 m west.
        (FR, 90.0, 0.9 + 5.0, 3.6),
        (FL, 90.0, -0.9 - 5.0, 3.6),
        (RR, 90.0, 0.9 + 5.0, -1.0),
        (RL, 90.0, -0.9 - 5.0, -1.0),
        # Heading east: right is south.
        (FR, 0.0, 3.6, -5.9),
        (RL, 0.0, -1.0, 5.9),
        # Heading west: right is north.
        (FR, 180.0, -3.6, 5.9),
        (RR, 180.0, 1.0, 5.9),
        # Heading south: right is west.
        (FR, 270.0, -5.9, -3.6),
        (RL, 270.0, 5.9, 1.0),
    ],
)
def test_detection_to_world_with_mounts(mount, heading_deg, east, north):
    fwd, left = sensor_to_vehicle(5.0, 0.0, mount[0], mount[1], D(mount[2]))
    x, y = vehicle_to_world(fwd, left, PX, PY, D(heading_deg))
    assert float(x) - PX == pytest.approx(east, abs=1e-9)
    assert float(y) - PY == pytest.approx(north, abs=1e-9)


def test_seed_papers_formula_would_fail():
    """The paper: z_global = |z| (cos(phi + theta), sin(phi + theta)), phi the detection's
    azimuth in the vehicle frame and theta the heading. It never adds the vehicle's
    position (nor the mount offset): our answer must be the rigid motion, and this case
    tells the two apart by kilometres."""
    mount, heading = FR, D(90.0)
    fwd, left = sensor_to_vehicle(5.0, 0.0, mount[0], mount[1], D(mount[2]))
    x, y = vehicle_to_world(fwd, left, PX, PY, heading)
    expect = (PX + 5.9, PY + 3.6)
    assert (float(x), float(y)) == pytest.approx(expect, abs=1e-9)
    rng = math.hypot(5.0, 0.0)
    phi = D(mount[2])
    paper = (rng * math.cos(phi + heading), rng * math.sin(phi + heading))
    assert paper == pytest.approx((5.0, 0.0), abs=1e-9)  # 5 m east of the UTM origin
    assert math.hypot(paper[0] - expect[0], paper[1] - expect[1]) > 4e6
    # Even with the pose added, dropping the mount offset is off by the mount (~3.7 m).
    no_mount = (PX + paper[0], PY + paper[1])
    assert math.hypot(no_mount[0] - expect[0], no_mount[1] - expect[1]) > 3.5


def test_world_to_vehicle_round_trip():
    rng = np.random.default_rng(3)
    n = 1000
    fwd, left = rng.uniform(-30, 30, n), rng.uniform(-30, 30, n)
    px, py = rng.uniform(2e5, 8e5, n), rng.uniform(0, 9e6, n)
    h = rng.uniform(-4 * np.pi, 4 * np.pi, n)
    x, y = vehicle_to_world(fwd, left, px, py, h)
    f2, l2 = world_to_vehicle(x, y, px, py, h)
    assert np.allclose(f2, fwd, atol=1e-7) and np.allclose(l2, left, atol=1e-7)
    # And one by hand: a point 3 m north of a car heading north is 3 m ahead of it.
    f, lft = world_to_vehicle(PX, PY + 3.0, PX, PY, D(90))
    assert (float(f), float(lft)) == pytest.approx((3.0, 0.0), abs=1e-9)


@pytest.mark.parametrize(
    "course, conv, heading",
    [(0.0, 0.0, 90.0), (90.0, 0.0, 0.0), (180.0, 0.0, -90.0), (270.0, 0.0, -180.0),
     (45.0, 0.0, 45.0), (0.0, -1.8, 88.2), (90.0, -1.8, -1.8), (0.0, 2.0, 92.0)],
)  # fmt: skip
def test_course_to_grid_heading(course, conv, heading):
    assert float(course_to_grid_heading_rad(course, conv)) == pytest.approx(D(heading), abs=1e-12)


GEOD = Geod(ellps="WGS84")


def _grid_heading_of_true_azimuth(proj: UtmProjection, lat, lon, az_deg) -> float:
    """Numerically: walk 50 m along a true azimuth and look at the grid direction."""
    lon2, lat2, _ = GEOD.fwd(lon, lat, az_deg, 50.0)
    x0, y0 = proj.forward(lat, lon)
    x1, y1 = proj.forward(lat2, lon2)
    return math.atan2(float(y1 - y0), float(x1 - x0))


@pytest.mark.parametrize(
    "lat, lon, epsg, sign",
    [
        (42.2808, -83.7430, 32617, -1),  # Ann Arbor: west of 81 W, north -> negative
        (42.2808, -79.0, 32617, +1),  # east of the central meridian: positive
        (-33.9249, 18.4241, 32734, +1),  # Cape Town, 34S, west of 21 E: south flips it
        (-37.7848, 175.3149, 32760, +1),  # Hamilton NZ (bu353s4.log), 60S, west of 177 E
        (-22.9068, -43.1729, 32723, -1),  # Rio de Janeiro, 23S, east of 45 W
    ],
)
def test_convergence_sign_and_course_conversion(lat, lon, epsg, sign):
    proj = UtmProjection.for_point(lat, lon)
    assert proj.epsg == epsg
    conv = float(proj.convergence_deg(lat, lon))
    assert np.sign(conv) == sign
    # Spherical approximation: gamma ~ atan(tan(dlon) sin(lat)).
    zone_cm = (epsg % 100) * 6 - 183
    approx = math.degrees(math.atan(math.tan(D(lon - zone_cm)) * math.sin(D(lat))))
    assert conv == pytest.approx(approx, abs=0.05)
    for az in (0.0, 37.0, 90.0, 200.0, 315.0):
        numeric = _grid_heading_of_true_azimuth(proj, lat, lon, az)
        formula = float(course_to_grid_heading_rad(az, conv))
        assert math.remainder(formula - numeric, 2 * math.pi) == pytest.approx(0.0, abs=2e-6)
        # Leaving the convergence out would be wrong by |conv|.
        naive = float(course_to_grid_heading_rad(az, 0.0))
        assert abs(math.remainder(naive - numeric, 2 * math.pi)) > 0.9 * D(abs(conv))


def test_ann_arbor_convergence_is_about_minus_1_8_deg():
    proj = UtmProjection.for_point(42.2808, -83.7430)
    assert float(proj.convergence_deg(42.2808, -83.7430)) == pytest.approx(-1.8, abs=0.1)
    # Driving due (true) north there, the car's grid heading is ~88.2 deg, not 90.
    h = float(course_to_grid_heading_rad(0.0, proj.convergence_deg(42.2808, -83.7430)))
    assert math.degrees(h) == pytest.approx(88.15, abs=0.05)
