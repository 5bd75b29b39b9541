"""The dense scene (issue 14's dense trip): a serpentine through a lot's aisles, its radars
reporting tens of objects a cycle, each on its own bus; and the bench's segments closed
every n points."""

from __future__ import annotations

import numpy as np
import pytest

from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.lab.bench.latency import pieces
from agent.lab.bench.trips import dense_figures
from agent.lab.sim.radar_model import RadarParams, RadarSimulator, stalls_passed
from agent.lab.sim.scenes import DENSE_RADAR, SceneOptions, build_scene
from agent.lab.sim.trip import simulate_to_dir


@pytest.fixture(scope="module")
def dense(tmp_path_factory):
    """The smallest dense trip: one aisle through both blocks (60 stalls)."""
    out = tmp_path_factory.mktemp("dense") / "trip"
    res = simulate_to_dir("dense", out, SceneOptions(seed=3, stalls=60))
    return out, res


def test_the_serpentine_passes_every_mapped_stall(dense):
    """Three aisles a block: the serpentine's turns both ways, and the run-on aisle."""
    scene = build_scene("dense", SceneOptions(seed=3, stalls=300))
    assert scene.params["resolved"]["aisles_per_block"] == 3
    # two blocks x three aisles x two rows, the rows back to back: every one mapped and passed
    rows = {s.id.split("-")[0] for s in scene.stalls}
    assert rows == {f"{b}{k:02d}{r}" for b in "WE" for k in (1, 2, 3) for r in "AB"}
    assert len(stalls_passed(scene)) == len(scene.stalls) >= 300
    # the path turns about four times, left and right, and leaves as it came in
    h = np.unwrap(scene.trajectory.path.heading_rad)
    assert h.max() - h.min() > 0.9 * np.pi and abs(h[-1] - h[0]) < 0.2
    out, res = dense
    f = dense_figures(out)
    assert f["stalls_passed"] == f["map_stalls"] == len(res.scene.stalls) >= 60


def test_tens_of_objects_a_cycle_each_sensor_on_its_bus(dense):
    out, res = dense
    n = res.cycles.n_objects
    assert n.max() <= DENSE_RADAR["max_objects"]
    assert np.median(n) >= 20 and np.percentile(n, 95) >= 40
    per = res.meta["counts"]["objects_per_cycle"]
    assert per["p50"] == float(np.median(n)) and per["max"] == int(n.max())
    # one bus per sensor: sensor s's frames (ids 0x60A + 0x10 s ...) only on can<s>
    seen = {}
    with open(out / "radar.log") as f:
        for line in f:
            _, iface, frame = line.split()
            cid = int(frame.split("#")[0], 16)
            if 0x60A <= cid < 0x60A + 0x10 * 6:
                seen.setdefault(iface, set()).add((cid - 0x60A) // 0x10)
    assert seen == {f"can{s}": {s} for s in range(6)}


def test_scatterers_are_points_on_the_bodies_outlines():
    """A body resolved into several objects: more reports, each on the outline of its truth
    object (the true point before noise), tracked apart (distinct ids in a cycle)."""
    scene = build_scene("dense", SceneOptions(seed=5, stalls=20))
    one = RadarSimulator(scene, RadarParams()).run(np.random.default_rng(1))[1]
    many = RadarSimulator(scene, RadarParams(**DENSE_RADAR)).run(np.random.default_rng(1))[1]
    assert len(many) > 5 * len(one)
    objs = scene.objects
    real = np.flatnonzero((many.truth >= 0) & (many.truth < len(objs)))
    k = many.truth[real]
    dx, dy = many.true_x_m[real] - objs.cx_m[k], many.true_y_m[real] - objs.cy_m[k]
    c, s = np.cos(objs.heading_rad[k]), np.sin(objs.heading_rad[k])
    lx, ly = np.abs(c * dx + s * dy), np.abs(-s * dx + c * dy)
    hl, hw = objs.length_m[k] / 2, objs.width_m[k] / 2
    on_outline = (np.abs(lx - hl) < 1e-6) & (ly <= hw + 1e-6) | (np.abs(ly - hw) < 1e-6) & (
        lx <= hl + 1e-6
    )
    assert on_outline.mean() > 0.99
    key = many.cycle * 1000 + many.obj_id
    assert np.unique(key).size == key.size


def test_a_segment_closed_every_n_points(dense):
    out, _ = dense
    res = replay_trip(find_trip(out), keep_results=True)
    seg = max((s for s, _, _ in res.pipeline.results), key=lambda s: len(s.points))
    n = len(seg.points) // 3 + 1
    parts = pieces(seg, n)
    assert len(parts) == 3 and [len(p.points) for p in parts[:2]] == [n, n]
    assert sum(len(p.points) for p in parts) == len(seg.points)
    t = np.concatenate([p.points.t for p in parts])
    assert np.all(np.diff(t) >= 0) and np.array_equal(np.sort(t), np.sort(seg.points.t))
    for p in parts:  # each piece's poses bracket its points
        assert len(p.poses) >= 2
        assert p.poses.t[0] <= p.points.t.min() and p.poses.t[-1] >= p.points.t.max()
    assert pieces(seg, len(seg.points)) == []
