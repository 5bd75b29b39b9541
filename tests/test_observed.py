"""agent.car.detect.observed: the fast sensor-view tests against plain per-pair / per-stall loops.

The references below are the straightforward versions (every point against every pose and
sensor; one stall at a time), written out here independently of the module. Inputs: random
passes with turns and the shipped trips' real segments (replay_logs/lot and street).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

from agent.car.detect import observed, stallframe
from agent.car.detect.pathframe import PathFrame
from agent.car.points import Poses
from agent.model.vehicle import load_vehicle

REPO = Path(__file__).resolve().parents[1]
LOGS = REPO / "replay_logs"


def seen_reference(xy: np.ndarray, poses: Poses, vehicle) -> np.ndarray:
    """Every point against every pose and sensor (no pre-filter, no early exit)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    seen = np.zeros(len(xy), dtype=bool)
    for k in range(len(poses)):
        c, s = np.cos(-poses.heading_rad[k]), np.sin(-poses.heading_rad[k])
        x = xy[:, 0] - poses.x_m[k]
        y = xy[:, 1] - poses.y_m[k]
        fwd, left = c * x - s * y, s * x + c * y
        for m in vehicle.sensors:
            dx, dy = fwd - m.x_m, left - m.y_m
            az = np.arctan2(dy, dx) - np.radians(m.yaw_deg)
            az = (az + np.pi) % (2 * np.pi) - np.pi
            seen |= (dx * dx + dy * dy <= m.range_m * m.range_m) & (
                np.abs(az) <= np.radians(m.fov_deg) / 2.0
            )
    return seen


def random_pass(rng: np.random.Generator, n: int, speed_mps: float) -> Poses:
    """A 10 Hz pass that drives straight, turns, and stands for a while."""
    t = np.arange(n) * 0.1
    yaw_rate = np.where((t > 0.3 * t[-1]) & (t < 0.5 * t[-1]), 0.3, 0.0)
    v = np.where((t > 0.7 * t[-1]) & (t < 0.8 * t[-1]), 0.0, speed_mps)
    h = np.cumsum(yaw_rate * 0.1) + rng.uniform(-np.pi, np.pi)
    x = 500_000.0 + np.cumsum(v * np.cos(h) * 0.1)
    y = 4_000_000.0 + np.cumsum(v * np.sin(h) * 0.1)
    return Poses(t=t, x_m=x, y_m=y, heading_rad=h, speed_mps=v)


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle(LOGS / "lot" / "vehicle.toml")


@pytest.fixture(params=["c", "numpy"])
def kernel(request, monkeypatch):
    """seen_mask both ways: the compiled kernel (agent/car/detect/_kernels.c) and its numpy
    twin, each against the reference."""
    from agent.car.detect import kernels

    if request.param == "c":
        if kernels.LIB is None and os.environ.get("PARKAGENT_KERNELS", "").lower() == "numpy":
            pytest.skip("PARKAGENT_KERNELS=numpy: the numpy twin only")
        assert kernels.LIB is not None, "agent.car.detect._kernels was not built"
    else:
        monkeypatch.setattr(kernels, "LIB", None)
    return request.param


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_seen_mask_matches_every_pair(vehicle, seed, kernel):
    rng = np.random.default_rng(seed)
    poses = observed.dense_poses(random_pass(rng, 400, rng.uniform(0.4, 8.0)))
    # points all around the path, many of them near the wedges' edges and range limits
    k = rng.integers(0, len(poses), 3000)
    r = rng.uniform(0.0, 14.0, 3000)
    a = rng.uniform(-np.pi, np.pi, 3000)
    xy = np.column_stack([poses.x_m[k] + r * np.cos(a), poses.y_m[k] + r * np.sin(a)])
    got = observed.seen_mask(xy, poses, vehicle)
    want = seen_reference(xy, poses, vehicle)
    assert np.array_equal(got, want)
    assert 0 < got.sum() < got.size  # both answers occur


def test_seen_mask_edge_cases(vehicle, kernel):
    poses = observed.dense_poses(random_pass(np.random.default_rng(5), 50, 3.0))
    assert observed.seen_mask(np.zeros((0, 2)), poses, vehicle).shape == (0,)
    far = np.array([[0.0, 0.0]])  # kilometres away from the pass
    assert not observed.seen_mask(far, poses, vehicle).any()
    silent = dataclasses.replace(vehicle, sensors=())
    near = np.column_stack([poses.x_m[:5], poses.y_m[:5] + 3.0])
    assert not observed.seen_mask(near, poses, silent).any()
    one = Poses(*(np.asarray(getattr(poses, f.name))[:1] for f in dataclasses.fields(poses)))
    assert np.array_equal(
        observed.seen_mask(near, one, vehicle), seen_reference(near, one, vehicle)
    )


def dense_reference(poses: Poses, step_m: float = 0.25) -> np.ndarray:
    d = np.hypot(np.diff(poses.x_m), np.diff(poses.y_m))
    dh = np.abs(np.diff(poses.heading_rad)) * 10.0
    k = np.maximum(1, np.ceil(np.maximum(d, dh) / step_m)).astype(int)
    return np.concatenate([np.arange(kk) / kk + i for i, kk in enumerate(k)] + [[len(d)]])


def test_dense_poses_is_the_per_interval_resampling():
    poses = random_pass(np.random.default_rng(3), 300, 9.0)
    got = observed.dense_poses(poses)
    frac = dense_reference(poses)
    idx = np.arange(len(poses))
    assert np.array_equal(got.t, np.interp(frac, idx, poses.t))
    assert np.array_equal(got.x_m, np.interp(frac, idx, poses.x_m))
    assert np.array_equal(got.heading_rad, np.interp(frac, idx, poses.heading_rad))
    assert np.max(np.hypot(np.diff(got.x_m), np.diff(got.y_m))) <= 0.25 + 1e-9


# -- stall fronts and hidden stalls, against the one-stall-at-a-time loops -----------------


def fronts_reference(stalls, frame):
    n = len(stalls)
    mids, inward = np.zeros((n, 2)), np.zeros((n, 2))
    front, depth = np.zeros(n), np.zeros(n)
    _, l_c = frame.project(stalls.centers_m[:, 0], stalls.centers_m[:, 1])
    side = np.where(l_c >= 0, 1.0, -1.0)
    for i in range(n):
        c, a = stalls.centers_m[i], stalls.axis_long[i]
        b = np.array([-a[1], a[0]])
        L, W = stalls.length_m[i], stalls.width_m[i]
        cand = np.array([c + a * L / 2, c - a * L / 2, c + b * W / 2, c - b * W / 2])
        _, lft = frame.project(cand[:, 0], cand[:, 1])
        k = int(np.argmin(side[i] * lft))
        mids[i] = cand[k]
        d = c - cand[k]
        inward[i] = d / max(np.hypot(d[0], d[1]), 1e-9)
        front[i], depth[i] = (W, L) if k < 2 else (L, W)
    return mids, inward, front, depth


def hidden_reference(stalls, frame, fronts):
    n = len(stalls)
    _, l_f = frame.project(fronts[:, 0], fronts[:, 1])
    _, l_c = frame.project(stalls.centers_m[:, 0], stalls.centers_m[:, 1])
    side = np.where(l_c >= 0, 1, -1)
    dist = side * l_f
    lo, hi = np.zeros(n), np.zeros(n)
    for i, p in enumerate(stalls.polygons_m):
        s, _ = frame.project(p[:, 0], p[:, 1])
        lo[i], hi[i] = s.min(), s.max()
    hidden = np.zeros(n, dtype=bool)
    for i in range(n):
        same = (side == side[i]) & (dist < dist[i] - 2.0)
        overlap = (np.minimum(hi, hi[i]) - np.maximum(lo, lo[i])) > 0.3 * (hi[i] - lo[i])
        hidden[i] = bool((same & overlap).any())
    return hidden


@pytest.fixture(scope="module")
def real_segments():
    """(segment, vehicle, stall map in UTM) of the shipped lot and street trips."""
    from agent.car.replay import replay_trip
    from agent.car.trip import find_trip

    out = []
    for name in ("lot", "street"):
        res = replay_trip(find_trip(str(LOGS / name)), keep_results=True)
        pipe = res.pipeline
        smap = pipe.processor.stall_map.to_utm(pipe.front.projection)
        for seg, _, _ in pipe.results:
            if len(seg.points) > 1000:
                out.append((seg, pipe.processor.vehicle, smap))
    assert out
    return out


def test_real_segments(real_segments):
    for seg, vehicle, smap in real_segments:
        frame = PathFrame.from_poses(seg.poses)
        got = stallframe.rectangle_fronts(smap, frame.project)
        want = fronts_reference(smap, frame)
        for g, w in zip(got, want, strict=True):
            assert np.array_equal(g, w)
        assert np.array_equal(
            stallframe.hidden_behind(smap, frame, got[0]), hidden_reference(smap, frame, want[0])
        )
        # the sensors' view of the stalls' fronts and of a line along the row
        dense = observed.dense_poses(seg.poses)
        sc, lc = frame.project(smap.centers_m[:, 0], smap.centers_m[:, 1])
        near = (np.abs(lc) < 15) & (sc > -15) & (sc < frame.length_m + 15)
        pts = np.concatenate([smap.centers_m[near], frame.point(np.arange(-15, 60, 0.25), 3.0)])
        seen = observed.seen_mask(pts, dense, vehicle)
        assert np.array_equal(seen, seen_reference(pts, dense, vehicle))
        assert seen.any()
