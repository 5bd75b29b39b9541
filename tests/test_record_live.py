"""`parkagent record` as a process: the bus (python-can udp_multicast on the loopback-only
ff11:: scope; SocketCAN itself is in tests/vcan/test_daemon_record.py) and a GPS pty
recorded into a trip directory that the offline replay reads back, frame for frame."""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path

import numpy as np

from agent.car.io.nmealog import read_nmea_log
from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.lab.harness.daemon import DaemonProcess
from agent.lab.harness.files import gps_schedule, radar_frames, slice_trip
from agent.lab.harness.gps import GpsPlayer, PtyGps
from agent.lab.harness.players import PythonCanPlayer
from agent.lab.harness.vcan import private_udp_multicast
from agent.model.errors import SkipCounter

REPO = Path(__file__).resolve().parents[1]
PILOT = REPO / "replay_logs" / "pilot"
CANDUMP = re.compile(r"^\(\d+\.\d{6}\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]*)$")


def wait_recorded(out: Path, frames: int, lines: int, timeout_s: float) -> None:
    """Until radar.log and gps.nmea hold this many complete lines (the recorder flushes
    what it writes), or the time is up (the assertions below then say what is missing)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            got = [(out / n).read_bytes().count(b"\n") for n in ("radar.log", "gps.nmea")]
        except FileNotFoundError:
            got = [0, 0]
        if got[0] >= frames and got[1] >= lines:
            return
        time.sleep(0.1)


def test_record_then_replay_reads_it_back(tmp_path, monkeypatch):
    trip = slice_trip(PILOT, tmp_path / "trip", 8.0)
    frames = radar_frames(trip / "radar.log")
    schedule = gps_schedule(trip / "gps.nmea", float(frames.t[0]))
    chan, can_config = private_udp_multicast()
    monkeypatch.setenv("CAN_CONFIG", can_config)
    pty = PtyGps(tmp_path / "gps")
    out = tmp_path / "rec"
    argv = [sys.executable, "-m", "agent", "record", "--out", str(out), "--channel", chan,
            "--interface", "udp_multicast", "--gps-device", str(pty.link), "--baud", "38400",
            "--vehicle", str(trip / "vehicle.toml"),
            "--map", str(trip / "map.geojson")]  # fmt: skip
    rec = DaemonProcess(argv, echo=False).start()
    try:
        assert rec.wait_ready(60), rec.tail()
        player = PythonCanPlayer(frames, "udp_multicast", chan)
        gps = GpsPlayer(pty, schedule, player.wait_t0)
        gps.start()
        player.start()
        player.join(60)
        gps.join(30)
        assert player.errors == 0 and gps.failed == 0
        # Sent is not yet received: on a loaded machine the last datagrams and lines can
        # still be on their way to the recorder. Stop it once its files hold them all.
        wait_recorded(out, len(frames), len(schedule), timeout_s=30.0)
        assert rec.terminate(30) == 0, rec.tail()
    finally:
        rec.kill()
        pty.close()
    assert rec.wait_for_line(f"recorded {len(frames)} frames and {len(schedule)} NMEA lines", 1), (
        rec.tail()
    )
    assert (out / "vehicle.toml").read_bytes() == (trip / "vehicle.toml").read_bytes()

    # radar.log: candump -L that canplayer reads, every frame in order, times increasing.
    lines = (out / "radar.log").read_text().splitlines()
    assert len(lines) == len(frames)
    parsed = [CANDUMP.match(x) for x in lines]
    assert all(parsed), [x for x, m in zip(lines, parsed, strict=True) if not m][:3]
    assert {m.group(1) for m in parsed} == {chan}
    assert [int(m.group(2), 16) for m in parsed] == frames.can_id.tolist()
    want = [bytes(frames.data[i, : frames.dlc[i]]).hex().upper() for i in range(len(frames))]
    assert [m.group(3) for m in parsed] == want
    t = np.array([float(x[1 : x.index(")")]) for x in lines])
    assert np.all(np.diff(t) >= 0)
    # Recorded at the pace it was played: the span matches the slice's within scheduling.
    assert abs((t[-1] - t[0]) - (frames.t[-1] - frames.t[0])) < 1.0

    # gps.nmea: every sentence, with the host-time prefix, in order.
    nmea = (out / "gps.nmea").read_text().splitlines()
    assert [x[x.index(") ") + 2 :] for x in nmea] == [text for _, text in schedule]
    assert all(re.match(r"^\(\d+\.\d{6}\) \$", x) for x in nmea if "$" in x[:25])

    # The offline replay reads the recording as it reads a shipped trip.
    original = read_nmea_log(trip / "gps.nmea", SkipCounter())
    res = replay_trip(find_trip(out))
    assert res.frames == len(frames)
    assert res.fixes == len(original)
