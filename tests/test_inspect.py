"""`parkagent inspect`: what a log holds, per channel and sensor, on simulated trips of the
vendor examples (docs/vehicles/), and what it says of a misconfigured or damaged one."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from agent.car.radar import decoder as dec
from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.cli.main import main
from agent.lab.sim.scenes import SceneOptions
from agent.lab.sim.trip import simulate_to_dir

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "vehicles"


@pytest.fixture(scope="module")
def trips(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("inspect")
    out = {}
    for name in ("toyota-track-a", "mando-corner"):
        out[name] = base / name
        simulate_to_dir("pilot", out[name], SceneOptions(seed=2),
                        vehicle_file=EXAMPLES / f"{name}.toml")  # fmt: skip
    return out


def _inspect(capsys, *argv) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(["inspect", *map(str, argv)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_a_trip_per_channel_and_sensor(trips, capsys):
    trip = trips["toyota-track-a"]
    rc, out, _ = _inspect(capsys, trip, "--json")
    assert rc == 0
    rep = json.loads(out)
    lines = (trip / "radar.log").read_text().splitlines()
    assert set(rep["channels"]) == {f"can{i}" for i in range(6)}
    for name, ch in rep["channels"].items():
        n = sum(1 for x in lines if f" {name} " in x)
        assert ch["frames"] == n == ch["frames_read"]  # TRACK_A and TRACK_B: all read
        assert ch["frames_unknown_ids"] == 0 and ch["ids"] == 32
    res = replay_trip(find_trip(trip))
    assert sum(s["detections"] for s in rep["sensors"].values()) == res.detections
    for s, row in rep["sensors"].items():
        assert row["channel"] == f"can{s}"
        assert 13.0 < row["cycle_rate_hz"] < 18.0  # the simulated radars: 60-72 ms
        span = rep["channels"][row["channel"]]["span_s"]
        assert row["cycles"] == pytest.approx(row["cycle_rate_hz"] * span, rel=0.05)
        assert row["detections_per_cycle"] == round(row["detections"] / row["cycles"], 2)
        assert row["velocity"] == {"longitudinal speed only": row["detections"]}
        assert 0 < row["range_m"]["min"] <= row["range_m"]["p50"] <= row["range_m"]["max"] < 11
        assert row["azimuth_deg"]["min"] > -50 and row["azimuth_deg"]["max"] < 50  # FOV 80
        # The GPS came with the trip: the moving-object filter's share, and why.
        assert row["placed"] > 0 and row["ground_speed_known"] == row["placed"]
        assert row["moving_dynprop"] == 0  # Toyota has no DynProp
        assert row["moving_ground_speed"] < 0.1 * row["placed"]
    assert rep["crc_failed"] == 0 and rep["skipped"] == {}
    rc, text, _ = _inspect(capsys, trip)
    assert "channel can3: " in text and "sensor 3 on can3: " in text
    assert re.search(r"moving: \d+\.\d % of \d+ placed points", text)


def test_dump_prints_the_detections_as_json_lines(trips, capsys):
    trip = trips["mando-corner"]
    rc, out, err = _inspect(capsys, trip / "radar.log", "--vehicle", trip / "vehicle.toml",
                            "--dump")  # fmt: skip
    assert rc == 0
    rows = [json.loads(x) for x in out.splitlines()]
    assert len(rows) == replay_trip(find_trip(trip)).detections
    first = rows[0]
    assert {"t", "channel", "sensor", "obj_id", "x_m", "y_m", "range_m", "azimuth_deg"} <= set(
        first
    )
    assert "range_rate_mps" in first and "vrel_long_mps" not in first  # only what it measures
    assert {r["channel"] for r in rows} == {"can0", "can1", "can2"}
    assert "no CRC failures" in err  # the report went to stderr


def test_a_misconfigured_vehicle_is_told_what_it_gets(trips, capsys, tmp_path):
    trip = trips["toyota-track-a"]
    veh = (trip / "vehicle.toml").read_text().replace('channel = "can5"', 'channel = "can9"')
    (tmp_path / "vehicle.toml").write_text(veh)
    shutil.copyfile(trip / "toyota_adas.dbc", tmp_path / "toyota_adas.dbc")
    rc, out, _ = _inspect(capsys, trip / "radar.log", "--vehicle", tmp_path / "vehicle.toml",
                          "--json")  # fmt: skip
    rep = json.loads(out)
    assert rep["skipped"][dec.R_CHANNEL] == rep["channels"]["can5"]["frames"]
    assert rep["sensors"]["5"]["detections"] == 0 and rep["sensors"]["5"]["cycles"] == 0
    rc, text, _ = _inspect(capsys, trip / "radar.log", "--vehicle", tmp_path / "vehicle.toml")
    assert "no [[radar.sensors]] names" in text


def test_failed_crcs_are_counted(trips, capsys, tmp_path):
    trip = trips["mando-corner"]
    lines = (trip / "radar.log").read_text().splitlines()
    hit = 0
    for i, line in enumerate(lines):
        if " 101##1" in line and hit < 3:  # a bit flipped in three point frames
            head, data = line.rsplit("##1", 1)
            lines[i] = f"{head}##1{data[:-1]}{'0' if data[-1] != '0' else '1'}"
            hit += 1
    for f in ("vehicle.toml", "hyundai_kia_mando_corner_radar.dbc"):
        shutil.copyfile(trip / f, tmp_path / f)
    (tmp_path / "radar.log").write_text("\n".join(lines) + "\n")
    rc, out, _ = _inspect(capsys, tmp_path / "radar.log", "--json")
    rep = json.loads(out)
    assert rep["crc_failed"] == 3 and rep["skipped"][dec.R_CRC] == 3
    assert rep["with_gps"] is False  # no gps.nmea beside this log


def test_without_a_vehicle_file_only_the_channels(trips, capsys, tmp_path):
    shutil.copyfile(trips["mando-corner"] / "radar.log", tmp_path / "radar.log")
    rc, out, _ = _inspect(capsys, tmp_path / "radar.log", "--json")
    rep = json.loads(out)
    assert rc == 0 and rep["sensors"] == {} and rep["buses"] == {}
    ch = rep["channels"]["can1"]
    assert ch["can_fd_frames"] == ch["frames"] == ch["frames_unknown_ids"]
    assert (
        set(ch["unknown_ids"]) == {"0x200", "0x201", "0x204", "0x100", "0x101"}
        or len(ch["unknown_ids"]) == 5
    )
    rc = main(["inspect", str(tmp_path / "none.log")])
    assert rc == 2  # a clear error, not a traceback
