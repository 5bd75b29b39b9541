"""The bench harness on the host: its time stretch and comparison logic, and a whole run of
a pilot slice through the live daemon (python-can udp_multicast standing in for vcan0 on a
kernel without CAN; the canplayer run on real SocketCAN is tests/vcan/test_daemon_harness.py).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent.car.io.nmealog import read_nmea_log
from agent.car.trip import find_trip
from agent.lab.harness.compare import StallView, differing_stalls, stall_views
from agent.lab.harness.files import (
    NmeaStretcher,
    gps_schedule,
    radar_frames,
    slice_trip,
    stretch_trip,
    write_as_played,
)
from agent.lab.harness.vcan import HarnessEnvError, bring_up_vcan
from agent.model.errors import InputError, SkipCounter

REPO = Path(__file__).resolve().parents[1]
PILOT = REPO / "replay_logs" / "pilot"
STREET = REPO / "replay_logs" / "street"


def test_stretch_keeps_the_clock_relation_and_checksums(tmp_path):
    src = find_trip(slice_trip(STREET, tmp_path / "slice", 12.0))
    out = stretch_trip(src, 0.5, tmp_path / "slow")
    a = radar_frames(src.radar)
    b = radar_frames(out.radar)
    np.testing.assert_allclose(b.t - b.t[0], 2 * (a.t - a.t[0]), atol=2e-6)
    assert np.array_equal(a.can_id, b.can_id) and np.array_equal(a.data, b.data)
    fa = read_nmea_log(src.gps, sa := SkipCounter())
    fb = read_nmea_log(out.gps, sb := SkipCounter())
    # Every fix survives (checksums redone) and the damaged lines stay damaged.
    assert len(fb) == len(fa) > 100
    assert sb.as_dict() == sa.as_dict()
    np.testing.assert_allclose(np.diff(fb.t_utc), 2 * np.diff(fa.t_utc), atol=0.011)
    np.testing.assert_allclose(np.diff(fb.t_host), 2 * np.diff(fa.t_host), atol=2e-6)
    # host - UTC (clock offset + latency) keeps its level: latency is stretched too.
    da, db = fa.t_host - fa.t_utc, fb.t_host - fb.t_utc
    assert abs(np.median(db) - np.median(da)) < 0.02
    np.testing.assert_allclose(fb.lat_deg, fa.lat_deg)
    np.testing.assert_allclose(fb.speed_mps, fa.speed_mps)  # speeds are left alone


def test_stretch_rewrites_date_across_midnight():
    s = NmeaStretcher(0.5, anchor_utc=1715731199.0)  # 2024-05-14 23:59:59
    line = "$GNRMC,235959.50,A,4218.01914,N,08342.30050,W,0.165,30.19,140524,,,A*5F"
    body = line[1 : line.index("*")]
    cs = 0
    for ch in body:
        cs ^= ord(ch)
    line = f"${body}*{cs:02X}"
    out = s.line(line)
    fields = out.split(",")
    assert fields[1] == "000000.00" and fields[9] == "150524"  # +1 s, on the next day
    b2 = out[1 : out.index("*")]
    cs2 = 0
    for ch in b2:
        cs2 ^= ord(ch)
    assert out.endswith(f"*{cs2:02X}")
    bad = line[:-2] + "00"  # bad checksum: left as it was
    assert s.line(bad) == bad


def test_schedule_needs_host_prefixes(tmp_path):
    p = tmp_path / "gps.nmea"
    p.write_text("$GNRMC,140000.00,A,4218.01914,N,08342.30050,W,0.165,30.19,140524,,,A*51\n")
    with pytest.raises(InputError, match="host-time prefix"):
        gps_schedule(p, 0.0)
    p.write_text("(100.5) $GPTXT,a*00\n(100.0) $GPTXT,b*00\n")
    assert gps_schedule(p, 100.0) == [(0.0, "$GPTXT,b*00"), (0.5, "$GPTXT,a*00")]


def test_the_trip_as_played_has_the_times_things_went_out(tmp_path):
    # What the live daemon stamped: each frame at its send time, each line at its write.
    src = find_trip(slice_trip(PILOT, tmp_path / "slice", 3.0))
    frames = radar_frames(src.radar)
    rng = np.random.default_rng(1)
    times = frames.t + 1000.0 + np.cumsum(rng.uniform(0.0, 1e-4, len(frames)))
    times[5] = np.nan  # a frame the player could not send is not in it
    schedule = gps_schedule(src.gps, float(frames.t[0]))
    written = [(1000.0 + float(frames.t[0]) + off + 0.05, text) for off, text in schedule[:-1]]
    out = write_as_played(src, frames, times, written, tmp_path / "played")
    got = radar_frames(out.radar)
    keep = np.isfinite(times)
    assert len(got) == len(frames) - 1
    np.testing.assert_allclose(got.t, times[keep], atol=1e-6)
    assert np.array_equal(got.can_id, frames.can_id[keep])
    assert np.array_equal(got.data, frames.data[keep])
    assert list(got.channel_names()) == list(frames.channel_names()[keep])
    again = gps_schedule(out.gps, 1000.0 + float(frames.t[0]))
    assert [text for _, text in again] == [text for _, text in schedule[:-1]]
    want = [off + 0.05 for off, _ in schedule[:-1]]
    np.testing.assert_allclose([t for t, _ in again], want, atol=2e-6)
    assert out.vehicle.read_bytes() == src.vehicle.read_bytes()


def view(*states: bool) -> StallView:
    return StallView(list(states), [0.9 if x else 0.1 for x in states])


def test_comparison_per_stall_last_and_majority():
    def msg(t, stalls):
        return {
            "seq": 1,
            "segment": {"t_start": t},
            "stalls": [{"id": k, "occupied": v, "p_occupied": 0.5} for k, v in stalls],
        }

    v = stall_views([msg(10, [("A", True), ("B", False)]), msg(0, [("A", False), ("A", True)])])
    assert v["A"].states == [False, True, True] and v["A"].last and v["A"].majority == "occ"
    a = {"A": view(True, True), "B": view(False), "C": view(True, False)}
    assert differing_stalls(a, dict(a)) == set()
    b = {"A": view(True, False, True), "B": view(False), "D": view(True)}
    # C only offline, D only live; A: same last, same majority.
    assert differing_stalls(a, b) == {"C", "D"}
    assert view(True, False).majority == "tie"


@pytest.mark.skipif(
    hasattr(socket, "AF_CAN") and os.path.isdir("/sys/module/can"),
    reason="this kernel has CAN: the harness would really bring vcan up",
)
def test_no_can_in_the_kernel_points_at_the_vm():
    with pytest.raises(HarnessEnvError, match="run_vm_tests.sh"):
        bring_up_vcan("vcan0")


def test_a_pilot_slice_through_the_live_daemon_matches_the_replay(tmp_path):
    # Through the command line, as a person without CAN in the kernel runs it: with
    # --interface udp_multicast and no --channel the harness takes a private group and port.
    out = tmp_path / "report.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "agent",
            "harness",
            str(PILOT),
            "--first",
            "14",
            "--interface",
            "udp_multicast",
            "--work",
            str(tmp_path / "work"),
            "--quiet",
            "--json",
            str(out),
            "--timeout",
            "300",
        ],
        capture_output=True,
        text=True,
        timeout=400,
        cwd=REPO,
        env={k: v for k, v in os.environ.items() if k != "CAN_CONFIG"},
    )  # fmt: skip  (the car drives off at ~3 s)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    d = json.loads(out.read_text())
    assert d["daemon_exit"] == 0
    assert d["frames_received"] == d["frames_expected"] > 2000
    assert d["messages_live"] == d["messages_offline"] >= 1
    # Compared with the replay of what was played, every line was read and the two runs'
    # clocks agree to the daemon's read latency.
    assert d["gps_lines_read"] == d["gps_lines_written"] > 300
    assert abs(d["timing"]["clock_shift_s"]) < 0.02
    assert set(d["differ"]) <= set(d["allowed"]) and len(d["stalls"]) >= 3
    assert "result: PASS" in r.stdout and "P-00" in r.stdout


def test_load_generator_makes_real_object_lists_and_a_drive():
    """The --load stream is object-list cycles the decoder really decodes, and its NMEA
    drive places the parked cars where they are: the benchmark exercises the whole path."""
    from agent.car.can_frames import FrameBatch
    from agent.car.driver import Driver
    from agent.car.pipeline import Pipeline
    from agent.lab.harness.load_gen import LoadDrive, load_frames
    from agent.model.vehicle import load_vehicle

    vehicle = load_vehicle(PILOT / "vehicle.toml")
    pipe = Pipeline(vehicle)
    driver = Driver(pipe.front)
    drive = LoadDrive()
    seconds, fps = 12.0, 4000.0
    t_rel, ids, payloads = load_frames(pipe.front.profile, vehicle, drive, seconds, fps)
    assert abs(len(t_rel) / seconds - fps) < 0.1 * fps
    assert set(np.unique(ids)) <= set(pipe.front.profile.can_ids())
    t0 = 1700000000.0
    dlc = np.array([len(p) for p in payloads], np.uint8)
    data = np.zeros((len(payloads), 8), np.uint8)
    for i, p in enumerate(payloads):
        data[i, : len(p)] = np.frombuffer(p, np.uint8)
    frames = FrameBatch(t0 + t_rel, ids, dlc, data)
    msgs = []
    for sec in range(int(seconds) + 1):  # a second of fixes (and one ahead), then its frames
        lines = []
        for k in range(sec * 10, sec * 10 + 10):
            for x in drive.fix_lines(k * 0.1 + 1.0, t0 + k * 0.1 + 1.0):
                lines.append(f"({t0 + k * 0.1 + 1.03:.6f}) {x}")
        if sec == 0:
            lines = [
                f"({t0 + k * 0.1 + 0.03:.6f}) {x}"
                for k in range(10)
                for x in drive.fix_lines(k * 0.1, t0 + k * 0.1)
            ] + lines
        msgs += pipe.process(driver.nmea(lines))
        sel = (frames.t >= t0 + sec) & (frames.t < t0 + sec + 1)
        msgs += pipe.process(driver.frames(frames.take(sel)))
    msgs += pipe.process(driver.close())
    st = pipe.front.stats
    assert st.detections > 0.9 * (len(t_rel) - len(t_rel) / 94) / 3  # ~1 status : 3 per object
    assert st.projected > 0.9 * st.detections
    assert len(msgs) == 1 and msgs[0]["segment"]["points"] > 10000
    # The real (high ProbOfExist) objects sit on the parked cars: clusters are found.
    assert len(msgs[0]["clusters"]) >= 5


def test_the_load_run_refuses_an_interface_it_cannot_measure():
    r = subprocess.run(
        [sys.executable, "-m", "agent", "harness", "--load", "--interface", "udp_multicast"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "SocketCAN only" in r.stderr and "Traceback" not in r.stderr
