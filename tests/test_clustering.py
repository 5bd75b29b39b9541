"""agent.detect.clustering.persistent against a brute-force neighbour count."""

from __future__ import annotations

import numpy as np
import pytest

from agent.detect.clustering import persistent
from agent.detect.params import ClusterParams


def persistent_reference(xy: np.ndarray, expected: float, face_m: float, params) -> np.ndarray:
    """Every pair's distance: a point is persistent with at least k others within r."""
    r = params.persistence_radius_m
    around = expected * np.pi * r * r / (0.6 * max(face_m, 0.5))
    k = max(params.persistence_min_neighbours, int(np.ceil(params.persistence_fraction * around)))
    d = xy[:, None, :] - xy[None, :, :]
    n = (d[:, :, 0] ** 2 + d[:, :, 1] ** 2 <= r * r).sum(axis=1) - 1
    return n >= k


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("expected", [5.0, 60.0, 400.0])
@pytest.mark.parametrize("floor", [1, 2])
def test_persistent_matches_brute_force(seed, expected, floor):
    rng = np.random.default_rng(seed)
    params = ClusterParams(persistence_min_neighbours=floor)
    # dense car faces, sparse ghosts, exact duplicates, and a grid of points exactly r apart
    faces = rng.normal(0, [0.6, 0.3], (1500, 2)) + rng.integers(0, 8, (1500, 1)) * [2.65, 0]
    ghosts = rng.uniform([-5, -5], [25, 8], (300, 2))
    dup = faces[:50]
    grid = np.stack(np.meshgrid(np.arange(5), np.arange(5)), -1).reshape(-1, 2) * 0.5 + [30, 0]
    xy = np.concatenate([faces, ghosts, dup, grid]) + [277_500.0, 4_685_000.0]
    got = persistent(xy, expected, 1.8, params)
    want = persistent_reference(xy, expected, 1.8, params)
    assert np.array_equal(got, want)
    assert got.any() and not got.all()


def test_persistent_small_inputs():
    params = ClusterParams()
    assert persistent(np.zeros((0, 2)), 10.0, 1.8, params).shape == (0,)
    assert not persistent(np.array([[1.0, 2.0]]), 10.0, 1.8, params).any()


def test_a_sparse_flank_is_kept_and_a_lone_return_dropped():
    # A parallel car's flank as two side radars alone report it: a return every ~0.45 m
    # along 4.5 m, 5 cm across; and one return 3 m from anything.
    params = ClusterParams()
    flank = np.column_stack([np.arange(10) * 0.45, np.tile([0.0, 0.05], 5)])
    lone = np.array([[10.0, 3.0]])
    ok = persistent(np.concatenate([flank, lone]), 13.6, 4.5, params)
    assert ok[:10].all()
    assert not ok[10]
    # with a floor of two others, the flank's two ends would go (each has one neighbour)
    two = persistent(flank, 13.6, 4.5, ClusterParams(persistence_min_neighbours=2))
    assert not two[0] and not two[-1] and two[1:-1].all()


def test_the_points_a_car_gives_follow_the_doppler_speed_not_the_fixes_wander():
    # The same pass with fixes 0.25 m noisier: summed fix to fix, the path (and so the
    # speed) would grow by half and the expected count fall by a third.
    import dataclasses

    from agent.detect.clustering import expected_points_per_car
    from agent.detect.synthetic import Row, six_srr_vehicle, synth_segment

    veh = six_srr_vehicle()
    seg = synth_segment([Row(1, "perpendicular", 10.0, 10, 2.5, [True] * 10, "A")], 0.0, 40.0)
    rng = np.random.default_rng(1)
    p = seg.poses
    noisy = dataclasses.replace(
        p, x_m=p.x_m + rng.normal(0, 0.25, len(p)), y_m=p.y_m + rng.normal(0, 0.25, len(p))
    )
    a = expected_points_per_car(seg.points, p, veh, 1, 1.8, 2.5)
    b = expected_points_per_car(seg.points, noisy, veh, 1, 1.8, 2.5)
    assert a > 0 and abs(b - a) < 1e-9 * a
    no_speed = dataclasses.replace(noisy, speed_mps=np.full(len(p), np.nan))
    assert expected_points_per_car(seg.points, no_speed, veh, 1, 1.8, 2.5) < 0.8 * a
