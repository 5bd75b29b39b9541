"""Sensor frame -> vehicle frame -> UTM (docs/formats.md §4 (vehicle file)).

The seed paper writes the global position of a detection as ``|z*| (cos(phi + theta),
sin(phi + theta))``: that rotates the detection by the heading but never adds the
vehicle's own position, and it ignores where the sensor is mounted. The right transform is
a rigid motion at each step: ``p_vehicle = mount_xy + R(yaw) (DistLong, DistLat)`` and
``p_utm = pose_xy(t) + R(heading(t)) p_vehicle``, with the pose interpolated at the
detection's own time. All functions take numpy arrays that broadcast together.
"""

from __future__ import annotations

import numpy as np


def rotate(x, y, angle_rad) -> tuple[np.ndarray, np.ndarray]:
    c = np.cos(angle_rad)
    s = np.sin(angle_rad)
    return c * x - s * y, s * x + c * y


def sensor_to_vehicle(
    dist_long_m, dist_lat_m, mount_x_m, mount_y_m, mount_yaw_rad
) -> tuple[np.ndarray, np.ndarray]:
    """(DistLong forward along the boresight, DistLat to its left) -> (forward, left) of the
    vehicle's reference point."""
    fx, fy = rotate(np.asarray(dist_long_m, float), np.asarray(dist_lat_m, float), mount_yaw_rad)
    return mount_x_m + fx, mount_y_m + fy


def vehicle_to_world(
    fwd_m, left_m, pose_x_m, pose_y_m, heading_rad
) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle frame -> UTM; heading counter-clockwise from the grid's east axis."""
    dx, dy = rotate(np.asarray(fwd_m, float), np.asarray(left_m, float), heading_rad)
    return pose_x_m + dx, pose_y_m + dy


def world_to_vehicle(x_m, y_m, pose_x_m, pose_y_m, heading_rad) -> tuple[np.ndarray, np.ndarray]:
    """UTM -> vehicle frame of a pose (the inverse of vehicle_to_world)."""
    return rotate(
        np.asarray(x_m, float) - pose_x_m, np.asarray(y_m, float) - pose_y_m, -heading_rad
    )


def course_to_grid_heading_rad(course_deg, convergence_deg) -> np.ndarray:
    """A course clockwise from true north -> heading counter-clockwise from grid east.

    Grid azimuth = true azimuth - convergence (PROJ's sign), and a grid azimuth a is the
    mathematical angle 90 - a.
    """
    return np.radians(90.0 - (np.asarray(course_deg, float) - np.asarray(convergence_deg, float)))
