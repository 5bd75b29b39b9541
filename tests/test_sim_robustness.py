"""The robustness sweep's parts: another radar layout reaches the trip directory (its
vehicle.toml and its CAN frames), and a trip of the commonest production layout is judged
through the same pipeline (the full sweep is ``python -m agent.sim.robustness``)."""

from __future__ import annotations

from agent.replay import replay_trip
from agent.sim.robustness import VARIANTS, format_table, run_one
from agent.sim.scenes import SceneOptions
from agent.sim.trip import simulate_to_dir
from agent.trip import find_trip
from agent.vehicle import load_vehicle


def test_another_layout_is_simulated_and_written(tmp_path):
    corner4 = VARIANTS["corner4"].sensors
    simulate_to_dir("pilot", tmp_path, SceneOptions(seed=1), sensors=corner4)
    trip = find_trip(tmp_path)
    veh = load_vehicle(trip.vehicle)
    assert [s.id for s in veh.sensors] == [0, 1, 4, 5]
    assert {s.fov_deg for s in veh.sensors} == {150.0}
    assert {s.range_m for s in veh.sensors} == {30.0}
    res = replay_trip(trip, keep_results=True)
    seen = {int(i) for seg, _, _ in res.pipeline.results for i in set(seg.points.sensor.tolist())}
    assert seen and seen <= {0, 1, 4, 5}  # no side radar reports: none was mounted


def test_the_four_corner_layout_is_judged_on_a_lot(tmp_path):
    # The layout on its own, in the plain world (what stands behind the stalls is a
    # question of its own: test_sim_background, and the sweep's default).
    c = run_one("corner4", "lot", 301, tmp_path / "t", background=False)
    assert c.occupied_observed > 40 and c.free_observed > 15
    # Wide corner radars fill an empty perpendicular stall with its neighbours' returns:
    # free stalls are what this layout gets wrong (the sweep's four seeds: 8 of 104, six
    # of them on this one), occupied ones it gets right.
    assert c.type1 <= 0.05 and c.free_judged_occupied <= 8
    table = format_table({("corner4", "lot"): c})
    assert "corner4" in table[1] and f"{c.occupied_observed:>5}" in table[1]


def test_the_sweep_runs_slow_passes_off_street_and_passes_the_background_on(monkeypatch, tmp_path):
    from agent.evaluate import Counts
    from agent.sim import robustness

    seen = []

    def fake_job(args):
        seen.append(args)
        v, sc, s, _, _ = args
        return v, sc, s, Counts(10, 1, 5, 0)

    monkeypatch.setattr(robustness, "_job", fake_job)
    res = robustness.run(["slow", "gpsbias"], [1, 2], tmp_path, jobs=1, background=False)
    assert set(res) == {
        ("slow", "lot"),
        ("slow", "angled"),
        ("gpsbias", "lot"),
        ("gpsbias", "angled"),
        ("gpsbias", "street"),
    }
    assert len(seen) == 10 and all(a[4] is False for a in seen)
    assert res[("gpsbias", "street")].occupied_observed == 20  # two seeds pooled
    assert VARIANTS["creep"].scene == {"pass_style": "creep"}
    assert VARIANTS["gpsbias"].gps["bias_m"] == (2.0, 3.0)
