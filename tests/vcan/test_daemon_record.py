"""`parkagent record` on real SocketCAN: the first 10 s of the pilot trip played with
canplayer onto vcan0 and its NMEA through a pty are recorded (candump -L, NMEA with the
host-time prefix) into a trip directory that `parkagent replay` reads back, frame for frame.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent.car.io.nmealog import read_nmea_log
from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.lab.harness.daemon import DaemonProcess
from agent.lab.harness.files import gps_schedule, radar_frames, slice_trip
from agent.lab.harness.gps import GpsPlayer, PtyGps
from agent.lab.harness.players import FrameObserver
from agent.model.errors import SkipCounter

pytestmark = pytest.mark.vcan
PILOT = Path(__file__).resolve().parents[2] / "replay_logs" / "pilot"


def test_record_on_vcan_then_replay(vcan, can_utils, tmp_path):
    trip = slice_trip(PILOT, tmp_path / "trip", 10.0)
    frames = radar_frames(trip / "radar.log")
    schedule = gps_schedule(trip / "gps.nmea", float(frames.t[0]))
    pty = PtyGps(tmp_path / "gps")
    out = tmp_path / "rec"
    argv = [sys.executable, "-m", "agent", "record", "--out", str(out), "--channel", vcan,
            "--gps-device", str(pty.link), "--baud", "4800",
            "--vehicle", str(trip / "vehicle.toml")]  # fmt: skip
    rec = DaemonProcess(argv, echo=True).start()
    observer = None
    try:
        assert rec.wait_ready(300), rec.tail()
        observer = FrameObserver(vcan)
        observer.start()
        gps = GpsPlayer(pty, schedule, observer.wait_t0)
        gps.start()
        r = subprocess.run(
            [can_utils["canplayer"], "-I", str(trip / "radar.log"), f"{vcan}=can0"],
            capture_output=True,
            text=True,
        )
        assert r.returncode == 0, r.stderr
        gps.join(30)
        assert gps.failed == 0
        assert rec.terminate(120) == 0, rec.tail()
    finally:
        if observer is not None:
            observer.stop()
        rec.kill()
        pty.close()
    assert rec.wait_for_line(f"recorded {len(frames)} frames and {len(schedule)} NMEA lines", 1)
    got = radar_frames(out / "radar.log")
    assert np.array_equal(got.can_id, frames.can_id)
    assert np.array_equal(got.data, frames.data) and np.array_equal(got.dlc, frames.dlc)
    # Kernel receive times: the recorded pace, shifted to when canplayer ran.
    lag = (got.t - got.t[0]) - (frames.t - frames.t[0])
    assert np.abs(lag).max() < 0.5
    assert (out / "radar.log").read_text().split()[1] == vcan
    nmea = (out / "gps.nmea").read_text().splitlines()
    assert [x[x.index(") ") + 2 :] for x in nmea] == [text for _, text in schedule]
    res = replay_trip(find_trip(out))
    assert res.frames == len(frames)
    assert res.fixes == len(read_nmea_log(trip / "gps.nmea", SkipCounter()))
