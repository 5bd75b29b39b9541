"""The car's own map of its passes (agent/car/sinks/ownmap.py): the fusion's BeliefMap fed with
every message the car emits, written as GeoJSON, rebuilt from the spool after a restart."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agent.car.replay import replay_trip
from agent.car.sinks.ownmap import OwnMapSink
from agent.car.sinks.spool import SpoolSink, read_spool
from agent.car.trip import find_trip
from agent.model.calibration import load_calibration
from agent.model.errors import SkipCounter
from agent.model.stallmap import load_stall_map

STREET = Path(__file__).resolve().parents[1] / "replay_logs" / "street"

CAL = (
    'schema = "parkagent.calibration/1"\n'
    "[kinds.parallel]\ntype1 = 0.05\ntype2 = 0.05\nturnover_per_h = 1.0\nprior_occupancy = 0.6\n"
)


@pytest.fixture(scope="module")
def street_messages() -> list[dict]:
    msgs = replay_trip(find_trip(STREET)).messages
    assert msgs and all(m["stalls"] for m in msgs)
    return msgs


def _sink(tmp_path: Path) -> OwnMapSink:
    (tmp_path / "cal.toml").write_text(CAL)
    stall_map = load_stall_map(STREET / "map.geojson", SkipCounter())
    return OwnMapSink(tmp_path / "own.geojson", load_calibration(tmp_path / "cal.toml"), stall_map)


def test_each_message_updates_the_file_the_way_its_judgements_say(tmp_path, street_messages):
    sink = _sink(tmp_path)
    for msg in street_messages:
        sink.write(msg)
    doc = json.loads((tmp_path / "own.geojson").read_text())
    props = {f["id"]: f["properties"] for f in doc["features"]}
    reported = {s["id"]: s["occupied"] for m in street_messages for s in m["stalls"]}
    assert doc["stalls_observed"] == len(reported) and len(props) >= len(reported)
    t_end = max(m["segment"]["t_end"] for m in street_messages)
    assert doc["t"] == pytest.approx(t_end, abs=1e-3)
    for sid, occupied in reported.items():
        p = props[sid]
        # One observation with 5 % error rates moves the 0.6 prior to about 0.97 or 0.07.
        assert p["occupied"] is occupied, (sid, p)
        assert (p["p_occupied"] > 0.9) if occupied else (p["p_occupied"] < 0.1)
        assert p["observations"] == 1 and p["last_seen"] == pytest.approx(t_end, abs=1e-3)
    for sid in set(props) - set(reported):  # stalls of the map the car never saw
        assert props[sid]["observations"] == 0 and props[sid]["p_occupied"] == 0.6


def test_a_restart_rebuilds_the_same_map_from_the_spool(tmp_path, street_messages):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    spool = SpoolSink(tmp_path / "spool")
    live = _sink(tmp_path / "a")
    for msg in street_messages:
        spool.write(msg)
        live.write(msg)
    spool.close()
    restarted = _sink(tmp_path / "b")
    assert restarted.restore(read_spool(tmp_path / "spool")) == len(street_messages)
    assert restarted.doc() == live.doc()
    a, b = (tmp_path / d / "own.geojson" for d in "ab")
    assert a.read_bytes() == b.read_bytes()


def test_a_message_without_stalls_changes_nothing(tmp_path, street_messages):
    sink = _sink(tmp_path)
    before = sink.doc()
    sink.write({**street_messages[0], "stalls": []})
    assert sink.doc() == before and sink.messages == 0
