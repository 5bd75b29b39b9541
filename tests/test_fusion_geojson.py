"""The fused map as GeoJSON, from a BeliefMap (as the in-vehicle daemon would keep one)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agent.model.belief import BeliefMap
from agent.model.calibration import calibration_from_counts
from agent.model.errors import SkipCounter
from agent.model.geojson import build_geojson, rows_from_beliefs, write_geojson
from agent.model.stallmap import load_stall_map

REPO = Path(__file__).resolve().parents[1]
T = 1_715_695_200.0


@pytest.fixture(scope="module")
def stall_map():
    return load_stall_map(REPO / "replay_logs" / "street" / "map.geojson", SkipCounter())


def test_map_with_decay_and_unknown_stalls(stall_map, tmp_path):
    counts = {
        "parallel": {
            "occupied_observed": 99,
            "occupied_judged_free": 1,
            "free_observed": 49,
            "free_judged_occupied": 1,
        }
    }
    cal = calibration_from_counts(counts, turnover_per_h=1.0)
    model_for = cal.model_lookup(stall_map.kind_by_id())
    bm = BeliefMap(model_for)
    a, b = stall_map.ids[:2]
    bm.observe_message(
        {
            "segment": {"t_start": T - 30, "t_end": T},
            "stalls": [
                {"id": a, "occupied": True},
                {"id": b, "occupied": False},
                {"id": "X-1", "occupied": True},
            ],
        }
    )
    now = build_geojson(rows_from_beliefs(bm.beliefs), stall_map, model_for, T)
    later = build_geojson(rows_from_beliefs(bm.beliefs), stall_map, model_for, T + 3 * 3600)
    assert now["type"] == "FeatureCollection" and now["stalls_observed"] == 3
    assert len(now["features"]) == len(stall_map) + 1  # + the stall the map lacks
    p0 = {f["id"]: f["properties"] for f in now["features"]}
    p1 = {f["id"]: f["properties"] for f in later["features"]}
    prior = p0[a]["prior"]
    assert prior == pytest.approx((99 + 1) / (148 + 2), abs=1e-4)
    assert p0[a]["occupied"] and p0[a]["p_occupied"] > 0.98 and p0[a]["age_s"] == 0.0
    assert not p0[b]["occupied"] and p0[b]["p_occupied"] < 0.05
    assert p0[a]["last_seen_utc"] == "2024-05-14T14:00:00.000Z"
    # Three hours on both have relaxed toward the prior, from either side.
    assert prior < p1[a]["p_occupied"] < p0[a]["p_occupied"]
    assert p0[b]["p_occupied"] < p1[b]["p_occupied"] < prior
    assert p1[a]["age_s"] == 3 * 3600 and p1[a]["p_at_last_seen"] == p0[a]["p_occupied"]
    unseen = p0[stall_map.ids[-1]]
    assert unseen["last_seen"] is None and unseen["p_occupied"] == prior
    feats = {f["id"]: f for f in now["features"]}
    ring = feats[a]["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1] and len(ring) >= 4  # closed, as RFC 7946 wants
    assert feats["X-1"]["geometry"] is None
    write_geojson(tmp_path / "m.geojson", now)
    assert json.loads((tmp_path / "m.geojson").read_text()) == now
