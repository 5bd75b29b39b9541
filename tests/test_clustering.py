"""agent.car.detect.clustering: persistent against a brute-force neighbour count; the
mean-shift seeds of cells; one side clustered from cell seeds as from every point."""

from __future__ import annotations

import numpy as np
import pytest

from agent.car.detect.clustering import cell_seeds, cluster_side, persistent
from agent.car.detect.params import ClusterParams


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

    from agent.car.detect.clustering import expected_points_per_car
    from agent.car.detect.synthetic import Row, six_srr_vehicle, synth_segment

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


def test_cell_seeds_are_the_means_of_the_occupied_cells():
    rng = np.random.default_rng(4)
    xy = np.concatenate([rng.uniform(0, 3, (200, 2)), [[10.05, 10.05]]]) + [500_000.0, 4.6e6]
    cell = 0.5
    seeds = cell_seeds(xy, cell)
    idx = np.floor((xy - xy.min(axis=0)) / cell).astype(int)
    cells = {tuple(c) for c in idx}
    assert len(seeds) == len(cells)  # one seed an occupied cell
    want = sorted(tuple(np.round(xy[(idx == c).all(axis=1)].mean(axis=0), 6)) for c in cells)
    got = sorted(tuple(np.round(s, 6)) for s in seeds)
    assert got == want
    assert any(np.allclose(s, [500_010.05, 4.6e6 + 10.05]) for s in seeds)  # a lone point
    assert cell_seeds(np.empty((0, 2)), cell).shape == (0, 2)


def test_a_row_clusters_from_cell_seeds_as_from_every_point():
    """One side of a lot row (7 cars in 12 stalls, alone or in pairs, 60 returns each at
    the faces, a pole in a free stall): the same clusters from a seed a 0.25 m cell (the
    default for a 2 m bandwidth) as from every return. Along a long unbroken run of cars a
    flat kernel's density is a plateau and where its modes settle depends on the seeds; the
    split at voids and the gaps' SVMs decide there (test_occupancy's seeding test)."""
    rng = np.random.default_rng(5)
    stalls = np.flatnonzero([1, 0, 1, 1, 0, 1, 0, 1, 1, 0, 0, 1])
    pts = [
        np.column_stack([k * 2.6 + rng.uniform(-0.9, 0.9, 60), 3.0 + rng.exponential(0.3, 60)])
        for k in stalls
    ]
    free = 10
    pts.append([free * 2.6, 3.2] + rng.normal(0, 0.1, (12, 2)))
    xy = np.concatenate(pts) + rng.normal(0, 0.12, (stalls.size * 60 + 12, 2))
    args = (xy, 2.0, 8, xy[:, 0], 0.5, 0.8, 0.3, 0.8)
    every = cluster_side(*args)
    cells = cluster_side(*args, seed_cell_m=0.25)
    assert len(every[1]) >= 4  # the row has cars to find
    # the same partition and the same centres (their numbering follows the modes' order)
    assert ((cells[0] >= 0) == (every[0] >= 0)).all()
    pairs = {(a, b) for a, b in zip(cells[0], every[0], strict=True)}
    assert len(pairs) == len(set(cells[0])) == len(set(every[0]))
    o_c, o_e = np.lexsort(cells[1].T), np.lexsort(every[1].T)
    assert np.allclose(cells[1][o_c], every[1][o_e])
    assert (cells[2][o_c] == every[2][o_e]).all()
