"""A detection's speed over the ground, from whichever part of its velocity the radar measures.

Radars report different parts of an object's velocity relative to the sensor:

- both components along the sensor's axes (the Continental object list's VrelLong/VrelLat);
- the longitudinal one only, along the boresight (Toyota's TRACK_A REL_SPEED);
- the lateral one only, across the boresight;
- the radial one, the range rate along the line of sight (Delphi ESR, the Mando points);
- the radial and the tangential one, across the line of sight (the ESR's LAT_RATE).

A stationary object's relative velocity is minus the sensor's own velocity over the ground
(the car's speed plus yaw rate x the mount's lever arm, expressed in the sensor's frame). So
on each measured direction u, the object's ground velocity has the component m + v_s . u,
where m is what the radar measured. With two independent directions the ground velocity is
solved for and its norm is the ground speed; with one, the component's magnitude is all
that is known, a lower bound: a parked car beside a side radar that measures the range
rate gives 0 (the ego motion's radial part cancelled), where treating the range rate as the
whole velocity would give the car's own speed. Motion across the one measured direction is
not seen; that is the radar's limit, not this module's.
"""

from __future__ import annotations

import numpy as np

# What a detection's speed was computed from (for reports: `parkagent inspect`).
VEL_NONE = 0
VEL_FULL = 1  # vx and vy
VEL_LONG = 2  # vx alone
VEL_LAT = 3  # vy alone
VEL_RADIAL = 4  # range rate alone
VEL_TANGENTIAL = 5  # tangential rate alone
VEL_POLAR = 6  # range rate and tangential rate
VEL_MIXED = 7  # two other, non-orthogonal components
VELOCITY_KINDS = {
    VEL_NONE: "no velocity",
    VEL_FULL: "full velocity (vx, vy)",
    VEL_LONG: "longitudinal speed only",
    VEL_LAT: "lateral speed only",
    VEL_RADIAL: "radial speed (range rate) only",
    VEL_TANGENTIAL: "tangential rate only",
    VEL_POLAR: "range rate and tangential rate",
    VEL_MIXED: "two velocity components",
}
# Two measured directions closer than this (|sin| of the angle between them) are one
# direction measured twice: solving would amplify their noise without bound.
_MIN_INDEPENDENCE = 0.2


def sensor_velocity(
    speed_mps, yaw_rate_rps, mount_x_m, mount_y_m, mount_yaw_rad
) -> tuple[np.ndarray, np.ndarray]:
    """The sensor's velocity over the ground in its own frame (x along the boresight, y to
    its left): the reference point's (speed, 0) plus yaw rate x the mount's lever arm."""
    speed = np.asarray(speed_mps, float)
    w = np.asarray(yaw_rate_rps, float)
    vfx = speed - w * np.asarray(mount_y_m, float)
    vfy = w * np.asarray(mount_x_m, float)
    c, s = np.cos(mount_yaw_rad), np.sin(mount_yaw_rad)
    return c * vfx + s * vfy, -s * vfx + c * vfy


def ground_speed(
    x_m,
    y_m,
    vx_mps,
    vy_mps,
    range_rate_mps,
    tangential_mps,
    ego_vx_mps,
    ego_vy_mps,
) -> tuple[np.ndarray, np.ndarray]:
    """(speed over the ground (m/s, nan where nothing is measured), VEL_* kind) of each
    detection. Positions and velocities in the sensor frame, left-positive; nan marks a
    component the radar does not measure; range rate positive when the range grows,
    tangential rate positive counter-clockwise. The first two measured components of
    (vx, vy, range rate, tangential) are used."""
    x = np.asarray(x_m, float)
    rr_in = np.asarray(range_rate_mps, float)
    tg_in = np.asarray(tangential_mps, float)
    if not np.isfinite(rr_in).any() and not np.isfinite(tg_in).any():
        # Components along the sensor's axes only (the Continental object list, Toyota's
        # longitudinal speed): orthogonal, no solving (the live path's common case).
        vx = np.broadcast_to(np.asarray(vx_mps, float), x.shape)
        vy = np.broadcast_to(np.asarray(vy_mps, float), x.shape)
        gx, gy = vx + ex_of(ego_vx_mps, x), vy + ex_of(ego_vy_mps, x)
        fx, fy = np.isfinite(vx), np.isfinite(vy)
        speed = np.where(fx & fy, np.hypot(gx, gy), np.where(fx, np.abs(gx), np.abs(gy)))
        kind = np.where(fx & fy, VEL_FULL, np.where(fx, VEL_LONG, np.where(fy, VEL_LAT, VEL_NONE)))
        return speed, kind.astype(np.int8)
    y = np.asarray(y_m, float)
    r = np.hypot(x, y)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_a = np.where(r > 0, x / r, 1.0)
        sin_a = np.where(r > 0, y / r, 0.0)
    ex = np.broadcast_to(np.asarray(ego_vx_mps, float), x.shape)
    ey = np.broadcast_to(np.asarray(ego_vy_mps, float), x.shape)
    one = np.ones_like(x)
    zero = np.zeros_like(x)
    # (measured value, direction ux, uy) of each kind of component
    comps = (
        (np.broadcast_to(np.asarray(vx_mps, float), x.shape), one, zero),
        (np.broadcast_to(np.asarray(vy_mps, float), x.shape), zero, one),
        (np.broadcast_to(np.asarray(range_rate_mps, float), x.shape), cos_a, sin_a),
        (np.broadcast_to(np.asarray(tangential_mps, float), x.shape), -sin_a, cos_a),
    )
    have = np.stack([np.isfinite(m) for m, _, _ in comps])  # (4, n)
    # The first and the second measured component of each detection.
    rank = np.cumsum(have, axis=0) * have  # 1 for the first, 2 for the second
    n_have = have.sum(axis=0)
    r1 = np.zeros_like(x)
    r2 = np.zeros_like(x)
    u1 = [np.zeros_like(x), np.zeros_like(x)]
    u2 = [np.zeros_like(x), np.zeros_like(x)]
    for k, (m, ux, uy) in enumerate(comps):
        resid = np.where(have[k], m, 0.0) + ex * ux + ey * uy
        for rk, rr, uu in ((1, r1, u1), (2, r2, u2)):
            sel = rank[k] == rk
            rr[sel] = resid[sel]
            uu[0][sel] = ux[sel]
            uu[1][sel] = uy[sel]
    det = u1[0] * u2[1] - u1[1] * u2[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        gx = (r1 * u2[1] - r2 * u1[1]) / det
        gy = (u1[0] * r2 - u2[0] * r1) / det
    two = np.where(
        np.abs(det) >= _MIN_INDEPENDENCE, np.hypot(gx, gy), np.maximum(np.abs(r1), np.abs(r2))
    )
    speed = np.where(n_have >= 2, two, np.where(n_have == 1, np.abs(r1), np.nan))
    return speed, _kinds(have, n_have)


def velocity_kind(vx, vy, range_rate, tangential) -> np.ndarray:
    """The VEL_* kind of each detection from which of its components are measured."""
    have = np.stack([np.isfinite(np.asarray(v, float)) for v in (vx, vy, range_rate, tangential)])
    return _kinds(have, have.sum(axis=0))


def ex_of(v, like: np.ndarray) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, float), like.shape)


def _kinds(have: np.ndarray, n_have: np.ndarray) -> np.ndarray:
    first_two = np.cumsum(have, axis=0) <= 2
    vx, vy, rr, tg = (h & f for h, f in zip(have, first_two, strict=True))
    kind = np.full(vx.shape, VEL_MIXED, np.int8)
    kind[n_have == 0] = VEL_NONE
    one = n_have == 1
    for mask, code in ((vx, VEL_LONG), (vy, VEL_LAT), (rr, VEL_RADIAL), (tg, VEL_TANGENTIAL)):
        kind[one & mask] = code
    two = n_have >= 2
    kind[two & vx & vy] = VEL_FULL
    kind[two & rr & tg] = VEL_POLAR
    return kind
