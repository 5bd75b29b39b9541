"""Messages for the fusion tests: the vehicles' keys, a stall model and a message maker
(shared by the fusion, poison and service tests)."""

from __future__ import annotations

from agent.model.belief import Markov, Measurement, StallModel

KEYS = {"probe-01": b"1" * 32, "probe-02": b"2" * 32}
MODEL = StallModel(Measurement(0.1, 0.2), Markov.from_turnover(0.5, 1.0))
T0 = 1_715_695_200.0


def make_msg(vid="probe-01", seq=1, t_end=T0 + 30.0, stalls=None) -> dict:
    stalls = stalls if stalls is not None else {"A-001": True, "A-002": False}
    return {
        "schema": "parkagent.occupancy/1",
        "vehicle_id": vid,
        "seq": seq,
        "segment": {
            "id": f"{vid}-{seq:06d}",
            "t_start": t_end - 30.0,
            "t_end": t_end,
            "points": 100,
            "heading_deg": 90.0,
        },
        "stalls": [
            {"id": k, "occupied": v, "p_occupied": 0.9 if v else 0.1} for k, v in stalls.items()
        ],
        "gaps": [],
        "clusters": [],
    }
