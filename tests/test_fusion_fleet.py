"""The many-cars simulation's parts, fast: the world of arrivals and departures, the pass
schedule, the pass scene, and the scoring of the fused map (the full run is
`python -m agent.sim.fleet`, minutes)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.fusion.calibration import calibration_from_counts
from agent.sim.fleet import (
    FleetOptions,
    PassResult,
    build_world,
    fuse_and_score,
    pass_scene,
    passed_at,
    schedule,
)
from agent.sim.world import KIND_CAR, KIND_MOTORCYCLE, is_vehicle

OPT = FleetOptions(seed=4, hours=2.0, cars=3, pass_interval_min=15.0)


def test_the_world_has_a_car_for_each_occupied_interval_inside_its_stall():
    w = build_world("lot", OPT)
    o = w.objects
    cars = is_vehicle(o.kind) & (o.stall >= 0)  # cars, long vehicles, motorcycles
    n_intervals = sum(len(st.occupied) for st in w.stalls)
    assert cars.sum() == n_intervals > len(w.stalls)  # cars come and go
    t0 = OPT.start_utc or 1715695200.0
    changes = sum(
        sum(1 for a, b in st.occupied for t in (a, b) if t0 < t < t0 + OPT.hours * 3600)
        for st in w.stalls
    )
    # Turnover 0.5 per stall-hour over 2 h and 44 stalls: ~44 changes expected.
    assert 20 < changes < 80
    for i in np.flatnonzero(cars)[:40]:
        st = w.stalls[o.stall[i]]
        assert any(a == o.t_on[i] and b == o.t_off[i] for a, b in st.occupied)
        # The footprint's corners stay within the stall (its outline plus 5 cm).
        c, s = np.cos(o.heading_rad[i]), np.sin(o.heading_rad[i])
        d = st.polygon_m - [o.cx_m[i], o.cy_m[i]]
        along, across = d @ [c, s], d @ [-s, c]
        assert o.length_m[i] / 2 <= max(-along.min(), along.max()) + 0.05
        assert o.width_m[i] / 2 <= max(-across.min(), across.max()) + 0.05
    mid = t0 + 3600
    share = np.mean([st.occupied_at(mid) for st in w.stalls])
    assert 0.4 < share < 0.95  # occupancy 0.7
    assert build_world("lot", OPT) is w  # built once per process


def test_the_world_keeps_the_places_background_and_parks_its_vehicle_mix():
    from dataclasses import replace

    from agent.sim.world import EXTENDED_KINDS

    w = build_world("lot", OPT)
    o = w.objects
    # This seed's lot: a wall behind one row, the next aisle's unmapped row behind the
    # other; both stay for the hours, whatever arrives in the stalls.
    unmapped = is_vehicle(o.kind) & (o.stall < 0)
    assert unmapped.sum() >= 8 and np.all(o.t_on[unmapped] < -1e11)
    assert np.isin(o.kind, EXTENDED_KINDS).sum() >= 8
    arrivals = is_vehicle(o.kind) & (o.stall >= 0)
    assert (o.kind[arrivals] == KIND_MOTORCYCLE).sum() >= 1
    assert (o.kind[arrivals] == KIND_CAR).sum() > 0.8 * arrivals.sum()
    plain = build_world("lot", replace(OPT, background=False))
    po = plain.objects
    assert not np.isin(po.kind, EXTENDED_KINDS).any()
    assert not np.any(is_vehicle(po.kind) & (po.stall < 0))
    assert set(po.kind[is_vehicle(po.kind)].tolist()) == {KIND_CAR}


def test_schedule_is_poisson_per_place_and_by_the_fleet():
    specs = schedule(OPT)
    assert [s.t0 for s in specs] == sorted(s.t0 for s in specs)
    per_place = {p: [s for s in specs if s.place == p] for p in ("lot", "street")}
    assert all(3 <= len(v) <= 20 for v in per_place.values())  # ~8 each in 2 h
    assert {s.vehicle_id for s in specs} <= {"probe-01", "probe-02", "probe-03"}
    assert len({s.seed for s in specs}) == len(specs)
    assert schedule(OPT) == specs  # deterministic


def test_a_pass_drives_its_own_route_past_the_world_stalls():
    spec = schedule(OPT)[0]
    scene = pass_scene(spec, OPT)
    world = build_world(spec.place, OPT)
    assert scene.stalls is world.stalls and scene.objects is world.objects
    assert scene.trajectory.t_start == pytest.approx(spec.t0)
    assert scene.vehicle.vehicle_id == spec.vehicle_id
    assert all(m.label != "crossing" for m in scene.movers)
    # The route runs past the stalls: every stall centre within 12 m of the path.
    p = scene.trajectory.path
    centers = np.array([st.polygon_m.mean(0) for st in world.stalls])
    d = np.hypot(centers[:, None, 0] - p.x_m[None, ::10], centers[:, None, 1] - p.y_m[None, ::10])
    assert d.min(1).max() < 12.0


def _results(errors: dict[int, set[str]]) -> list[PassResult]:
    """Passes whose judgements are the truth, except the stall ids in errors[pass]."""
    out = []
    for k, spec in enumerate(schedule(OPT)):
        w = build_world(spec.place, OPT)
        t1 = spec.t0 + 60.0
        stalls = [
            {
                "id": st.id,
                "occupied": st.occupied_at(t1) != (st.id in errors.get(k, ())),
                "p_occupied": 0.5,
            }
            for st in w.stalls
        ]
        msg = {
            "schema": "parkagent.occupancy/1",
            "vehicle_id": spec.vehicle_id,
            "seq": 1,
            "segment": {
                "id": "x",
                "t_start": t1,
                "t_end": t1,
                "points": 1,
                "heading_deg": 0.0,
            },
            "stalls": stalls,
            "gaps": [],
            "clusters": [],
        }
        out.append(PassResult(spec, [msg], [s["id"] for s in stalls], spec.t0, t1, 0.0))
    return out


CAL = calibration_from_counts(
    {
        k: {
            "occupied_observed": 200,
            "occupied_judged_free": 4,
            "free_observed": 100,
            "free_judged_occupied": 2,
        }
        for k in ("perpendicular", "parallel")
    },
    turnover_per_h={"perpendicular": 0.5, "parallel": 1.0},
)


def test_scoring_a_perfect_detector(tmp_path):
    rep = fuse_and_score(_results({}), CAL, OPT, tmp_path)
    assert rep.verdicts == {"accepted": rep.passes} and rep.messages == rep.passes
    fused_errors = 0
    for n, (fused, single) in rep.after_pass.items():
        assert single.occupied_judged_free == single.free_judged_occupied == 0, n
        fused_errors += fused.errors
    # Even with perfect judgements the fused map can lag: a car that arrived a minute
    # after a pass that saw the stall free is, one pass later, weighed against a belief
    # that has had no time to decay. Rare, but not impossible.
    n_samples = sum(f.observed for f, _ in rep.after_pass.values())
    assert fused_errors <= 0.01 * n_samples
    assert rep.target_met and rep.at_least_3[0].occupied_observed > 0
    assert rep.order_delta < 1e-9
    assert (tmp_path / "map.geojson").exists() and (tmp_path / "fusion.sqlite").exists()
    assert rep.ages_s and min(rep.ages_s) >= 0


def test_scoring_counts_single_pass_errors(tmp_path):
    specs = schedule(OPT)
    lot = [k for k, s in enumerate(specs) if s.place == "lot"]
    base = fuse_and_score(_results({}), CAL, OPT, tmp_path / "a")
    # The 4th lot pass misjudges two stalls.
    rep = fuse_and_score(_results({lot[3]: {"A-003", "B-007"}}), CAL, OPT, tmp_path / "b")
    fused, single = rep.after_pass[4]
    assert single.errors == 2  # the detector's two errors are counted
    f0, _ = base.after_pass[4]
    assert fused.errors <= f0.errors + 2


def test_passed_at_is_the_closest_approach_within_the_segment():
    from agent.sim.world import Stall

    square = np.array([[2.5, 4.0], [3.5, 4.0], [3.5, 6.0], [2.5, 6.0]])
    st = Stall("A-001", "perpendicular", square)
    t = np.arange(0.0, 10.0, 0.25)
    track = np.column_stack([t, t * 1.0, np.zeros_like(t)])  # 1 m/s along x
    assert passed_at(track, st, 0.0, 10.0) == pytest.approx(3.0)
    assert passed_at(track, st, 5.0, 9.0) == pytest.approx(5.0)  # nearest within the span
    assert passed_at(track, st, 20.0, 30.0) == 30.0  # no track there: the span's end
    assert passed_at(None, st, 0.0, 30.0) == 30.0


def test_scoring_against_the_truth_when_the_probe_passed(tmp_path):
    # Passes that take ten minutes, the probe passing every stall at their start, and a
    # detector that judges perfectly what it saw: against the truth at the pass's end the
    # cars that came or went meanwhile count as errors, against the truth when the probe
    # passed they do not.
    slow = _results({})
    worlds = {}
    for r in slow:
        msg = r.messages[0]
        t_seen = msg["segment"]["t_end"] - 600.0
        msg["segment"]["t_start"] = t_seen
        w = worlds.setdefault(r.spec.place, build_world(r.spec.place, OPT))
        truth = {st.id: st.occupied_at(t_seen) for st in w.stalls}
        for s in msg["stalls"]:
            s["occupied"] = truth[s["id"]]
        r.track = np.array([[t_seen, 0.0, 0.0]])
    rep = fuse_and_score(slow, CAL, OPT, tmp_path)
    seen, end = rep.at_least_3[0], rep.at_end[">= 3"]
    assert seen.observed == end.observed > 0  # the same judgements
    n = seen.observed
    assert seen.errors <= 0.01 * n
    assert end.errors >= seen.errors + 5
    assert sum(c.observed for k, c in rep.at_end.items() if k != ">= 3") > 0


def test_every_pass_gets_a_progress_line(capsys):
    from agent.sim.fleet import _map

    out = _map(None, lambda x: x * 2, [1, 2, 3], "pass", lambda x: f"car {x}")
    assert out == [2, 4, 6]
    lines = capsys.readouterr().err.splitlines()
    assert [ln.split(", ")[0] for ln in lines] == [
        f"parkagent fuse --simulate: pass {i}/3 (car {i})" for i in (1, 2, 3)
    ]
