"""`parkagent fuse --mqtt` against a real broker (Debian's mosquitto on loopback): messages
published by vehicles are fused; rejects are counted; messages published while the service
is killed are delivered when it is back (persistent session, PUBACK after commit)."""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import fusion_msgs
import pytest

from agent.model.auth import add_key, sign

if os.environ.get("CI"):
    import paho.mqtt.client  # noqa: F401 - in CI a missing client is a failure, not a skip
else:
    pytest.importorskip("paho.mqtt.client")
MOSQUITTO = shutil.which("mosquitto") or (
    "/usr/sbin/mosquitto" if Path("/usr/sbin/mosquitto").exists() else None
)
if MOSQUITTO is None and os.environ.get("CI"):
    raise RuntimeError("mosquitto is not installed: tests/run.sh installs it (apt-get)")
pytestmark = pytest.mark.skipif(MOSQUITTO is None, reason="mosquitto is not installed")

REPO = Path(__file__).resolve().parents[1]
CALIBRATION = "[kinds.parallel]\ntype1 = 0.05\ntype2 = 0.05\nturnover_per_h = 1.0\n"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def broker(tmp_path):
    port = _free_port()
    conf = tmp_path / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    proc = subprocess.Popen(
        [MOSQUITTO, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 10
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            if time.monotonic() > deadline or proc.poll() is not None:
                proc.kill()
                pytest.fail(f"mosquitto did not start: {proc.stderr.read()}")
            time.sleep(0.05)
    yield f"mqtt://127.0.0.1:{port}"
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    proc.stderr.close()


def start_service(tmp: Path, url: str) -> tuple[subprocess.Popen, dict]:
    cmd = [
        sys.executable,
        "-m",
        "agent.cli.main",
        "fuse",
        "--db",
        str(tmp / "fusion.sqlite"),
        "--keys",
        str(tmp / "keys.toml"),
        "--calibration",
        str(tmp / "cal.toml"),
        "--mqtt",
        url,
        "--mqtt-client-id",
        "fuse-test",
        "--http",
        "127.0.0.1:0",
    ]
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    ready, _, _ = select.select([proc.stdout], [], [], 20.0)
    line = proc.stdout.readline() if ready else ""
    if not line:
        proc.kill()
        raise AssertionError(f"the service did not start: {proc.stderr.read()}")
    return proc, json.loads(line)


def stats(info) -> dict:
    with urllib.request.urlopen(info["http"] + "stats", timeout=5) as r:
        return json.loads(r.read())


def wait_for(info, pred, timeout=10.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        st = stats(info)
        if pred(st) or time.monotonic() > deadline:
            return st
        time.sleep(0.05)


def make_msg(vid: str, seq: int, t_end: float) -> dict:
    """One report a message, of a stall that changes with seq (fusion_msgs' message)."""
    return fusion_msgs.make_msg(vid, seq, t_end, stalls={f"S-{seq % 7 + 1:03d}": seq % 2 == 0})


def stop(proc, sig=signal.SIGTERM) -> int:
    proc.send_signal(sig)
    try:
        return proc.wait(10)
    finally:
        proc.stdout.close()
        proc.stderr.close()


def test_mqtt_ingest_rejects_and_crash_recovery(tmp_path, broker):
    from agent.backend.mqtt import MqttSink

    key = add_key(tmp_path / "keys.toml", "probe-07")
    (tmp_path / "cal.toml").write_text(CALIBRATION)
    now = time.time()
    proc, info = start_service(tmp_path, broker)
    assert info["mqtt"] == [broker[len("mqtt://") :] + "/parkagent/v1/occupancy/#"]
    with MqttSink(broker, area="nc-27") as sink:
        for seq in range(1, 21):
            sink.write(sign(make_msg("probe-07", seq, now - 100 + seq), key))
        sink.write(sign(make_msg("probe-07", 5, now - 95), key))  # a replay
        sink.write(dict(sign(make_msg("probe-07", 21, now), key), seq=22))  # forged
        sink.send_bytes(b"\xc1 not msgpack", "probe-07")
        sink.flush()
        st = wait_for(
            info, lambda s: s["accepted"] + s["replayed"] + s["forged"] + s["malformed"] >= 23
        )
        assert (st["accepted"], st["replayed"], st["forged"], st["malformed"]) == (20, 1, 1, 1)
        stop(proc, signal.SIGKILL)
        # Published while the service is down: the broker keeps them for its session.
        for seq in range(30, 40):
            sink.write(sign(make_msg("probe-07", seq, now - 50 + seq), key))
        sink.flush()
    proc, info = start_service(tmp_path, broker)
    try:
        st = wait_for(info, lambda s: s["accepted"] >= 30)
        assert st["accepted"] == 30 and st["reports_stored"] == 30
    finally:
        assert stop(proc) == 0


def test_poison_payloads_are_quarantined_acknowledged_and_not_redelivered(tmp_path, broker):
    """issue 16: a payload nested 500 deep (with a known vehicle id and an hmac of zeros)
    and one whose map key is a map used to raise in the service; unacknowledged, the
    broker would hand them back at every start. Now: counted, quarantined, acknowledged
    with their batch, and the valid messages around them are kept."""
    import sqlite3

    import msgpack

    from agent.backend.mqtt import MqttSink

    key = add_key(tmp_path / "keys.toml", "probe-07")
    (tmp_path / "cal.toml").write_text(CALIBRATION)
    now = time.time()
    deep: list = []
    for _ in range(500):
        deep = [deep]
    poison = dict(make_msg("probe-07", 99, now - 1), gaps=deep, hmac="0" * 64)
    proc, info = start_service(tmp_path, broker)
    try:
        with MqttSink(broker, area="nc-27") as sink:
            for seq in range(1, 11):
                sink.write(sign(make_msg("probe-07", seq, now - 100 + seq), key))
            sink.send_bytes(msgpack.packb(poison), "probe-07")
            sink.send_bytes(bytes.fromhex("8181a1610102"), "probe-07")
            for seq in range(11, 21):
                sink.write(sign(make_msg("probe-07", seq, now - 100 + seq), key))
            sink.flush()
            st = wait_for(info, lambda s: s["accepted"] + s["malformed"] >= 22)
        assert proc.poll() is None
        assert (st["accepted"], st["malformed"]) == (20, 2), st
    finally:
        assert stop(proc) == 0
    proc, info = start_service(tmp_path, broker)  # the same session: nothing redelivered
    try:
        # A redelivery would come before anything published after the reconnect.
        with MqttSink(broker, area="nc-27") as sink:
            sink.write(sign(make_msg("probe-07", 21, now - 50), key))
            sink.flush()
        st = wait_for(info, lambda s: s["accepted"] >= 21)
        assert (st["accepted"], st["malformed"]) == (21, 2), st
    finally:
        assert stop(proc) == 0
    conn = sqlite3.connect(tmp_path / "fusion.sqlite")
    rows = conn.execute("SELECT source, body FROM quarantine ORDER BY id").fetchall()
    conn.close()
    assert [r[0] for r in rows] == ["mqtt", "mqtt"]
    assert rows[1][1] == bytes.fromhex("8181a1610102")
