"""Limits that bound cost (issue 16, item 3): whatever the values in the input say, a
replay's time and memory stay linear in its size, and what is out of bounds is our own
error (exit 2, the file named) or a counted skip.

The replays of damaged trips run in a child process under an address-space limit, so
that an allocation sized by a time span or a distance fails there (MemoryError) instead
of taking the machine, and a generous timeout stands for "does not hang".
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent.car.points import Poses
from agent.car.segmenter import Segmenter
from agent.model.errors import InputError, SkipCounter

REPO = Path(__file__).resolve().parents[1]
PILOT = REPO / "replay_logs" / "pilot"
LIMIT_BYTES = 3 << 30  # a pilot replay needs ~150 MB
TIMEOUT_S = 600  # a pilot replay takes seconds


def _checksum(body: str) -> str:
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"{c:02X}"


def copy_trip(dst: Path) -> Path:
    shutil.copytree(PILOT, dst)
    return dst


def replay_in_child(trip: Path) -> dict:
    """The trip's replay in a child process limited to LIMIT_BYTES of address space:
    {"messages", "skips", "projected"} or {"error": ...}."""
    code = f"""
import json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, ({LIMIT_BYTES}, {LIMIT_BYTES}))
from agent.car.replay import replay_trip
from agent.car.trip import find_trip
try:
    r = replay_trip(find_trip(sys.argv[1]))
    out = {{"messages": len(r.messages), "skips": r.skips.as_dict(), "projected": r.projected,
           "lengths": [m["segment"]["t_end"] - m["segment"]["t_start"] for m in r.messages]}}
except BaseException as e:
    out = {{"error": type(e).__name__ + ": " + str(e)[:300]}}
print(json.dumps(out))
"""
    p = subprocess.run(
        [sys.executable, "-c", code, str(trip)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def clean() -> dict:
    return replay_in_child(PILOT)


# ------------------------------------------------------------------- place and time


def _line_poses(t: np.ndarray, x: np.ndarray) -> Poses:
    return Poses(
        t=t, x_m=x, y_m=np.zeros_like(x), heading_rad=np.zeros_like(x), speed_mps=np.full_like(x, 5)
    )


def test_a_position_jump_cuts_the_segment_and_is_counted():
    t = np.arange(0.0, 60.0, 0.1)
    x = 5.0 * t
    x[300] += 4.4e6  # one fix 4,400 km off, then back
    seg = Segmenter()
    seg.push_poses(_line_poses(t, x))
    segments = seg.close()
    assert segments
    for s in segments:
        span = float(np.ptp(s.poses.x_m))
        assert span < 400.0, (s.close_reason, span)  # none reaches across the jump
    assert seg.skips.counts["gps: position jump (segment cut)"] == 2
    # Nothing else was lost: the poses either side are in segments.
    kept = np.concatenate([s.poses.t for s in segments])
    assert np.isin(np.delete(t, 300), kept).all()


def test_a_fix_4400_km_off_in_a_replay(tmp_path, clean):
    trip = copy_trip(tmp_path / "jump")
    lines = (trip / "gps.nmea").read_text().splitlines(True)
    n = 0
    for i, ln in enumerate(lines):
        m = re.match(r"^(\(\S+\) )\$(GNRMC|GNGGA)(,.*)\*[0-9A-F]{2}$", ln.strip())
        if not m:
            continue
        if 500 <= n < 502:  # one epoch's RMC and GGA, 40 degrees south, checksums valid
            body = (m.group(2) + m.group(3)).replace(",4218.", ",0218.")
            lines[i] = f"{m.group(1)}${body}*{_checksum(body)}\n"
        n += 1
    (trip / "gps.nmea").write_text("".join(lines))
    r = replay_in_child(trip)
    assert "error" not in r, r
    assert r["skips"]["gps: position jump (segment cut)"] == 2
    assert r["messages"] >= clean["messages"]
    assert r["projected"] >= 0.9 * clean["projected"]


def test_gps_time_that_jumps_forward_and_back(tmp_path, clean):
    """One epoch dated 30 years ahead (valid checksums), then the receiver's right time:
    before, every fix after it was "not after the previous fix" and the trip ended there."""
    trip = copy_trip(tmp_path / "timejump")
    lines = (trip / "gps.nmea").read_text().splitlines(True)
    for i, ln in enumerate(lines):
        m = re.match(r"^(\(\S+\) )\$(GNRMC,.*)\*[0-9A-F]{2}$", ln.strip())
        if m and i > len(lines) // 3:
            body = m.group(2).replace(",140524,", ",140554,")
            lines[i] = f"{m.group(1)}${body}*{_checksum(body)}\n"
            break
    (trip / "gps.nmea").write_text("".join(lines))
    r = replay_in_child(trip)
    assert "error" not in r, r
    assert r["skips"]["gps: time jumped back (segment cut)"] == 1
    assert r["projected"] >= 0.9 * clean["projected"]


def test_radar_timestamps_that_jump(tmp_path, clean):
    """The last frame's timestamp with an extra digit (the replay used to allocate an
    array from the first frame's second to it: 1.4 TB); the second half shifted by
    +1e9 s (8 GB)."""
    trip = copy_trip(tmp_path / "digit")
    lines = (trip / "radar.log").read_text().splitlines(True)
    lines[-1] = lines[-1].replace("(1715", "(17150", 1)
    (trip / "radar.log").write_text("".join(lines))
    r = replay_in_child(trip)
    assert "error" not in r, r
    assert r["skips"]["radar: frame time far from every GPS fix"] == 1
    assert r["projected"] == clean["projected"]

    trip = copy_trip(tmp_path / "shift")
    lines = (trip / "radar.log").read_text().splitlines(True)
    half = len(lines) // 2
    for i in range(half, len(lines)):
        lines[i] = re.sub(r"^\((\d+)\.", lambda m: f"({int(m.group(1)) + 10**9}.", lines[i])
    (trip / "radar.log").write_text("".join(lines))
    r = replay_in_child(trip)
    assert "error" not in r, r
    assert r["skips"]["radar: frame time far from every GPS fix"] == len(lines) - half
    assert r["projected"] > 0


# ------------------------------------------------------------------------ NMEA lines


def test_a_400_digit_host_time_prefix_is_counted():
    from agent.car.gps.nmea import R_PREFIX, NmeaParser

    lines = [ln for ln in (PILOT / "gps.nmea").read_text().splitlines() if "GGA" in ln][:200]
    lines[10] = "(" + "9" * 400 + ") " + lines[10].split(") ", 1)[1]
    p = NmeaParser()
    n = len(p.feed(lines)) + len(p.flush())
    assert n == 199
    assert p.skips.as_dict() == {R_PREFIX: 1}


def test_an_overlong_nmea_line_is_counted():
    from agent.car.gps.nmea import R_TOO_LONG, NmeaParser

    lines = [ln for ln in (PILOT / "gps.nmea").read_text().splitlines() if "GGA" in ln][:50]
    lines[5] = lines[5] + "," * 100_000
    p = NmeaParser()
    assert len(p.feed(lines)) + len(p.flush()) == 49
    assert p.skips.as_dict() == {R_TOO_LONG: 1}


# ------------------------------------------------------------------------ CAN logs


def test_one_huge_candump_line_among_many_odd_ones(tmp_path):
    """Lines the fixed-layout parser does not take go to the general one, which laid them
    out in a matrix as wide as the longest: 20,000 lines and one of 5 MB made 100 GB."""
    from agent.car.io.canlog import R_DAMAGED, read_can_log

    lines = [f"({1715695200 + i * 0.01:.6f}) can0 60A#00112233 R\n" for i in range(20000)]
    lines.insert(100, "(1715695200.000000) can0 60A#" + "00" * 2_500_000 + "\n")
    (tmp_path / "r.log").write_text("".join(lines))
    code = f"""
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, ({LIMIT_BYTES}, {LIMIT_BYTES}))
from agent.model.errors import SkipCounter
from agent.car.io.canlog import read_can_log
s = SkipCounter()
n = sum(len(b) for b in read_can_log(sys.argv[1], s, fast=True))
print(n, s.counts[{R_DAMAGED!r}])
"""
    p = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "r.log")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split() == ["20000", "1"]
    s = SkipCounter()
    assert sum(len(b) for b in read_can_log(tmp_path / "r.log", s)) == 20000  # python-can


TAB_LINES = [
    "(1.000000) can0\tcan1 123#0011",  # an interface name with a tab in it: 4 fields
    "(2.000000)\tcan0\t124#00",  # tabs between the fields: candump's grammar allows them
    "(3.000000) can0 125#00\t",  # a trailing tab
    "(4.000000) can0 126#00 T",
    "(5.000000) can0\t127#00\tR",  # a direction flag after a tab
    "(6.000000) can\x0b0 128#00",  # a vertical tab inside the name: whitespace too
    "(7.000000) can0 129#00 \tR",
    "(8.000000) c\u00e9n0 12A#00",  # not ASCII
]


def test_the_two_candump_readers_agree_on_tabs(tmp_path):
    from agent.car.io.canlog import read_can_log

    (tmp_path / "t.log").write_text("\n".join(TAB_LINES) + "\n", encoding="utf-8")
    got = []
    for fast in (False, True):
        s = SkipCounter()
        frames = [
            (float(t), int(i))
            for b in read_can_log(tmp_path / "t.log", s, fast=fast)
            for t, i in zip(b.t, b.can_id, strict=True)
        ]
        got.append((frames, s.as_dict()))
    assert got[0] == got[1]
    frames = dict(got[0][0])
    # The 4-field lines and the vertical tab are damaged; a name of other bytes is a name.
    assert sorted(frames) == [2.0, 3.0, 4.0, 5.0, 7.0, 8.0]


# ------------------------------------------------------------------------ files


def _map_with(coords) -> str:
    feat = {
        "type": "Feature",
        "properties": {"id": "X-1", "kind": "parallel"},
        "geometry": {"type": "Polygon", "coordinates": [coords]},
    }
    ok = {
        "type": "Feature",
        "properties": {"id": "X-2", "kind": "parallel"},
        "geometry": {
            "type": "Polygon",
            "coordinates": [[[8.0, 50.0], [8.0001, 50.0], [8.0001, 50.0001], [8.0, 50.0]]],
        },
    }
    return json.dumps({"type": "FeatureCollection", "features": [feat, ok]})


def test_stall_map_limits():
    from agent.model.stallmap import MAX_CORNERS, parse_stall_map

    big = "1" + "0" * 400
    text = _map_with([[8.0, 50.0], [8.0001, 50.0], [8.0, 50.0001], [8.0, 50.0]])
    text = text.replace("[8.0001, 50.0], [8.0, 50.0001]", f"[{big}, 50.0], [8.0, 50.0001]", 1)
    s = SkipCounter()
    m = parse_stall_map(text, "m.geojson", s)
    assert m.ids == ["X-2"] and s.total() == 1  # the 400-digit integer: a bad coordinate
    a = np.linspace(0, 2 * np.pi, 3000, endpoint=False)
    ring = [[8.0 + 1e-4 * np.cos(x), 50.0 + 1e-4 * np.sin(x)] for x in a]
    s = SkipCounter()
    m = parse_stall_map(_map_with([*ring, ring[0]]), "m.geojson", s)
    assert m.ids == ["X-2"]
    assert s.counts[f"stall map: more than {MAX_CORNERS} corners"] == 1
    s = SkipCounter()
    doc = json.loads(_map_with([[8.0, 50.0], [8.0001, 50.0], [8.0, 50.0001], [8.0, 50.0]]))
    doc["features"] = doc["features"] * 3  # duplicate ids aside, the cap comes first
    m = parse_stall_map(json.dumps(doc), "m.geojson", s, max_stalls=2)
    assert len(m.ids) <= 2 and s.counts["stall map: more than 2 stalls"] == 4


def _deep(n: int) -> str:
    return "[" * n + "]" * n


@pytest.mark.parametrize("depth", [40, 5000])
def test_deep_nesting_in_files_is_our_error_naming_the_file(tmp_path, depth):
    from agent.car.config import load_config
    from agent.lab.truth import load_truth
    from agent.model.stallmap import load_stall_map
    from agent.model.vehicle import load_vehicle

    cases = {
        "map.geojson": (
            f'{{"type": "FeatureCollection", "features": [], "x": {_deep(depth)}}}',
            lambda p: load_stall_map(p, SkipCounter()),
        ),
        "truth.json": (f'{{"stalls": [], "x": {_deep(depth)}}}', load_truth),
        "vehicle.toml": (f"[vehicle]\nid = 'a'\nx = {_deep(depth)}\n", load_vehicle),
        "agent.toml": (f"[vehicle]\nx = {_deep(depth)}\n", load_config),
    }
    for name, (text, load) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        with pytest.raises(InputError) as e:
            load(path)
        assert str(path) in str(e.value), (name, str(e.value))


def test_deep_nesting_exits_2(tmp_path, capsys):
    from agent.cli.main import main

    trip = copy_trip(tmp_path / "deep")
    (trip / "truth.json").write_text('{"stalls": [], "x": ' + _deep(100_000) + "}")
    assert main(["evaluate", str(trip), "--messages", str(tmp_path / "none.msgpack")]) == 2
    err = capsys.readouterr().err
    assert "truth.json" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "doc, says",
    [
        ({"stalls": [], "intervals": 5}, "intervals"),
        ({"stalls": [], "passed": 5}, "passed"),
        ({"stalls": [], "passed": [[1]]}, "passed"),
        ({"stalls": [], "intervals": [{"id": "a", "occupied": [[0, "x"]]}]}, "intervals"),
        ({"stalls": [], "intervals": [{"id": "a", "occupied": [[0, 1e400]]}]}, "intervals"),
        ({"stalls": [{"id": {"a": 1}, "occupied": True}]}, "stalls[0]"),
        ({"stalls": 5}, "stalls"),
    ],
)
def test_truth_shapes_are_clear_errors(doc, says):
    from agent.lab.truth import parse_truth

    text = json.dumps(doc).replace("Infinity", "1e400")
    with pytest.raises(InputError) as e:
        parse_truth(text, "truth.json")
    assert says in str(e.value) and "truth.json" in str(e.value)


@pytest.mark.parametrize(
    "sensors, says",
    [
        ("[[radar.sensors]]\nid = 1000000000\n", "id"),
        ("".join(f"[[radar.sensors]]\nid = {i}\n" for i in range(100)), "sensors"),
        ("[[radar.sensors]]\nid = 0\nx = 1e400\n", "x"),
    ],
)
def test_vehicle_limits(sensors, says):
    from agent.model.vehicle import parse_vehicle

    with pytest.raises(InputError) as e:
        parse_vehicle(f"[vehicle]\nid = 'v'\n[radar]\n{sensors}", "v.toml")
    assert says in str(e.value) and "v.toml" in str(e.value)


def test_radar_profile_errors_name_the_vehicle_file(tmp_path):
    """The profile's checks (agent.car.radar.profile) know no file; the front end names it."""
    from agent.car.pipeline import FrontEnd
    from agent.model.vehicle import load_vehicle

    path = tmp_path / "v.toml"
    path.write_text(
        "[vehicle]\nid = 'v'\n[radar]\nprofile = 'conti-ars-srr'\ncycle_timeout_s = -1\n"
        "[[radar.sensors]]\nid = 0\n"
    )
    with pytest.raises(InputError) as e:
        FrontEnd(load_vehicle(path))
    assert str(e.value).startswith(f"{path}: ") and "cycle_timeout_s" in str(e.value)


def test_the_candump_writer_and_readers_agree_on_names_with_whitespace(tmp_path):
    """agent.car.io.candump writes no name the readers would split (a tab is a separator to
    both of them); a name without whitespace reads back through both readers."""
    from agent.car.io.candump import write_candump
    from agent.car.io.canlog import read_can_log

    t, ids, data = np.array([1.0, 2.0]), np.array([0x60A, 0x60B]), [b"\x01", b"\x02\x03"]
    for bad in ("can0\tcan1", "can0 x", "can\x0b0", "can\u00e90", "can0\n"):
        with pytest.raises(ValueError, match="interface name"):
            write_candump(tmp_path / "x.log", t, ids, data, iface=bad)
    write_candump(tmp_path / "ok.log", t, ids, data, iface="vcan-0_x.1")
    for fast in (False, True):
        s = SkipCounter()
        frames = [b for b in read_can_log(tmp_path / "ok.log", s, fast=fast)]
        assert s.total() == 0 and sum(len(b) for b in frames) == 2
