"""Bad input through the real command line: a clear one-line message or a counted skip,
never a traceback, and the rest of the trip still processed (docs/formats.md §9 (command line))."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PILOT = REPO / "replay_logs" / "pilot"


def parkagent(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agent", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture()
def trip(tmp_path) -> Path:
    d = tmp_path / "trip"
    shutil.copytree(PILOT, d)
    return d


def replay_jsonl(trip: Path, tmp_path: Path) -> tuple[subprocess.CompletedProcess, list[dict]]:
    out = tmp_path / "m.jsonl"
    r = parkagent("replay", str(trip), "--out", str(out), "--format", "jsonl", cwd=tmp_path)
    msgs = [json.loads(x) for x in out.read_text().splitlines()] if out.exists() else []
    return r, msgs


def test_damaged_lines_are_counted_and_the_trip_still_processed(trip, tmp_path):
    radar = (trip / "radar.log").read_text().splitlines(keepends=True)
    radar[100] = radar[100][:17] + "\n"  # truncated line
    radar.insert(200, "(1715695210.000000) can0 7FF#0011223344556677\n")  # unknown id
    (trip / "radar.log").write_text("".join(radar))
    gps = (trip / "gps.nmea").read_text().splitlines(keepends=True)
    i = next(k for k, x in enumerate(gps) if "RMC" in x)
    gps[i] = gps[i].replace("*", "*0") if "*" in gps[i] else gps[i]  # bad checksum
    (trip / "gps.nmea").write_text("".join(gps))
    stalls = json.loads((trip / "map.geojson").read_text())
    stalls["features"][0]["geometry"]["coordinates"] = [[[0, 0], [1, 1]]]  # broken polygon
    (trip / "map.geojson").write_text(json.dumps(stalls))

    r, msgs = replay_jsonl(trip, tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    summary = r.stdout
    assert "radar.log:101" in summary  # the truncated line, by number
    assert "unknown" in summary.lower()  # the unknown id was counted
    assert "checksum" in summary.lower()
    assert "stall map" in summary
    assert msgs and sum(len(m["stalls"]) for m in msgs) >= 15  # 16 of 17 stalls remain


@pytest.mark.parametrize("victim", ["radar.log", "gps.nmea", "vehicle.toml"])
def test_missing_file_is_a_one_line_error(trip, tmp_path, victim):
    (trip / victim).unlink()
    r, _ = replay_jsonl(trip, tmp_path)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = [x for x in r.stderr.splitlines() if x.startswith("parkagent:")]
    assert len(lines) == 1 and str(trip) in lines[0]


def test_an_empty_radar_log_is_an_error_that_names_it(trip, tmp_path):
    # Not a run that "completed" with nothing in it: a trip with no frame says nothing true.
    (trip / "radar.log").write_text("")
    (tmp_path / "m.jsonl").write_text('{"old": 1}\n')
    r, _ = replay_jsonl(trip, tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert f"{trip / 'radar.log'}: the radar log is empty" in r.stderr
    assert (tmp_path / "m.jsonl").read_text() == '{"old": 1}\n'  # --out kept as it was


def test_map_that_is_not_json_names_the_file_and_line(trip, tmp_path):
    (trip / "map.geojson").write_text('{"type": "FeatureCollection",\n "features": [oops]}\n')
    r, _ = replay_jsonl(trip, tmp_path)
    assert r.returncode == 2
    assert f"{trip / 'map.geojson'}:2" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_vehicle_file_names_the_line(trip, tmp_path):
    (trip / "vehicle.toml").write_text("[vehicle]\nid = \n")
    r, _ = replay_jsonl(trip, tmp_path)
    assert r.returncode == 2
    assert "vehicle.toml" in r.stderr and "line 2" in r.stderr
    assert "Traceback" not in r.stderr


def test_usage_error_exits_2(tmp_path):
    r = parkagent("replay", "--format", "xml", cwd=tmp_path)
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = parkagent("replay", str(tmp_path / "nowhere"), cwd=tmp_path)
    assert r.returncode == 2 and "no such trip directory" in r.stderr
