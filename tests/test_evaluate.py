from agent.lab.evaluate import evaluate_messages, format_table, to_json
from agent.lab.truth import parse_truth


def msg(seq, t0, t1, stalls):
    return {
        "seq": seq,
        "segment": {"id": f"p-{seq:06d}", "t_start": t0, "t_end": t1},
        "stalls": [{"id": i, "occupied": o, "p_occupied": float(o)} for i, o in stalls],
    }


TRUTH = parse_truth(
    """{"stalls": [{"id": "A", "occupied": true}, {"id": "B", "occupied": true},
                   {"id": "C", "occupied": false}, {"id": "D", "occupied": false},
                   {"id": "E", "occupied": true}],
        "intervals": [{"id": "E", "occupied": [[0, 50]]}],
        "passed": ["A", "B", "C", "D", "E", "F"]}"""
)


def test_type_one_type_two_and_coverage():
    msgs = [
        msg(1, 0, 40, [("A", False), ("B", True), ("C", True), ("D", False), ("E", True)]),
        msg(2, 60, 100, [("A", True), ("E", True)]),  # E left at t=50: judged wrongly
    ]
    ev = evaluate_messages(msgs, TRUTH, {"A": "perpendicular"})
    s1, s2 = ev.segments
    assert (s1.counts.occupied_observed, s1.counts.occupied_judged_free) == (3, 1)
    assert (s1.counts.free_observed, s1.counts.free_judged_occupied) == (2, 1)
    assert s2.counts.free_observed == 1 and s2.counts.free_judged_occupied == 1
    assert ev.total.type1 == 1 / 4
    assert ev.total.type2 == 2 / 3
    assert ev.by_kind["perpendicular"].occupied_observed == 2
    assert ev.coverage == 5 / 6 and ev.missed == ["F"]
    table = format_table("t", ev)
    assert "25.0%" in table and "coverage 83.3%" in table
    assert to_json(ev)["total"]["type1"] == 0.25


def test_unknown_stalls_are_counted_not_scored():
    ev = evaluate_messages([msg(1, 0, 1, [("Z", True)])], TRUTH)
    assert ev.total.unknown_stalls == 1 and ev.total.type1 is None


def test_passed_stalls_from_geometry():
    import numpy as np

    from agent.car.points import Poses
    from agent.lab.evaluate import passed_stalls
    from agent.model.stallmap import StallMapUtm
    from agent.model.vehicle import RadarProfileConfig, SensorMount, VehicleConfig

    # One right-looking radar (yaw -90, 80 deg, 10 m), driving east along y = 0.
    veh = VehicleConfig("v", 0.0, 0.0, RadarProfileConfig(), (SensorMount(3, 0, -0.9, -90.0),))
    t = np.arange(0, 20, 0.1)
    poses = Poses(t, t * 2.0, np.zeros_like(t), np.zeros_like(t), np.full(t.size, 2.0))

    def box(x0, y0):
        return np.array([[x0, y0], [x0 + 2.6, y0], [x0 + 2.6, y0 - 5.5], [x0, y0 - 5.5]])

    polys = [box(10, -3), box(20, -13.5), box(10, 3 + 5.5)]  # near right; 13.5 m away; left
    m = StallMapUtm.from_polygons(["near", "far", "left"], ["perpendicular"] * 3, polys)
    assert passed_stalls(poses, veh, m) == {"near"}
