"""The fusion service under load: messages/s and latency to the map, over the Unix datagram
socket and MQTT (QoS 1), and UDP (where the kernel drops what its queue cannot hold: the
service counts it), against the transport alone in the same run.

``python -m agent.lab.bench.fusion_load`` starts ``parkagent fuse`` as a process (and, for
MQTT, a Mosquitto broker of its own), signs messages of ``--vehicles`` vehicles (each
``--stalls`` stall judgements out of a pool, as a lot's worth of cars reports them), and:

1. the baseline: the same messages sent to a receiver that only counts them (the
   transport's ceiling on this machine, now);
2. throughput: every message sent as fast as the transport takes it; messages/s is the
   count over the time from the first send until the last is committed (visible in the
   database the map is served from), and "lost" is sent minus accepted;
3. latency to the map: messages sent at a steady pace (half the measured throughput, or
   ``--rate``), each message's latency the time from its send until a read-only view of
   the database shows it committed (polled every 2 ms); p50, p95 and the maximum.

Figures, not a test: they depend on the machine and its load (see docs/reliability.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import shutil
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from agent.backend.ingest import DatagramSource
from agent.backend.mqtt import MqttSink
from agent.model.auth import sign, write_keys

CALIBRATION = """\
schema = "parkagent.calibration/1"
[kinds.perpendicular]
occupied_observed = 120
occupied_judged_free = 5
free_observed = 60
free_judged_occupied = 3
turnover_per_h = 0.5
"""
POLL_S = 0.002


@dataclass
class Run:
    transport: str
    sent: int
    accepted: int
    seconds: float
    latencies_s: np.ndarray | None = None
    counted_drops: int = 0  # of the lost: those the service counted as dropped (UDP)

    @property
    def rate(self) -> float:
        return self.sent / self.seconds if self.seconds > 0 else float("nan")


def make_messages(vehicles: int, per_vehicle: int, stalls: int, pool: int, seed: int = 1):
    """(keys, signed msgpack messages in send order): vehicle after vehicle, each one's seq
    counting up, every segment ended within the last hour."""
    rng = np.random.default_rng(seed)
    keys = {f"car-{v:04d}": rng.bytes(32) for v in range(vehicles)}
    ids = list(keys)
    n = vehicles * per_vehicle
    now = time.time()
    out = []
    for i in range(n):
        vid = ids[i % vehicles]
        seq = i // vehicles + 1
        t_end = now - 3600.0 + 3000.0 * i / n
        first = int(rng.integers(0, pool))
        msg = {
            "schema": "parkagent.occupancy/1",
            "vehicle_id": vid,
            "seq": seq,
            "segment": {
                "id": f"{vid}-{seq:06d}",
                "t_start": round(t_end - 40.0, 3),
                "t_end": round(t_end, 3),
                "points": 900,
                "heading_deg": 82.0,
            },
            "stalls": [
                {
                    "id": f"S-{(first + k) % pool:05d}",
                    "occupied": bool(rng.random() < 0.6),
                    "p_occupied": 0.9,
                }
                for k in range(stalls)
            ],
            "gaps": [],
            "clusters": [],
        }
        out.append(msgpack.packb(sign(msg, keys[vid]), use_bin_type=True))
    return keys, out


class Service:
    """``parkagent fuse`` as a process, on a fresh database."""

    def __init__(self, work: Path, keys: dict[str, bytes], source: list[str]):
        self.db = work / "fusion.sqlite"
        for p in work.glob("fusion.sqlite*"):
            p.unlink()
        write_keys(work / "keys.toml", keys)
        (work / "cal.toml").write_text(CALIBRATION)
        cmd = [
            sys.executable, "-m", "agent.cli.main", "fuse", "--db", str(self.db),
            "--keys", str(work / "keys.toml"), "--calibration", str(work / "cal.toml"),
            *source,
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=work
        )
        r, _, _ = select.select([self.proc.stdout], [], [], 60.0)
        line = self.proc.stdout.readline() if r else ""
        if not line:
            self.proc.kill()
            raise RuntimeError(f"the service did not start: {self.proc.stderr.read()[-2000:]}")
        self.info = json.loads(line)

    def accepted(self, conn: sqlite3.Connection) -> int:
        row = conn.execute("SELECT n FROM counters WHERE name = 'accepted'").fetchone()
        return int(row[0]) if row else 0

    def stats(self) -> dict:
        import urllib.request

        with urllib.request.urlopen(self.info["http"] + "stats", timeout=10) as r:
            return json.loads(r.read())

    def reader(self) -> sqlite3.Connection:
        return sqlite3.connect(self.db.resolve().as_uri() + "?mode=ro", uri=True)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.proc.stdout.close()
        self.proc.stderr.close()


class Watcher(threading.Thread):
    """Polls the committed count; ``seen[k]`` is when the k+1-th message became visible."""

    def __init__(self, svc: Service, n: int):
        super().__init__(daemon=True)
        self.svc, self.n = svc, n
        self.seen = np.full(n, np.nan)
        self.done = threading.Event()
        self.stop_at = time.monotonic() + 600.0

    def run(self) -> None:
        conn = self.svc.reader()
        have = 0
        try:
            while have < self.n and time.monotonic() < self.stop_at:
                try:
                    k = self.svc.accepted(conn)
                except sqlite3.Error:
                    k = have
                if k > have:
                    self.seen[have : min(k, self.n)] = time.monotonic()
                    have = k
                time.sleep(POLL_S)
        finally:
            conn.close()
            self.done.set()


# ------------------------------------------------------------------------ transports


class UnixSender:
    def __init__(self, path: str):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.connect(path)  # blocking: a full queue makes the sender wait, none lost

    def send(self, data: bytes) -> None:
        self.sock.send(data)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.sock.close()


class UdpSender:
    def __init__(self, addr: str):
        host, port = addr.rsplit(":", 1)
        self.addr = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)  # no back pressure: a full queue drops

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.sock.close()


class MqttSender:
    def __init__(self, url: str):
        self.sink = MqttSink(url, area="bench")

    def send(self, data: bytes) -> None:
        vid = msgpack.unpackb(data)["vehicle_id"]
        self.sink.send_bytes(data, vid)

    def flush(self) -> None:
        self.sink.flush(60.0)

    def close(self) -> None:
        self.sink.close()


class Broker:
    """A Mosquitto of the run's own. Its queue limits are raised: by default it keeps at
    most 1,000 messages for a subscriber that is behind and drops the rest, and lets 20
    be in flight (unacknowledged) at once; the service acknowledges after each commit."""

    def __init__(self, work: Path):
        exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
        if not Path(exe).exists():
            raise RuntimeError("mosquitto is not installed (apt-get install mosquitto)")
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        conf = work / "mosquitto.conf"
        conf.write_text(
            f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
            "max_queued_messages 0\nmax_inflight_messages 1000\n"
        )
        self.proc = subprocess.Popen(
            [exe, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.monotonic() + 10
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    self.stop()
                    raise RuntimeError("mosquitto did not start") from None
                time.sleep(0.05)
        self.url = f"mqtt://127.0.0.1:{self.port}"

    def stop(self) -> None:
        self.proc.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(10)


def baseline(transport: str, msgs: list[bytes], work: Path, broker: Broker | None) -> Run:
    """The transport alone: a receiver that counts what arrives."""
    n = len(msgs)
    got = threading.Event()
    count = [0]
    if transport in ("unix", "udp"):
        path = str(work / "count.sock")
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        rx = DatagramSource(transport, path if transport == "unix" else "127.0.0.1:0")

        def loop() -> None:
            while count[0] + rx.update_drops() < n:
                r, _, _ = select.select([rx.sock], [], [], 0.5)
                if r:
                    count[0] += len(rx.recv_batch(256))
            got.set()

        threading.Thread(target=loop, daemon=True).start()
        tx = UnixSender(path) if transport == "unix" else UdpSender(rx.address)
    else:
        import paho.mqtt.client as mqtt

        sub = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="bench-count")
        ready = threading.Event()

        def on_connect(c, u, f, rc, p):
            c.subscribe("parkagent/v1/occupancy/#", qos=1)

        def on_subscribe(c, u, mid, rcs, p):
            ready.set()

        def on_message(c, u, m):
            count[0] += 1
            if count[0] >= n:
                got.set()

        sub.on_connect, sub.on_subscribe, sub.on_message = on_connect, on_subscribe, on_message
        sub.connect("127.0.0.1", broker.port)
        sub.loop_start()
        ready.wait(10)
        tx = MqttSender(broker.url)
    t0 = time.monotonic()
    for d in msgs:
        tx.send(d)
    tx.flush()
    got.wait(600)
    dt = time.monotonic() - t0
    tx.close()
    if transport in ("unix", "udp"):
        rx.close()
    else:
        sub.loop_stop()
        sub.disconnect()
    return Run(f"{transport} alone", n, count[0], dt)


def fuse_run(
    transport: str,
    keys: dict,
    msgs: list[bytes],
    work: Path,
    broker: Broker | None,
    rate: float | None,
) -> Run:
    """The service fed ``msgs``: as fast as the transport takes them (rate None), or at
    ``rate`` messages/s with each message's latency to the map."""
    http = ["--http", "127.0.0.1:0"]
    if transport == "unix":
        sock = str(work / "fuse.sock")
        svc = Service(work, keys, ["--unix", sock, *http])
        tx = UnixSender(sock)
    elif transport == "udp":
        svc = Service(work, keys, ["--udp", "127.0.0.1:0", *http])
        tx = UdpSender(svc.info["udp"][0])
    else:
        svc = Service(work, keys, ["--mqtt", broker.url, "--mqtt-client-id", "bench-fuse", *http])
        tx = MqttSender(broker.url)
    try:
        watch = Watcher(svc, len(msgs))
        watch.start()
        sent_at = np.zeros(len(msgs))
        t0 = time.monotonic()
        for i, d in enumerate(msgs):
            if rate is not None:
                due = t0 + i / rate
                while (now := time.monotonic()) < due:
                    time.sleep(min(due - now, 0.001))
            sent_at[i] = time.monotonic()
            tx.send(d)
        tx.flush()
        # Every message accepted, or (UDP) the rest counted as dropped by the kernel.
        while not watch.done.wait(0.2):
            st = svc.stats()
            if st["accepted"] + sum(st["dropped"].values()) >= len(msgs):
                break
        tx.close()
        st = svc.stats()
        accepted, dropped = st["accepted"], sum(st["dropped"].values())
        end = float(np.nanmax(watch.seen)) if np.isfinite(watch.seen).any() else time.monotonic()
        lat = watch.seen - sent_at if rate is not None else None
        label = f"fuse over {transport}" + (f" at {rate:.0f}/s" if rate else "")
        return Run(label, len(msgs), accepted, end - t0, lat, dropped)
    finally:
        svc.stop()


def _row(r: Run, ref: Run | None) -> str:
    ratio = f"{r.rate / ref.rate:6.2f}x" if ref is not None and ref.rate > 0 else "      "
    lost = r.sent - r.accepted
    s = f"{r.transport:26} {r.sent:7d} {r.rate:9.0f} {ratio} {lost:5d} {r.counted_drops:7d}"
    if r.latencies_s is not None:
        lat = r.latencies_s[np.isfinite(r.latencies_s)] * 1000.0
        if lat.size:
            p50, p95 = np.percentile(lat, [50, 95])
            s += f"   {p50:7.1f} {p95:7.1f} {lat.max():7.1f}"
    return s


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agent.lab.bench.fusion_load", description=__doc__)
    p.add_argument("--vehicles", type=int, default=1000)
    p.add_argument("--per-vehicle", type=int, default=10, help="messages per vehicle")
    p.add_argument("--stalls", type=int, default=10, help="stall judgements per message")
    p.add_argument("--pool", type=int, default=2000, help="stalls in the city")
    p.add_argument("--transport", choices=("unix", "mqtt", "udp", "all"), default="all")
    p.add_argument("--rate", type=float, help="the pace of the latency run (default: half "
                   "the measured throughput)")  # fmt: skip
    p.add_argument("--quick", action="store_true", help="100 vehicles, 2 messages each")
    args = p.parse_args(argv)
    if args.quick:
        args.vehicles, args.per_vehicle = 100, 2
    transports = ["unix", "mqtt", "udp"] if args.transport == "all" else [args.transport]
    keys, msgs = make_messages(args.vehicles, args.per_vehicle, args.stalls, args.pool)
    print(
        f"fusion load: {len(msgs)} messages from {len(keys)} vehicles, {args.stalls} stalls "
        f"each ({len(msgs[0])} bytes), {os.cpu_count()} CPUs, load "
        f"{os.getloadavg()[0]:.1f}"
    )
    print(
        f"{'run':26} {'msgs':>7} {'msg/s':>9} {'ratio':>7} {'lost':>5} {'counted':>7}   "
        f"{'p50 ms':>7} {'p95 ms':>7} {'max ms':>7}"
    )
    worst = 0
    with tempfile.TemporaryDirectory(prefix="parkagent-load-") as tmp:
        work = Path(tmp)
        broker = Broker(work) if "mqtt" in transports else None
        try:
            for t in transports:
                base = baseline(t, msgs, work, broker)
                print(_row(base, None), flush=True)
                full = fuse_run(t, keys, msgs, work, broker, None)
                print(_row(full, base), flush=True)
                rate = args.rate or max(10.0, 0.5 * full.rate)
                paced = fuse_run(t, keys, msgs, work, broker, rate)
                print(_row(paced, base), flush=True)
                for r in (full, paced):
                    # Loss over the Unix socket or MQTT is a failure; over UDP, loss the
                    # service did not count is.
                    uncounted = r.sent - r.accepted - (r.counted_drops if t == "udp" else 0)
                    worst = max(worst, uncounted)
        finally:
            if broker is not None:
                broker.stop()
    print("lost: none uncounted" if worst == 0 else f"lost: up to {worst} uncounted in a run")
    return 0 if worst == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
