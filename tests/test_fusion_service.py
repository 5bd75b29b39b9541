"""`parkagent fuse` as a process: real UDP and Unix sockets on loopback, spool files, HTTP,
SQLite; a SIGKILL and a restart keep every accepted report."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import msgpack
import pytest
from fusion_msgs import make_msg

from agent.car.sinks.datagram import open_datagram_sink
from agent.car.sinks.spool import SpoolSink
from agent.model.auth import add_key, sign
from agent.model.errors import SkipCounter
from agent.model.stallmap import load_stall_map

REPO = Path(__file__).resolve().parents[1]
MAP = REPO / "replay_logs" / "lot" / "map.geojson"
CALIBRATION = """\
schema = "parkagent.calibration/1"
[kinds.perpendicular]
occupied_observed = 120
occupied_judged_free = 5
free_observed = 60
free_judged_occupied = 3
turnover_per_h = 0.5
"""


@pytest.fixture(scope="module")
def stall_ids() -> list[str]:
    return load_stall_map(MAP, SkipCounter()).ids


@pytest.fixture
def env(tmp_path):
    keys = {vid: add_key(tmp_path / "keys.toml", vid) for vid in ("probe-01", "probe-02")}
    (tmp_path / "cal.toml").write_text(CALIBRATION)
    (tmp_path / "spool").mkdir()
    return tmp_path, keys


class Service:
    def __init__(self, tmp: Path):
        self.tmp = tmp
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
            "--map",
            str(MAP),
            "--udp",
            "127.0.0.1:0",
            "--unix",
            str(tmp / "fuse.sock"),
            "--spool",
            str(tmp / "spool"),
            "--spool-interval",
            "0.1",
            "--http",
            "127.0.0.1:0",
            "--geojson",
            str(tmp / "map.geojson"),
            "--geojson-interval",
            "0.2",
        ]
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        ready, _, _ = select.select([self.proc.stdout], [], [], 20.0)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            self.proc.kill()
            raise AssertionError(f"the service did not start: {self.proc.stderr.read()}")
        self.info = json.loads(line)
        assert self.info["event"] == "ready"

    def get(self, path: str):
        with urllib.request.urlopen(self.info["http"] + path.lstrip("/"), timeout=5) as r:
            return json.loads(r.read())

    def wait_for(self, pred, timeout: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            st = self.get("/stats")
            if pred(st) or time.monotonic() > deadline:
                return st
            time.sleep(0.05)

    def stop(self, sig=signal.SIGTERM) -> int:
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(10)
        finally:
            self.proc.stdout.close()
            self.proc.stderr.close()


def test_rejects_are_counted_and_the_map_is_served(env, stall_ids):
    tmp, keys = env
    now = time.time()
    a, b, c = stall_ids[:3]
    svc = Service(tmp)
    try:
        good1 = sign(make_msg("probe-01", 1, now - 60, {a: True, b: False}), keys["probe-01"])
        good2 = sign(make_msg("probe-02", 1, now - 30, {a: True, c: True}), keys["probe-02"])
        forged = dict(good1, seq=2)  # the signature no longer matches
        with (
            open_datagram_sink(f"udp://{svc.info['udp'][0]}") as udp,
            open_datagram_sink(f"unix://{svc.info['unix'][0]}") as unix,
        ):
            udp.write(good1)
            unix.write(good2)
            udp.write(forged)
            udp.send_bytes(b"\xc1\xc1 not a message")
            unix.write(good1)  # the same report again: a replay
        with SpoolSink(tmp / "spool" / "probe-01", fsync=False) as spool:
            spool.write(sign(make_msg("probe-01", 3, now - 20, {b: True}), keys["probe-01"]))
        st = svc.wait_for(
            lambda s: (
                s["accepted"] >= 3
                and s["replayed"] >= 1
                and s["forged"] >= 1
                and s["malformed"] >= 1
            )
        )
        assert (st["accepted"], st["forged"], st["replayed"], st["malformed"]) == (3, 1, 1, 1)
        assert st["reasons"]["forged: bad hmac"] == 1
        assert st["reasons"]["malformed: not msgpack"] == 1
        assert st["reports_stored"] == 3
        doc = svc.get("/map.geojson")
        assert doc["type"] == "FeatureCollection" and len(doc["features"]) == len(stall_ids)
        props = {f["id"]: f["properties"] for f in doc["features"]}
        assert props[a]["observations"] == 2 and props[a]["occupied"] is True
        assert props[a]["last_seen"] == pytest.approx(now - 30, abs=1e-3)
        assert props[a]["p_occupied"] > 0.9 and props[a]["last_vehicle"] == "probe-02"
        assert props[b]["observations"] == 2  # free by UDP, then occupied from the spool
        unseen = props[stall_ids[-1]]
        assert unseen["last_seen"] is None and unseen["p_occupied"] == unseen["prior"]
        feat = next(f for f in doc["features"] if f["id"] == a)
        assert feat["geometry"]["type"] == "Polygon"
        # The file is the same map.
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            fdoc = json.loads((tmp / "map.geojson").read_text())
            if {f["id"]: f["properties"]["observations"] for f in fdoc["features"]}[b] == 2:
                break
            time.sleep(0.05)
        assert {f["id"]: f["properties"]["observations"] for f in fdoc["features"]}[b] == 2
        with pytest.raises(urllib.error.HTTPError) as e:
            svc.get("/nope")
        assert e.value.code == 404
    finally:
        assert svc.stop() == 0
    assert not (tmp / "fuse.sock").exists()


def test_sigkill_and_restart_keep_every_accepted_report(env, stall_ids):
    tmp, keys = env
    now = time.time()
    svc = Service(tmp)
    sent = []
    with open_datagram_sink(f"udp://{svc.info['udp'][0]}") as udp:
        for seq in range(1, 201):
            vid = ("probe-01", "probe-02")[seq % 2]
            stalls = {stall_ids[(seq + k) % len(stall_ids)]: (seq + k) % 3 != 0 for k in range(4)}
            msg = sign(make_msg(vid, seq, now - 300 + seq, stalls), keys[vid])
            sent.append(msg)
            udp.write(msg)
            if seq % 50 == 0:
                time.sleep(0.05)  # let it drain: the point is the kill, not UDP loss
        with SpoolSink(tmp / "spool" / "probe-01", fsync=False) as spool:
            for seq in range(1001, 1011):
                spool.write(
                    sign(
                        make_msg("probe-01", seq, now - 10, {stall_ids[0]: True}), keys["probe-01"]
                    )
                )
        st = svc.wait_for(lambda s: s["accepted"] >= 210)
        # Replays still arriving while it is killed: whatever it had accepted must survive.
        for msg in sent[:50]:
            udp.write(msg)
        mid = svc.get("/stats")
        before = svc.get("/map.geojson")
        svc.stop(signal.SIGKILL)
    assert st["accepted"] == 210 and mid["accepted"] >= 210
    svc = Service(tmp)
    try:
        after = svc.get("/stats")
        assert after["reports_stored"] >= mid["reports_stored"] >= 210
        assert after["accepted"] >= mid["accepted"]
        assert after["accepted"] == after["reports_stored"]  # counted iff stored
        # The spool is not read again after the restart (no spurious replays from it).
        time.sleep(0.3)
        assert svc.get("/stats")["replayed"] == after["replayed"]
        # The beliefs are the ones it had (the map's time moved on: compare at last seen).
        props0 = {f["id"]: f["properties"] for f in before["features"]}
        props1 = {f["id"]: f["properties"] for f in svc.get("/map.geojson")["features"]}
        for sid, p in props0.items():
            assert props1[sid]["last_seen"] == p["last_seen"]
            assert props1[sid]["p_at_last_seen"] == p["p_at_last_seen"]
            assert props1[sid]["observations"] >= p["observations"]
        # A replay of a report accepted before the crash is still a replay.
        n = after["replayed"]
        with open_datagram_sink(f"unix://{svc.info['unix'][0]}") as unix:
            unix.write(sent[-1])
        assert svc.wait_for(lambda s: s["replayed"] > n)["replayed"] == n + 1
    finally:
        assert svc.stop() == 0
    # And the database itself holds every report the service had counted.
    import sqlite3

    conn = sqlite3.connect(tmp / "fusion.sqlite")
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    rows = conn.execute("SELECT vehicle_id, seq, body FROM reports").fetchall()
    conn.close()
    stored = {(v, s): body for v, s, body in rows}
    for msg in sent:
        body = stored[(msg["vehicle_id"], msg["seq"])]
        assert msgpack.unpackb(body, raw=False) == msg  # the bytes as received
    assert len(stored) >= 210


def test_usage_errors_exit_2(env, capsys):
    from agent.cli.main import main

    tmp, _ = env
    base = ["fuse", "--db", str(tmp / "f.sqlite"), "--keys", str(tmp / "keys.toml")]
    assert main([*base, "--udp", "127.0.0.1:0"]) == 2  # no calibration
    assert main([*base, "--calibration", str(tmp / "cal.toml")]) == 2  # no source
    assert main([*base, "--calibration", str(tmp / "cal.toml"), "--udp", "localhost:5"]) == 2
    assert main([*base, "--calibration", str(tmp / "cal.toml"), "--spool", "/nonexistent"]) == 2
    err = capsys.readouterr().err
    assert "--calibration FILE is required" in err and "nothing to receive" in err
    assert "numeric IP address" in err and "no such spool directory" in err
    assert not os.path.exists(tmp / "fuse.sock")


def test_once_imports_spool_files_and_writes_the_map(env, stall_ids, capsys):
    from agent.cli.main import main

    tmp, keys = env
    with SpoolSink(tmp / "spool" / "probe-02", fsync=False) as spool:
        for seq in (1, 2):
            spool.write(
                sign(
                    make_msg("probe-02", seq, time.time() - 100 + seq, {stall_ids[1]: seq == 2}),
                    keys["probe-02"],
                )
            )
        spool.write(make_msg("probe-02", 3, time.time(), {stall_ids[1]: True}))  # unsigned
    args = [
        "fuse",
        "--db",
        str(tmp / "f.sqlite"),
        "--keys",
        str(tmp / "keys.toml"),
        "--calibration",
        str(tmp / "cal.toml"),
        "--map",
        str(MAP),
        "--spool",
        str(tmp / "spool"),
        "--once",
        "--geojson",
        str(tmp / "m.geojson"),
        "--map-time",
        "latest",
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "2 accepted" in out and "1 forged" in out
    doc = json.loads((tmp / "m.geojson").read_text())
    props = {f["id"]: f["properties"] for f in doc["features"]}
    assert props[stall_ids[1]]["observations"] == 2 and props[stall_ids[1]]["age_s"] == 0.0
    assert main(args) == 0  # a second import reads nothing again
    assert "2 accepted" in capsys.readouterr().out
