"""`parkagent run` as a process on the host: the radar through python-can's udp_multicast
bus on the loopback-only scope ff11:: (the host kernel has no CAN; real SocketCAN is in
tests/vcan/), the GPS through a real pty, the durable spool, the systemd notify protocol.

One scenario on a 16 s slice of the shipped pilot trip, played at its recorded pace:
ready -> the GPS unplugged (GPS loss closes the open segment: message 1) -> plugged back
(a new pty behind the same path: the reader reopens it) -> error frames -> SIGTERM in the
middle of the second segment (its message is in the spool, exit 0). Then a restart with
the seq state file gone: the seq floor from the spool keeps seq from repeating.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
from pathlib import Path

import can
import pytest

from agent.car.interfaces.socketcan import CAN_ERR_BUSOFF, CAN_ERR_CRTL
from agent.car.io.nmealog import read_nmea_log
from agent.car.sinks.spool import read_spool
from agent.lab.harness.daemon import DaemonProcess, daemon_argv
from agent.lab.harness.files import gps_schedule, radar_frames, slice_trip
from agent.lab.harness.gps import GpsPlayer, PtyGps
from agent.lab.harness.players import PythonCanPlayer
from agent.lab.harness.vcan import private_udp_multicast
from agent.model.auth import add_key, verify
from agent.model.errors import SkipCounter
from agent.model.vehicle import load_vehicle

REPO = Path(__file__).resolve().parents[1]
PILOT = REPO / "replay_logs" / "pilot"


class NotifySocket:
    """What systemd's notify socket would receive, read as it comes (as PID 1 does: a
    full queue would make the daemon's sends wait)."""

    def __init__(self, path: Path):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.05)
        self.messages: list[str] = []
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._halt.is_set():
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except TimeoutError:
                continue

    def close(self) -> list[str]:
        self._halt.set()
        self._thread.join(5)
        self.sock.close()
        return self.messages


def wait_until(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_gps_loss_replug_error_frames_and_sigterm_mid_segment(tmp_path, monkeypatch):
    trip = slice_trip(PILOT, tmp_path / "trip", 16.0)
    frames = radar_frames(trip / "radar.log")
    schedule = gps_schedule(trip / "gps.nmea", float(frames.t[0]))
    chan, can_config = private_udp_multicast()
    monkeypatch.setenv("CAN_CONFIG", can_config)  # this process and the daemons
    pty = PtyGps(tmp_path / "gps")
    notify = NotifySocket(tmp_path / "notify")
    state = tmp_path / "state"
    env = dict(os.environ, NOTIFY_SOCKET=str(notify.path), WATCHDOG_USEC="1000000")
    env.pop("WATCHDOG_PID", None)
    keys = tmp_path / "keys.toml"  # the fusion service's key file, holding this car's key
    key = add_key(keys, load_vehicle(trip / "vehicle.toml").vehicle_id)
    add_key(keys, "another-car")
    cal = tmp_path / "cal.toml"  # measured error rates: the car keeps its own map too
    cal.write_text(
        'schema = "parkagent.calibration/1"\n[kinds.perpendicular]\ntype1 = 0.05\n'
        "type2 = 0.05\nturnover_per_h = 1.0\nprior_occupancy = 0.7\n"
    )
    argv = daemon_argv(
        chan, pty.link, state, trip / "vehicle.toml", trip / "map.geojson",
        tmp_path / "stats.json", "udp_multicast",
        extra=["--gps-loss", "1.0", "--key-file", str(keys), "--calibration", str(cal)],
    )  # fmt: skip
    daemon = DaemonProcess(argv, echo=False, env=env).start()
    player = gps = None
    try:
        assert daemon.wait_ready(90), daemon.tail()
        player = PythonCanPlayer(frames, "udp_multicast", chan)
        gps = GpsPlayer(pty, schedule, player.wait_t0)
        gps.start()
        player.start()
        player.first.wait(10)
        t0 = player.t0

        # The car drives off at ~3 s; at 7 s the receiver is unplugged for 2.5 s.
        time.sleep(max(0.0, t0 + 7.0 - time.time()))
        pty.unplug()
        t_unplug = time.time() - t0
        assert daemon.wait_for_line("GPS lost: closing the open segment", 6), daemon.tail()
        assert daemon.wait_for_line("message seq", 20), daemon.tail()
        time.sleep(max(0.0, t0 + 9.5 - time.time()))
        pty.replug()
        assert daemon.wait_for_line("GPS back", 8), daemon.tail()

        with can.Bus(interface="udp_multicast", channel=chan) as tx:
            tx.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))
            tx.send(can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, data=b"\x00\x01"))

        # SIGTERM at 14 s: the second segment (from ~10 s) is open.
        time.sleep(max(0.0, t0 + 14.0 - time.time()))
        t_term = time.time() - t0
        rc = daemon.terminate(60)
        assert rc == 0, daemon.tail()
    finally:
        for t in (player, gps):
            if t is not None:
                t.stop()
        daemon.kill()

    msgs = read_spool(state / "spool")
    assert [m["seq"] for m in msgs] == [1, 2], msgs
    # Signed under this car's key before the spool saw them: what the fusion service takes.
    assert all(verify(m, key) for m in msgs)
    assert not verify({**msgs[0], "seq": 99}, key)
    # ...and fused into the car's own map of its passes.
    own = json.loads((state / "own_map.geojson").read_text())
    seen = {f["id"]: f["properties"] for f in own["features"] if f["properties"]["observations"]}
    assert set(seen) == {s["id"] for m in msgs for s in m["stalls"]}
    last = {s["id"]: s["occupied"] for m in msgs for s in m["stalls"]}  # the newer one wins
    assert all(seen[sid]["p_at_last_seen"] >= 0.5 for sid, occ in last.items() if occ)
    # Message 1 ends at the last fix before the unplug; message 2 starts after the replug
    # and runs up to the last fix written before SIGTERM: nothing of it was lost. "Before"
    # by when each line was written, not when it was due: a loaded machine writes late.
    played = tmp_path / "played.nmea"
    played.write_text("".join(f"({t:.6f}) {text}\n" for t, text in gps.played))
    fixes = read_nmea_log(played, SkipCounter())
    rel_host = fixes.t_host - t0
    last_before_unplug = fixes.t_utc[rel_host < t_unplug].max()
    last_before_term = fixes.t_utc[rel_host < t_term - 0.2].max()
    assert abs(msgs[0]["segment"]["t_end"] - last_before_unplug) < 0.5
    assert msgs[1]["segment"]["t_start"] > last_before_unplug + 1.0
    assert msgs[1]["segment"]["t_end"] >= last_before_term - 0.3
    assert msgs[1]["segment"]["points"] > 100 and msgs[1]["stalls"]

    stats = daemon.stats()
    assert stats["state"] == "stopped" and stats["messages"] == 2
    assert stats["gps_lost"] == 1 and stats["gps_back"] == 1
    can_r, gps_r = stats["readers"]
    assert can_r["counts"]["error_frame_bus_off"] == 1
    assert can_r["counts"]["error_frame_rx_overflow"] == 1
    assert can_r["counts"]["frames"] == stats["frames"] > 1000
    assert gps_r["counts"]["reconnects"] >= 1 and gps_r["counts"]["opened"] == 2
    # Reported on exit, one line.
    faults = daemon.wait_for_line("parkagent: faults:", 1)
    assert "error_frame_bus_off 1" in faults and "error_frame_rx_overflow 1" in faults
    assert "gps_lost 1" in faults

    # systemd saw READY first, then STATUS and watchdog pings, and STOPPING at the end.
    got = notify.close()
    assert got[0].startswith("READY=1\nSTATUS=")
    assert sum(m == "WATCHDOG=1" for m in got) >= 4  # 0.5 s pings over ~14 s
    statuses = [m for m in got if m.startswith("STATUS=")]
    assert any("bus_off" in m and "rx_overflow" in m for m in statuses), statuses[-3:]
    assert "STOPPING=1" in got

    # Restart with the seq state lost: the floor from the spool keeps seq from repeating.
    for p in (state / "seq").glob("*.seq"):
        p.unlink()
    short = slice_trip(PILOT, tmp_path / "short", 7.0)
    frames = radar_frames(short / "radar.log")
    pty.replug()
    argv = daemon_argv(
        chan, pty.link, state, short / "vehicle.toml", short / "map.geojson",
        tmp_path / "stats2.json", "udp_multicast",
    )  # fmt: skip
    daemon = DaemonProcess(argv, echo=False).start()
    try:
        assert daemon.wait_ready(90), daemon.tail()
        player = PythonCanPlayer(frames, "udp_multicast", chan)
        gps = GpsPlayer(pty, gps_schedule(short / "gps.nmea", float(frames.t[0])), player.wait_t0)
        gps.start()
        player.start()
        player.join(30)
        gps.join(10)
        daemon.signal(signal.SIGUSR1)
        assert daemon.wait_for_line("parkagent: status:", 5), daemon.tail()
        assert daemon.terminate(60) == 0, daemon.tail()
    finally:
        daemon.kill()
        pty.close()
    spooled = read_spool(state / "spool")
    assert [m["seq"] for m in spooled] == [1, 2, 3], spooled
    assert "hmac" not in spooled[2]  # the restart had no key file: unsigned
