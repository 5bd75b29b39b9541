"""The live GPS source from a gpsd server (TCP, JSON TPV reports), on its own thread.

gpsd has already validated and merged the sentences; its TPV reports become Fixes rows.
mode >= 2 is a fix; the host time of receipt is kept as t_host so the clock sync works the
same as with a serial receiver.
"""

from __future__ import annotations

import json
import queue
import socket
import time
from datetime import datetime

import numpy as np

from agent.car.gps.fixes import Fixes
from agent.car.interfaces.reconnecting import ReconnectingReader


def tpv_to_fixes(reports: list[dict], t_host: list[float]) -> Fixes:
    rows = []
    for r, th in zip(reports, t_host, strict=True):
        if r.get("class") != "TPV" or int(r.get("mode", 0)) < 2:
            continue
        lat, lon, ts = r.get("lat"), r.get("lon"), r.get("time")
        if lat is None or lon is None or ts is None or (lat == 0.0 and lon == 0.0):
            continue
        try:
            t_utc = datetime.fromisoformat(ts.replace("Z", "+00:00")).timestamp()
        except ValueError:
            continue
        rows.append(
            (t_utc, th, lat, lon, r.get("speed", np.nan), r.get("track", np.nan), np.nan, 1, np.nan)
        )
    if not rows:
        return Fixes.empty()
    a = np.array(rows, dtype=float)
    return Fixes(
        t_utc=a[:, 0],
        t_host=a[:, 1],
        lat_deg=a[:, 2],
        lon_deg=a[:, 3],
        speed_mps=a[:, 4],
        course_deg=a[:, 5],
        heading_deg=a[:, 6],
        quality=a[:, 7].astype(np.int8),
        hdop=a[:, 8],
    )


class GpsdReader(ReconnectingReader):
    def __init__(self, host: str, port: int, out: queue.Queue, reopen_s: float = 1.0):
        super().__init__(f"gpsd-{host}:{port}", reopen_s)
        self.host, self.port = host, port
        self.out = out

    def _open(self) -> socket.socket:
        sock = socket.create_connection((self.host, self.port), timeout=2.0)
        try:
            sock.sendall(b'?WATCH={"enable":true,"json":true};\n')
            sock.settimeout(0.2)
        except OSError:
            sock.close()
            raise
        return sock

    def _read(self, sock: socket.socket) -> None:
        buf = b""
        while not self._halt.is_set():
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                raise OSError("gpsd closed the connection")
            now = time.time()
            buf += chunk
            *lines, buf = buf.split(b"\n")
            reports = []
            for line in lines:
                try:
                    reports.append(json.loads(line))
                except (json.JSONDecodeError, UnicodeDecodeError):
                    self.counts["bad_json"] += 1
            fixes = tpv_to_fixes(reports, [now] * len(reports))
            if len(fixes):
                # Never block the socket: a consumer that stopped is counted, not waited for.
                try:
                    self.out.put_nowait(("fixes", fixes))
                    self.counts["fixes"] += len(fixes)
                except queue.Full:
                    self.counts["fixes_dropped_queue_full"] += len(fixes)

    def snapshot(self) -> dict:
        return {
            "kind": "gpsd",
            "server": f"{self.host}:{self.port}",
            "connected": self.connected.is_set(),
            "counts": dict(self.counts),
            "last_error": self.last_error,
        }
