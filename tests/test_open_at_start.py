"""`parkagent record` and `parkagent run` with a CAN interface or GPS device that cannot be
opened: exit status 2 at once, naming it, and nothing written, unless --wait asks them to
retry; `record --duration` ends the recording whether or not the bus ever opened.

"nocan0" over socketcan cannot be opened on any machine: where the kernel has no CAN the
socket fails (EAFNOSUPPORT), where it has, the interface does not exist (ENODEV)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from agent.lab.harness.daemon import DaemonProcess
from agent.lab.harness.gps import PtyGps
from agent.lab.harness.vcan import private_udp_multicast

REPO = Path(__file__).resolve().parents[1]
PILOT = REPO / "replay_logs" / "pilot"


def _cli(*args: str, cwd: Path, timeout: float = 120.0, env=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agent", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def test_record_without_the_bus_exits_2_and_writes_nothing(tmp_path):
    r = _cli("record", "--out", "rec", "--channel", "nocan0", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "parkagent: nocan0: cannot open" in r.stderr and "--wait" in r.stderr
    assert "ready" not in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "rec").exists()


def test_record_duration_ends_a_wait_for_a_bus_that_never_opens(tmp_path):
    t0 = time.monotonic()
    r = _cli(
        "record", "--out", "rec", "--channel", "nocan0", "--duration", "2", "--wait", cwd=tmp_path
    )
    took = time.monotonic() - t0
    # generous for a loaded machine's imports; before the fix it never ended at all
    assert took < 100, took
    assert r.returncode == 1, r.stderr
    assert "nocan0 never opened within the 2 s" in r.stderr
    assert "parkagent: ready" not in r.stderr
    assert not (tmp_path / "rec").exists()  # no empty trip left behind


def test_record_with_a_missing_gps_device_exits_2_naming_it(tmp_path, monkeypatch):
    chan, can_config = private_udp_multicast()
    monkeypatch.setenv("CAN_CONFIG", can_config)
    dev = str(tmp_path / "no-such-tty")
    r = _cli(
        "record", "--out", "rec", "--channel", chan, "--interface", "udp_multicast",
        "--gps-device", dev, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert f"parkagent: {dev}: cannot open" in r.stderr
    assert not (tmp_path / "rec").exists()


def test_record_duration_is_honoured_once_recording(tmp_path, monkeypatch):
    chan, can_config = private_udp_multicast()
    monkeypatch.setenv("CAN_CONFIG", can_config)
    pty = PtyGps(tmp_path / "gps")
    try:
        t0 = time.monotonic()
        r = _cli(
            "record", "--out", "rec", "--channel", chan, "--interface", "udp_multicast",
            "--gps-device", str(pty.link), "--duration", "1", cwd=tmp_path,
        )  # fmt: skip
        assert time.monotonic() - t0 < 100
    finally:
        pty.close()
    assert r.returncode == 0, r.stderr
    assert "parkagent: ready" in r.stderr and "recorded 0 frames" in r.stderr


def test_run_without_the_bus_exits_2_before_ready(tmp_path):
    r = _cli(
        "run", "--vehicle", str(PILOT / "vehicle.toml"), "--channel", "nocan0", "--no-gps",
        "--state-dir", str(tmp_path / "state"), cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "parkagent: nocan0: cannot open" in r.stderr and "--wait" in r.stderr
    assert "parkagent: ready" not in r.stderr and "Traceback" not in r.stderr


def test_run_with_a_missing_gps_device_exits_2_naming_it(tmp_path, monkeypatch):
    chan, can_config = private_udp_multicast()
    monkeypatch.setenv("CAN_CONFIG", can_config)
    dev = str(tmp_path / "no-such-tty")
    r = _cli(
        "run", "--vehicle", str(PILOT / "vehicle.toml"), "--channel", chan,
        "--interface", "udp_multicast", "--gps-device", dev,
        "--state-dir", str(tmp_path / "state"), cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert f"parkagent: {dev}: cannot open" in r.stderr


def test_run_wait_keeps_retrying_and_stops_cleanly(tmp_path):
    stats = tmp_path / "stats.json"
    argv = [sys.executable, "-m", "agent", "run", "--vehicle", str(PILOT / "vehicle.toml"),
            "--channel", "nocan0", "--no-gps", "--wait", "--state-dir", str(tmp_path / "state"),
            "--stats-json", str(stats), "--status-interval", "0.5"]  # fmt: skip
    d = DaemonProcess(argv, echo=False).start()
    try:
        assert d.wait_ready(120), d.tail()
        assert d.wait_for_line("waiting for nocan0", 5), d.tail()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            s = d.stats() or {}
            if s.get("readers") and s["readers"][0]["counts"].get("open_failed", 0) >= 2:
                break
            time.sleep(0.2)
        else:
            raise AssertionError(f"no retries counted: {d.stats()}")
        assert d.terminate(60) == 0, d.tail()
    finally:
        d.kill()
