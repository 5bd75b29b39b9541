"""The poison inputs of issue 16, as an attacker or a damaged disk would send them.

- The poison datagram: a known vehicle id (sent in clear in every message), an ``hmac`` of
  64 zeros and ``gaps`` nested 500 deep. It used to raise RecursionError while the HMAC
  was checked: ``parkagent fuse`` exited 1 and the batch it arrived in was rolled back;
  as a spool record it made every start of the service exit 1.
- The poison spool record: the 6-byte msgpack map whose key is a map (81 81 a1 61 01 02),
  which used to raise TypeError (unhashable dict) in the car's spool reader and the
  message reader: ``parkagent run`` and ``evaluate --messages`` exited 1 at start.

Real msgpack bytes on real sockets, the real processes where a process is what stopped.
"""

from __future__ import annotations

import json
import select
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
from fusion_msgs import make_msg

from agent.backend.service import FusionService, ServiceConfig
from agent.car.sinks.spool import SpoolSink, last_spooled_seq, read_spool, scan_spool
from agent.lab.harness.daemon import DaemonProcess, daemon_argv
from agent.lab.harness.vcan import private_udp_multicast
from agent.model.auth import add_key, sign
from agent.model.calibration import load_calibration
from agent.model.errors import SkipCounter
from agent.model.messages import iter_messages, read_messages

REPO = Path(__file__).resolve().parents[1]
PILOT = REPO / "replay_logs" / "pilot"
CALIBRATION = """\
schema = "parkagent.calibration/1"
[kinds.perpendicular]
occupied_observed = 120
occupied_judged_free = 5
free_observed = 60
free_judged_occupied = 3
turnover_per_h = 0.5
"""
POISON_RECORD = bytes.fromhex("8181a1610102")  # {{"a": 1}: 2}


def signed(keys: dict, vid: str, seq: int, t_end: float) -> bytes:
    return msgpack.packb(sign(make_msg(vid, seq, t_end), keys[vid]))


def poison_datagram(vid: str = "probe-01", depth: int = 500) -> bytes:
    gaps: list = []
    for _ in range(depth):
        gaps = [gaps]
    msg = make_msg(vid, 999, time.time() - 5.0)
    msg["gaps"] = gaps
    msg["hmac"] = "0" * 64
    data = msgpack.packb(msg, use_bin_type=True)
    assert msgpack.unpackb(data)["gaps"]  # real msgpack: any decoder takes it
    return data


@pytest.fixture
def env(tmp_path):
    keys = {vid: add_key(tmp_path / "keys.toml", vid) for vid in ("probe-01", "probe-02")}
    (tmp_path / "cal.toml").write_text(CALIBRATION)
    (tmp_path / "spool").mkdir()
    return tmp_path, keys


# ------------------------------------------------------------------ the fusion service


def _recv_all(sock: socket.socket, n: int, timeout_s: float = 20.0) -> list[bytes]:
    out = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        r, _, _ = select.select([sock], [], [], 0.5)
        if r:
            out.append(sock.recv(1 << 16))
    return out


def test_poison_datagram_in_a_batch_is_counted_and_the_batch_kept(env):
    """100 valid messages, the poison, 10 more: received on a real UDP socket and handed to
    the service's batch path as one batch, one transaction."""
    tmp, keys = env
    cfg = ServiceConfig(
        db=tmp / "fusion.sqlite",
        calibration=load_calibration(tmp / "cal.toml"),
        keys=keys,
        udp=["127.0.0.1:0"],
    )
    now = time.time()
    with FusionService(cfg, log=lambda text: None) as svc:
        src = svc.sources[0]
        host, port = src.address.rsplit(":", 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            sent = [signed(keys, "probe-01", seq, now - 200 + seq) for seq in range(1, 101)]
            sent.append(poison_datagram())
            sent += [signed(keys, "probe-02", seq, now - 50 + seq) for seq in range(101, 111)]
            for d in sent:
                tx.sendto(d, (host, int(port)))
            got = _recv_all(src.sock, len(sent))
        assert got == sent  # loopback: all of them, in order
        n = svc.ingest_batch([(src, d, False) for d in got])
        assert n == len(sent)
        st = svc.stats()
        assert st["accepted"] == 110 and st["malformed"] == 1, st
        assert st["reports_stored"] == 110
        assert st["storage_errors"] == 0
        assert any("deeper" in r for r in st["reasons"]), st["reasons"]


def _service(tmp: Path, *extra: str) -> subprocess.Popen:
    cmd = [
        sys.executable, "-m", "agent.cli.main", "fuse",
        "--db", str(tmp / "fusion.sqlite"), "--keys", str(tmp / "keys.toml"),
        "--calibration", str(tmp / "cal.toml"), *extra,
    ]  # fmt: skip
    pipe = subprocess.PIPE
    return subprocess.Popen(cmd, cwd=REPO, stdout=pipe, stderr=pipe, text=True)


def _ready(proc: subprocess.Popen) -> dict:
    r, _, _ = select.select([proc.stdout], [], [], 30.0)
    line = proc.stdout.readline() if r else ""
    if not line:
        proc.kill()
        raise AssertionError(f"the service did not start: {proc.stderr.read()}")
    return json.loads(line)


def _counters(db: Path) -> dict[str, int]:
    conn = sqlite3.connect(db)
    try:
        return dict(conn.execute("SELECT name, n FROM counters").fetchall())
    finally:
        conn.close()


def test_poison_datagram_does_not_stop_parkagent_fuse(env):
    tmp, keys = env
    proc = _service(tmp, "--udp", "127.0.0.1:0", "--http", "127.0.0.1:0")
    try:
        info = _ready(proc)
        host, port = info["udp"][0].rsplit(":", 1)
        now = time.time()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for seq in range(1, 51):
                m = sign(make_msg("probe-01", seq, now - 100 + seq), keys["probe-01"])
                tx.sendto(msgpack.packb(m), (host, int(port)))
            tx.sendto(poison_datagram(), (host, int(port)))
            for seq in range(51, 61):
                m = sign(make_msg("probe-01", seq, now - 100 + seq), keys["probe-01"])
                tx.sendto(msgpack.packb(m), (host, int(port)))
        deadline = time.monotonic() + 20
        st = {}
        while time.monotonic() < deadline:
            assert proc.poll() is None, proc.stderr.read()
            import urllib.request

            with urllib.request.urlopen(info["http"] + "stats", timeout=5) as r:
                st = json.loads(r.read())
            if st["accepted"] + st["malformed"] >= 61:
                break
            time.sleep(0.05)
        assert (st["accepted"], st["malformed"]) == (60, 1), st
        proc.terminate()
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()


def test_poison_spool_records_do_not_crash_loop_the_service(env):
    tmp, keys = env
    now = time.time()
    spool = tmp / "spool" / "probe-01"
    spool.mkdir()
    good1 = msgpack.packb(sign(make_msg("probe-01", 1, now - 60), keys["probe-01"]))
    good2 = msgpack.packb(sign(make_msg("probe-01", 2, now - 30), keys["probe-01"]))
    good3 = msgpack.packb(sign(make_msg("probe-01", 3, now - 20), keys["probe-01"]))
    (spool / "spool-000000000001.msgpack").write_bytes(
        good1 + poison_datagram() + good2 + POISON_RECORD + good3
    )
    for start in range(3):
        proc = _service(tmp, "--spool", str(tmp / "spool"), "--once")
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        c = _counters(tmp / "fusion.sqlite")
        assert c["accepted"] == 3, (start, c)
        assert c["malformed"] == 2, (start, c)  # counted once, not again at each start
    conn = sqlite3.connect(tmp / "fusion.sqlite")
    rows = conn.execute("SELECT source, reason, body FROM quarantine ORDER BY rowid").fetchall()
    conn.close()
    assert len(rows) == 2 and all(r[0] == "spool" for r in rows)
    assert b"\x91" * 499 in rows[0][2] and "deeper" in rows[0][1]  # the poison datagram
    assert rows[1][2] == POISON_RECORD


def test_a_spool_service_starts_with_poison_in_its_spool(env):
    """Not --once: the service's start reads the spool before READY (the crash loop)."""
    tmp, keys = env
    spool = tmp / "spool" / "probe-02"
    spool.mkdir()
    good = msgpack.packb(sign(make_msg("probe-02", 7, time.time() - 10), keys["probe-02"]))
    records = POISON_RECORD + good + poison_datagram("probe-02")
    (spool / "spool-000000000007.msgpack").write_bytes(records)
    for _ in range(2):
        proc = _service(tmp, "--spool", str(tmp / "spool"))
        try:
            info = _ready(proc)
            assert info["event"] == "ready"
            proc.terminate()
            assert proc.wait(20) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.stdout.close()
            proc.stderr.close()
    c = _counters(tmp / "fusion.sqlite")
    assert c["accepted"] == 1 and c["malformed"] == 2, c


# ------------------------------------------------------------------------- the car


CAR_STALLS = {"P-001": True, "P-002": False}  # stalls of the pilot trip's map


def _car_spool(directory: Path) -> Path:
    with SpoolSink(directory, fsync=False) as sink:
        sink.write(make_msg("probe-01", 1, 1_715_695_230.0, CAR_STALLS))
        path = sink.current_file
    with open(path, "ab") as f:
        f.write(POISON_RECORD)
        f.write(msgpack.packb(make_msg("probe-01", 2, 1_715_695_260.0, CAR_STALLS)))
    return path


def test_a_damaged_spool_record_is_skipped_and_counted(tmp_path):
    path = _car_spool(tmp_path / "spool")
    skips = SkipCounter()
    assert [m["seq"] for m in read_spool(tmp_path / "spool", skips)] == [1, 2]
    assert skips.counts["spool damaged record"] == 1
    assert skips.examples["spool damaged record"][0].startswith(f"{path}:")
    assert last_spooled_seq(tmp_path / "spool") == 2
    assert scan_spool(tmp_path / "spool").torn == []  # the records after it are whole


def test_the_message_reader_skips_a_damaged_record(tmp_path):
    path = _car_spool(tmp_path / "spool")
    skips = SkipCounter()
    assert [m["seq"] for m in read_messages(path, skips)] == [1, 2]
    assert skips.total() == 1
    with pytest.raises(Exception) as e:  # without a counter: our own error, naming the file
        list(iter_messages(path.read_bytes(), str(path)))
    assert type(e.value).__name__ == "InputError" and str(path) in str(e.value)


def test_evaluate_messages_skips_the_damaged_record(tmp_path, capsys):
    from agent.cli.main import main

    path = _car_spool(tmp_path / "spool")
    assert main(["evaluate", str(PILOT), "--messages", str(path)]) == 0
    captured = capsys.readouterr()
    assert "damaged record" in captured.err


def test_parkagent_run_starts_with_a_damaged_spool_record(tmp_path, monkeypatch):
    state = tmp_path / "state"
    _car_spool(state / "spool")
    cal = tmp_path / "cal.toml"
    cal.write_text(CALIBRATION)
    chan, can_config = private_udp_multicast()
    monkeypatch.setenv("CAN_CONFIG", can_config)
    argv = daemon_argv(
        chan, None, state, PILOT / "vehicle.toml", PILOT / "map.geojson",
        tmp_path / "stats.json", "udp_multicast", extra=["--calibration", str(cal)],
    )  # fmt: skip
    daemon = DaemonProcess(argv, echo=False).start()
    try:
        assert daemon.wait_ready(90), daemon.tail()
        assert daemon.wait_for_line("spool damaged record: 1", 5), daemon.tail()
        assert daemon.terminate(60) == 0, daemon.tail()
    finally:
        daemon.kill()
    assert daemon.stats()["skips"]["spool damaged record"] == 1
    own = json.loads((state / "own_map.geojson").read_text())  # rebuilt from both messages
    seen = {f["id"]: f["properties"]["observations"] for f in own["features"]}
    assert seen.get("P-001") == 2, seen


def test_a_message_whose_processing_fails_is_rolled_back_alone(tmp_path):
    """Whatever fails inside one message's processing (here: the fusion raising after it
    has half updated the beliefs) undoes that message alone: the batch's others are
    stored, the in-memory beliefs equal what the database holds."""
    from agent.backend.ingest import Ingestor
    from agent.backend.store import FusionStore
    from agent.model.belief import BeliefMap, Markov, Measurement, StallModel

    keys = {"probe-01": b"1" * 32}
    model = StallModel(Measurement(0.1, 0.2), Markov.from_turnover(0.5, 1.0))
    store = FusionStore(tmp_path / "f.sqlite")
    ing = Ingestor(store, keys, BeliefMap(lambda sid: model), max_future_s=None)
    real = ing.beliefs.fuse_message

    def flaky(msg):
        out = real(msg)
        if msg["seq"] == 5:
            raise RuntimeError("a bug of ours")
        return out

    ing.beliefs.fuse_message = flaky
    t0 = 1_715_695_200.0
    with store.transaction():
        verdicts = [
            ing.submit(
                msgpack.packb(sign(make_msg("probe-01", s, t0 + 60 * s), keys["probe-01"])), "unix"
            )
            for s in range(1, 11)
        ]
    assert [v.kind for v in verdicts].count("accepted") == 9
    assert verdicts[4].kind == "malformed" and "RuntimeError" in verdicts[4].reason
    assert store.report_count() == 9
    assert store.counters()["quarantined"] == 1
    fresh = BeliefMap(lambda sid: model)
    again = Ingestor(store, keys, fresh, max_future_s=None)
    again.restore()
    assert fresh.beliefs == ing.beliefs.beliefs
    assert fresh.beliefs["A-001"].observations == 9
    store.close()


# ------------------------------------------------------------------ kills with poison


def _get(info: dict, path: str) -> dict:
    import urllib.request

    with urllib.request.urlopen(info["http"] + path, timeout=5) as r:
        return json.loads(r.read())


def test_sigkill_mid_burst_with_poison_loses_nothing_acknowledged(env):
    """A burst of valid messages with poison datagrams among them (UDP and Unix) and
    poison records in the spool; SIGKILL while it is still arriving; a restart. Every
    report counted before the kill is stored, the database is intact, the poison is
    counted once and quarantined, and the restarted service takes more poison and lives."""
    tmp, keys = env
    spool = tmp / "spool" / "probe-02"
    spool.mkdir()
    now = time.time()
    records = b"".join(
        signed(keys, "probe-02", seq, now - 500 + seq) + (POISON_RECORD if seq % 4 == 0 else b"")
        for seq in range(1, 21)
    )
    (spool / "spool-000000000001.msgpack").write_bytes(records + poison_datagram("probe-02"))
    unix = tmp / "fuse.sock"
    args = ("--udp", "127.0.0.1:0", "--unix", str(unix), "--spool", str(tmp / "spool"))
    args += ("--spool-interval", "0.1", "--http", "127.0.0.1:0")
    proc = _service(tmp, *args)
    sent = []
    try:
        info = _ready(proc)
        host, port = info["udp"][0].rsplit(":", 1)
        with (
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp,
            socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as ux,
        ):
            for seq in range(1, 401):
                data = signed(keys, "probe-01", seq, now - 450 + seq)
                sent.append(data)
                if seq % 2:
                    udp.sendto(data, (host, int(port)))
                else:
                    ux.sendto(data, str(unix))  # blocks while the queue is full: none lost
                if seq % 50 == 25:
                    udp.sendto(poison_datagram(), (host, int(port)))
                elif seq % 50 == 0:
                    ux.sendto(poison_datagram(), str(unix))
                if seq == 300:
                    mid = _get(info, "stats")  # what it has acknowledged, mid-burst
        proc.kill()  # SIGKILL: the burst's tail may still be queued, unread
        proc.wait(20)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    conn = sqlite3.connect(tmp / "fusion.sqlite")
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    stored = {(v, s) for v, s in conn.execute("SELECT vehicle_id, seq FROM reports")}
    conn.close()
    assert len(stored) >= mid["reports_stored"] == mid["accepted"] > 0  # counted iff stored
    assert mid["malformed"] >= 1
    proc = _service(tmp, *args)
    try:
        info = _ready(proc)
        after = _get(info, "stats")
        assert after["accepted"] == after["reports_stored"] >= mid["accepted"]
        assert after["accepted"] == len(stored)
        spool_poison = after["reasons"].get("malformed: not msgpack", 0)
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as ux:
            ux.sendto(poison_datagram(), str(unix))
            ux.sendto(POISON_RECORD, str(unix))
            ux.sendto(signed(keys, "probe-01", 1000, now - 5), str(unix))
        st = after
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and st["accepted"] < after["accepted"] + 1:
            st = _get(info, "stats")
            time.sleep(0.05)
        assert st["accepted"] == after["accepted"] + 1
        assert st["malformed"] == after["malformed"] + 2
        assert proc.poll() is None
        # The spool was not read again: its poison counted once, before or after the kill.
        assert st["reasons"].get("malformed: not msgpack", 0) == spool_poison + 1
        proc.terminate()
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    conn = sqlite3.connect(tmp / "fusion.sqlite")
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    spool_rows = conn.execute("SELECT COUNT(*) FROM quarantine WHERE source = 'spool'").fetchone()
    conn.close()
    assert spool_rows[0] == 6  # five map-keyed records and the deep one, once each
