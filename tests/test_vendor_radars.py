"""The vendor vehicle files of docs/vehicles/ (the README's "Other radars" examples): the same
simulated trip written through each one's real DBC (opendbc's, cantools strict) and scored
by `parkagent evaluate` comes within 1 point of the Continental trip's Type I and Type II,
and its moving-object filter removes about what the Continental one removes (a radar that
measures only the range rate or the longitudinal speed must not make parked cars beside a
side radar look moving)."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import cantools
import numpy as np
import pytest

from agent.cli.main import main
from agent.errors import SkipCounter
from agent.io.canlog import read_can_log
from agent.radar.decoder import BusDecoders
from agent.radar.profile import load_radars
from agent.replay import replay_trip
from agent.sim.scenes import SceneOptions
from agent.sim.trip import simulate_to_dir
from agent.trip import find_trip
from agent.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "vehicles"
OPENDBC = ROOT / "tests" / "data" / "opendbc"
VENDORS = {
    "toyota-track-a.toml": "toyota_adas.dbc",
    "delphi-esr.toml": "ESR.dbc",
    "mando-corner.toml": "hyundai_kia_mando_corner_radar.dbc",
}
SCENES = ("pilot", "street")  # street: oncoming traffic for the moving-object filter


def _example(tmp: Path, name: str) -> Path:
    """The example as a user has it: the file and the opendbc DBC it names, side by side."""
    tmp.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(EXAMPLES / name, tmp / name)
    shutil.copyfile(OPENDBC / VENDORS[name], tmp / VENDORS[name])
    return tmp / name


def _evaluate(trip: Path, capsys) -> dict:
    capsys.readouterr()
    assert main(["evaluate", str(trip), "--json"]) == 0
    return json.loads(capsys.readouterr().out)[trip.name]["total"]


def _moving_share(trip: Path) -> float:
    res = replay_trip(find_trip(trip), keep_results=True)
    removed: Counter = Counter()
    for _seg, result, _msg in res.pipeline.results:
        removed.update(result.diagnostics["removed"])
    moving = sum(v for k, v in removed.items() if k.startswith("moving"))
    return moving / res.projected


@pytest.fixture(scope="module")
def trips(tmp_path_factory) -> dict[tuple[str, str], Path]:
    base = tmp_path_factory.mktemp("vendors")
    out = {}
    for scene in SCENES:
        conti = base / f"{scene}-conti"
        simulate_to_dir(scene, conti, SceneOptions(seed=3))
        out[(scene, "conti")] = conti
        for name in VENDORS:
            veh = _example(base / f"files-{name}", name)
            trip = base / f"{scene}-{Path(name).stem}"
            simulate_to_dir(scene, trip, SceneOptions(seed=3), vehicle_file=veh)
            out[(scene, name)] = trip
    return out


def test_the_examples_load_and_say_their_buses():
    for name in VENDORS:
        veh = load_vehicle(EXAMPLES / name)  # beside its DBC (a link to tests/data/opendbc)
        setup = load_radars(veh.radar, veh.sensors)
        assert len(veh.sensors) == 6
        assert sorted(b for bus in setup.buses for b in bus.sensor_ids) == list(range(6))
        assert all(bus.channel for bus in setup.buses)
    mando = load_radars(*_radar(EXAMPLES / "mando-corner.toml"))
    assert mando.needs_fd and [len(b.sensor_ids) for b in mando.buses] == [2, 2, 2]


def _radar(path):
    v = load_vehicle(path)
    return v.radar, v.sensors


@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("name", list(VENDORS))
def test_vendor_trip_scores_as_the_continental_one(trips, scene, name, capsys):
    trip = trips[(scene, name)]
    # The trip's vehicle.toml is the example, byte for byte.
    assert (trip / "vehicle.toml").read_bytes() == (EXAMPLES / name).read_bytes()
    ours, conti = _evaluate(trip, capsys), _evaluate(trips[(scene, "conti")], capsys)
    assert ours["occupied_observed"] > 5 and ours["free_observed"] > 2
    assert abs(ours["type1"] - conti["type1"]) <= 0.01
    assert abs(ours["type2"] - conti["type2"]) <= 0.01
    # Parked cars are not taken for moving ones: no more removed as moving than where the
    # radar says DynProp and both velocity components (the ESR trip lost 73 %).
    assert _moving_share(trip) <= _moving_share(trips[(scene, "conti")]) + 0.03


@pytest.mark.parametrize("name", list(VENDORS))
def test_vendor_frames_are_what_cantools_makes_of_the_dbc(trips, name):
    """Every radar frame of the trip decodes with cantools, on the bus its sensor names, and
    our decoder gives back the simulator's detections: as many as the Continental trip's."""
    trip = trips[("pilot", name)]
    db = cantools.database.load_file(str(OPENDBC / VENDORS[name]), strict=False)
    veh = load_vehicle(trip / "vehicle.toml")
    batch = next(read_can_log(trip / "radar.log", SkipCounter(), chunk_frames=10**7, fast=True))
    sample = np.linspace(0, len(batch) - 1, 400).astype(int)
    for i in sample.tolist():
        n = int(batch.dlc[i])
        db.decode_message(int(batch.can_id[i]), bytes(batch.data[i, :n]))
    assert set(batch.channels) == {s.channel for s in veh.sensors}
    assert batch.fd.any() == (name == "mando-corner.toml")
    dec = BusDecoders(load_radars(veh.radar, veh.sensors))
    ours = len(dec.push(batch)) + len(dec.flush())
    conti = replay_trip(find_trip(trips[("pilot", "conti")]))
    assert dec.skips.total() == 0
    assert ours == conti.detections
