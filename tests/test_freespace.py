"""Free-space evidence along the rays (agent.detect.freespace) and the stalls' own frames
(agent.detect.stallframe): hand-built geometry with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.detect import freespace, stallframe
from agent.detect.pathframe import PathFrame
from agent.detect.stallframe import stall_frames
from agent.io.stallmap import StallMapUtm
from agent.points import Poses

# The probe drives along +x at y = 0; one perpendicular stall on its left, 2.6 m wide,
# 5.5 m deep, its front line 3.5 m off the path.
W, D, FRONT = 2.6, 5.5, 3.5


def straight_frame(length_m: float = 60.0) -> PathFrame:
    t = np.arange(0.0, length_m / 3.0, 0.1)
    poses = Poses(t, 3.0 * t, np.zeros_like(t), np.zeros_like(t), np.full(t.size, 3.0))
    return PathFrame.from_poses(poses)


def rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def one_stall(cx: float = 20.0) -> StallMapUtm:
    return StallMapUtm.from_polygons(
        ["A"], ["perpendicular"], [rect(cx - W / 2, FRONT, cx + W / 2, FRONT + D)]
    )


def counts(stalls: StallMapUtm, origins, points, noise_sd_m: float = 0.0):
    sf = stall_frames(stalls, straight_frame().project)
    return freespace.ray_counts(
        sf, np.asarray(origins, float), np.asarray(points, float), noise_sd_m=noise_sd_m
    )


def test_a_perpendicular_stall_faces_the_path_with_its_short_side():
    sf = stall_frames(one_stall(), straight_frame().project)
    assert sf.mid[0] == pytest.approx([20.0, FRONT])
    assert sf.inward[0] == pytest.approx([0.0, 1.0])
    assert sf.width_m[0] == pytest.approx(W) and sf.depth_m[0] == pytest.approx(D)


def test_an_angled_stall_takes_its_frame_from_its_sides_not_its_bounding_rectangle():
    # a 60-degree parallelogram: front edge 3.0 m along the aisle, sides 5.5 m slanted
    a = math.radians(60.0)
    side = 5.5 * np.array([math.cos(a), math.sin(a)])
    p0 = np.array([20.0, FRONT])
    poly = np.array([p0, p0 + [3.0, 0.0], p0 + [3.0, 0.0] + side, p0 + side])
    stalls = StallMapUtm.from_polygons(["G"], ["angled"], [poly])
    frame = straight_frame()
    sf = stall_frames(stalls, frame.project)
    assert sf.inward[0] == pytest.approx([math.cos(a), math.sin(a)])
    assert sf.width_m[0] == pytest.approx(3.0 * math.sin(a))  # across a car's axis
    assert sf.depth_m[0] == pytest.approx(5.5)
    # along the row it spans its front (the row's pitch), not front + the sides' slant
    geo = stallframe.stall_geometry(stalls, frame)
    assert geo.s1[0] - geo.s0[0] == pytest.approx(3.0, abs=1e-6)


def test_a_ray_through_an_empty_stall_to_what_stands_behind_it_is_a_pass():
    # a side radar at the path sees a hedge 1 m behind the stall's back, straight through
    origin = [[20.0, 0.9]]
    behind = [[20.0, FRONT + D + 1.0]]
    c = counts(one_stall(), origin, behind)
    assert c.passes[0] == 1 and c.hits[0] == 0


def test_a_return_on_the_face_band_is_a_hit_and_ends_the_ray():
    origin = [[20.0, 0.9], [18.0, 0.9]]
    faces = [[20.0, FRONT + 0.4], [20.4, FRONT + 0.2]]  # a bumper 0.2-0.4 m inside
    c = counts(one_stall(), origin, faces)
    assert c.hits[0] == 2 and c.passes[0] == 0


def test_a_ray_that_misses_the_body_region_is_no_pass():
    # past the stall's corner into the neighbour's back: it never crossed where a car in
    # this stall would stand
    origin = [[14.0, 0.9]]
    beside = [[21.5, FRONT + D + 0.5]]
    c = counts(one_stall(), origin, beside)
    assert c.passes[0] == 0
    # and one that crosses the body region, then ends beside it short of its back, is
    # no pass either: that is as often this stall's own car seen with noise
    c = counts(one_stall(), [[17.0, 0.9]], [[21.6, FRONT + 2.0]])
    assert c.passes[0] == 0


def test_returns_inside_a_stall_spread_like_a_face_or_sit_on_one_spot():
    rng = np.random.default_rng(1)
    n = 60
    origin = np.tile([20.0, 0.9], (n, 1))
    face = np.column_stack([20.0 + rng.uniform(-0.9, 0.9, n), np.full(n, FRONT + 0.3)])
    pole = np.column_stack([20.0 + rng.normal(0, 0.1, n), FRONT + 0.2 + rng.normal(0, 0.1, n)])
    c_face = counts(one_stall(), origin, face + rng.normal(0, 0.1, face.shape), 0.1)
    c_pole = counts(one_stall(), origin, pole, 0.1)
    assert c_face.spread_m[0] > 1.3  # a 1.8 m bumper
    assert c_pole.spread_m[0] < 0.3  # one spot: the noise only
    assert c_face.hits[0] == c_pole.hits[0] == n  # the counts alone do not tell them apart


def test_face_exposure_counts_the_cycles_the_face_was_in_a_field_of_view():
    stalls = one_stall(cx=20.0)
    sf = stall_frames(stalls, straight_frame().project)
    # a left side radar (boresight 90 deg, 80 deg wide, 10 m), cycles every 0.1 s while
    # the probe drives along x at 3 m/s from x = 0 to 57
    t = np.arange(0.0, 19.0, 0.1)
    poses_x, poses_y, poses_h = 3.0 * t, np.zeros_like(t), np.zeros_like(t)
    mount = [(2, 0.0, 0.9, math.radians(90.0), math.radians(40.0), 10.0)]
    expo = freespace.face_exposure(sf, t, np.full(t.size, 2.0), t, poses_x, poses_y, poses_h, mount)
    # each sample point of the face (3.5 + 0.5 m off the path, 3.1 m from the sensor) is
    # inside the wedge while the sensor is within 3.1 m * tan(40 deg) of it along x:
    # 5.2 m of travel, 1.73 s
    in_view_s = expo[0] * 0.1
    assert 4.7 / 3.0 < in_view_s < 5.7 / 3.0
    # a sensor that never reported anything in the segment exposed nothing
    none = freespace.face_exposure(sf, t, np.full(t.size, 3.0), t, poses_x, poses_y, poses_h, mount)
    assert none[0] == 0.0
