"""Nothing fails silently: input that cannot be used is an error (exit 2) that names the
file and the line and says what to do; a failed run leaves its output file as it was."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from agent.cli.main import main
from agent.errors import InputError
from agent.io.tomlkeys import key_line
from agent.vehicle import load_vehicle

REPO = Path(__file__).resolve().parents[1]
PILOT = REPO / "replay_logs" / "pilot"


@pytest.fixture()
def trip(tmp_path) -> Path:
    d = tmp_path / "trip"
    shutil.copytree(PILOT, d)
    return d


def _err(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_a_radar_log_of_damaged_lines_names_the_first(trip, capsys):
    (trip / "radar.log").write_text("garbage\n(12.5) can0 60A#zz\n")
    assert main(["replay", str(trip), "--out", "-", "-q"]) == 2
    err = _err(capsys)
    assert f"{trip / 'radar.log'}:1: no CAN frame could be read" in err
    assert "damaged candump line: 2" in err and "nmea" not in err  # the log's own skips


def test_a_radar_log_with_no_radar_frame_says_which_ids_it_has(trip, capsys):
    (trip / "radar.log").write_text(
        "(1700000000.000000) can0 123#0011\n(1700000000.100000) can0 18FEF100#00\n"
    )
    assert main(["replay", str(trip), "--out", "-", "-q"]) == 2
    err = _err(capsys)
    assert "none of its 2 CAN frames" in err and "conti-ars-srr" in err
    assert "123, 18FEF100" in err


def test_a_failed_replay_leaves_the_old_output_and_no_temporary(trip, tmp_path, capsys):
    out = tmp_path / "keep" / "m.msgpack"
    out.parent.mkdir()
    out.write_bytes(b"the old messages")
    (trip / "radar.log").write_text("")
    assert main(["replay", str(trip), "--out", str(out), "-q"]) == 2
    assert out.read_bytes() == b"the old messages"
    assert sorted(p.name for p in out.parent.iterdir()) == ["m.msgpack"]
    # and a run that succeeds replaces it whole
    assert main(["replay", str(PILOT), "--out", str(out), "-q"]) == 0
    assert out.read_bytes() != b"the old messages" and out.stat().st_size > 100
    assert sorted(p.name for p in out.parent.iterdir()) == ["m.msgpack"]


@pytest.mark.parametrize(
    "old, new, line_text, words",
    [
        (
            'id = "sim-probe-01"',
            'idd = "sim-probe-01"',
            "idd =",
            ["[vehicle] unknown key 'idd'", "'id'"],
        ),
        ("[gps]", "[gpss]", "[gpss]", ["unknown section [gpss]", "[gps]?"]),
        ("antenna_x", "antena_x", "antena_x", ["[gps] unknown key 'antena_x'", "'antenna_x'"]),
    ],
)
def test_a_typo_in_the_vehicle_file_names_the_line_and_the_nearest_key(
    trip, old, new, line_text, words
):
    text = (trip / "vehicle.toml").read_text()
    assert old in text
    text = text.replace(old, new, 1)
    (trip / "vehicle.toml").write_text(text)
    line = next(i for i, ln in enumerate(text.splitlines(), 1) if ln.startswith(line_text))
    with pytest.raises(InputError) as e:
        load_vehicle(trip / "vehicle.toml")
    msg = str(e.value)
    assert msg.startswith(f"{trip / 'vehicle.toml'}:{line}: "), msg
    for w in words:
        assert w in msg, msg


def test_a_typo_in_the_third_sensor_names_its_own_line(trip, capsys):
    lines = (trip / "vehicle.toml").read_text().splitlines()
    starts = [i for i, ln in enumerate(lines) if ln.strip() == "[[radar.sensors]]"]
    assert len(starts) >= 3
    x = next(i for i in range(starts[2], len(lines)) if lines[i].startswith("x ="))
    lines[x] = "xx" + lines[x][1:]
    (trip / "vehicle.toml").write_text("\n".join(lines) + "\n")
    assert main(["replay", str(trip), "--out", "-", "-q"]) == 2
    err = _err(capsys)
    assert f"vehicle.toml:{x + 1}: [[radar.sensors]] number 3 unknown key 'xx'" in err
    assert "did you mean 'x'?" in err


def test_key_line_finds_keys_in_tables_and_arrays_of_tables():
    text = (
        '[vehicle]\nid = "a"\n\n[radar]\nprofile = "x"\n'
        "[[radar.sensors]]\nid = 0\nx = 1\n[[radar.sensors]]\nid = 1\n x = 2\n"
        '"quoted" = 1\n[gps]\nantenna_x = 0\n'
    )
    assert key_line(text, "vehicle", "id") == 2
    assert key_line(text, "radar", "profile") == 5
    assert key_line(text, "radar.sensors", "x", 0) == 8
    assert key_line(text, "radar.sensors", "x", 1) == 11
    assert key_line(text, "radar.sensors", "quoted", 1) == 12
    assert key_line(text, "", "gps") == 13
    assert key_line(text, "gps", "nothing") is None


def test_a_typo_in_agent_toml_names_the_line_and_the_nearest_key(tmp_path, capsys):
    cfg = tmp_path / "agent.toml"
    cfg.write_text('[vehicle]\nfile = "v.toml"\n\n[gps]\nsource = "serial"\ndevcie = "/dev/x"\n')
    assert main(["run", "--config", str(cfg)]) == 2
    err = _err(capsys)
    assert f"{cfg}:6: [gps] unknown key 'devcie'; did you mean 'device'?" in err
    cfg.write_text('[sinks]\nspool = true\nudpp = ["udp://127.0.0.1:5005"]\n')
    assert main(["run", "--config", str(cfg)]) == 2
    assert f"{cfg}:3: [sinks] unknown key 'udpp'; did you mean 'udp'?" in _err(capsys)


@pytest.mark.parametrize(
    "name, content, words",
    [
        ("map.geojson", None, ["a GeoJSON FeatureCollection (a stall map?)", "not occupancy"]),
        ("truth.json", None, ["ground truth", "not occupancy messages"]),
        ("empty.jsonl", "", ["empty: no occupancy message"]),
        ("blank.jsonl", "\n\n", ["empty: no occupancy message"]),
        ("other.jsonl", '{"schema": "x"}\n{"a": 1}\n', ["line 1", "schema 'x'"]),
    ],
)
def test_evaluate_messages_says_what_the_file_holds(trip, capsys, name, content, words):
    path = trip / name
    if content is not None:
        path.write_text(content)
    assert main(["evaluate", str(trip), "--messages", str(path)]) == 2
    err = _err(capsys)
    assert str(path) in err
    for w in words:
        assert w.replace("line 1", f"{path}:1") in err, err


def test_a_folder_of_trips_is_not_a_trip_and_the_error_says_so(tmp_path, capsys):
    shutil.copytree(PILOT, tmp_path / "trips" / "pilot")
    assert main(["replay", str(tmp_path / "trips"), "--out", "-"]) == 2
    err = _err(capsys)
    for name in ("radar.log", "radar.asc", "radar.blf", "radar.trc", "radar.log.gz"):
        assert name in err
    assert "it holds trip directories (pilot)" in err and "trips/*" in err
    (tmp_path / "empty").mkdir()
    assert main(["replay", str(tmp_path / "empty"), "--out", "-"]) == 2
    assert "a trip directory holds radar.log" in _err(capsys)


def test_an_unsigned_messages_file_still_reads(trip, tmp_path, capsys):
    # the stricter reader does not refuse good messages: JSON Lines from replay
    out = tmp_path / "m.jsonl"
    assert main(["replay", str(trip), "--out", str(out), "--format", "jsonl", "-q"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(trip), "--messages", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)
