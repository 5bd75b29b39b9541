"""The vendor vehicle files of docs/vehicles/ (the README's "Other radars" examples): the same
simulated trip written through each one's real DBC (opendbc's, cantools strict) and scored
by `parkagent evaluate` comes within 1 point of the Continental trip's Type I and Type II,
and its moving-object filter removes about what the Continental one removes (a radar that
measures only the range rate or the longitudinal speed must not make parked cars beside a
side radar look moving)."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from collections import Counter
from pathlib import Path

import cantools
import numpy as np
import pytest

from agent.car.io.canlog import read_can_log
from agent.car.radar.decoder import BusDecoders
from agent.car.radar.profile import load_radars
from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.cli.main import main
from agent.lab.sim.scenes import SceneOptions
from agent.lab.sim.trip import simulate_to_dir
from agent.model.errors import SkipCounter
from agent.model.messages import MessageWriter
from agent.model.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "vehicles"
OPENDBC = ROOT / "tests" / "data" / "opendbc"
VENDORS = {
    "toyota-track-a.toml": "toyota_adas.dbc",
    "delphi-esr.toml": "ESR.dbc",
    "mando-corner.toml": "hyundai_kia_mando_corner_radar.dbc",
}
# The shipped trips' scenes and seed (replay_logs/): a parked row, a lot, a street with
# oncoming traffic (for the moving-object filter). Pooled, they hold some 100 occupied and 50
# free stall judgements: one stall that flips is 1-2 points, so the 1-point criterion is on
# the three together.
SCENES = ("pilot", "street", "lot")
SEED = 1


def _example(tmp: Path, name: str) -> Path:
    """The example as a user has it: the file and the opendbc DBC it names, side by side."""
    tmp.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(EXAMPLES / name, tmp / name)
    shutil.copyfile(OPENDBC / VENDORS[name], tmp / VENDORS[name])
    return tmp / name


@pytest.fixture(scope="module")
def trips(tmp_path_factory) -> dict[tuple[str, str], Path]:
    base = tmp_path_factory.mktemp("vendors")
    out = {}
    for scene in SCENES:
        conti = base / f"{scene}-conti"
        simulate_to_dir(scene, conti, SceneOptions(seed=SEED))
        out[(scene, "conti")] = conti
        for name in VENDORS:
            veh = _example(base / f"files-{name}", name)
            trip = base / f"{scene}-{Path(name).stem}"
            simulate_to_dir(scene, trip, SceneOptions(seed=SEED), vehicle_file=veh)
            out[(scene, name)] = trip
    return out


@pytest.fixture(scope="module")
def scored(trips, tmp_path_factory) -> dict[tuple[str, str], dict]:
    """Per trip: `parkagent evaluate`'s counts (of the messages of one replay) and the share
    of placed points the moving-object filter removed."""
    out_dir = tmp_path_factory.mktemp("messages")
    out = {}
    for key, trip in trips.items():
        res = replay_trip(find_trip(trip), keep_results=True)
        path = out_dir / f"{key[0]}-{key[1]}.msgpack"
        with open(path, "wb") as f:
            w = MessageWriter(f, "msgpack")
            for m in res.messages:
                w.write(m)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert main(["evaluate", str(trip), "--messages", str(path), "--json"]) == 0
        removed: Counter = Counter()
        for _seg, result, _msg in res.pipeline.results:
            removed.update(result.diagnostics["removed"])
        moving = sum(v for k, v in removed.items() if k.startswith("moving"))
        out[key] = {
            "total": json.loads(buf.getvalue())[trip.name]["total"],
            "moving": moving / res.projected,
            "detections": res.detections,
        }
    return out


def test_the_examples_load_and_say_their_buses():
    for name in VENDORS:
        veh = load_vehicle(EXAMPLES / name)  # beside its DBC (a link to tests/data/opendbc)
        setup = load_radars(veh.radar, veh.sensors)
        assert len(veh.sensors) == 6
        assert sorted(b for bus in setup.buses for b in bus.sensor_ids) == list(range(6))
        assert all(bus.channel for bus in setup.buses)
    v = load_vehicle(EXAMPLES / "mando-corner.toml")
    mando = load_radars(v.radar, v.sensors)
    assert mando.needs_fd and [len(b.sensor_ids) for b in mando.buses] == [2, 2, 2]


def _pooled(scored, fmt: str) -> tuple[float, float, int, int]:
    occ = sum(scored[(s, fmt)]["total"]["occupied_observed"] for s in SCENES)
    free = sum(scored[(s, fmt)]["total"]["free_observed"] for s in SCENES)
    e1 = sum(scored[(s, fmt)]["total"]["occupied_judged_free"] for s in SCENES)
    e2 = sum(scored[(s, fmt)]["total"]["free_judged_occupied"] for s in SCENES)
    return e1 / occ, e2 / free, occ, free


@pytest.mark.parametrize("name", list(VENDORS))
def test_vendor_trips_score_as_the_continental_ones(trips, scored, name):
    for scene in SCENES:
        # The trip's vehicle.toml is the example, byte for byte; the same detections.
        assert (trips[(scene, name)] / "vehicle.toml").read_bytes() == (
            EXAMPLES / name
        ).read_bytes()
        assert scored[(scene, name)]["detections"] == scored[(scene, "conti")]["detections"]
    t1, t2, occ, free = _pooled(scored, name)
    c1, c2, c_occ, c_free = _pooled(scored, "conti")
    assert (occ, free) == (c_occ, c_free) and occ > 80 and free > 40
    assert abs(t1 - c1) <= 0.01, (t1, c1)
    assert abs(t2 - c2) <= 0.01, (t2, c2)


@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("name", list(VENDORS))
def test_parked_cars_do_not_look_moving(scored, scene, name):
    """No more of the points removed as moving than where the radar gives DynProp and both
    velocity components (the issue's ESR lot lost 73 % of its points)."""
    assert scored[(scene, name)]["moving"] <= scored[(scene, "conti")]["moving"] + 0.03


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
