"""The live GPS source from a gpsd server (TCP, JSON TPV reports), on its own thread.

gpsd has already validated and merged the sentences; its TPV reports become Fixes rows.
mode >= 2 is a fix; the host time of receipt is kept as t_host so the clock sync works the
same as with a serial receiver.
"""

from __future__ import annotations

import json
import math
import queue
import socket
import time
from datetime import datetime

import numpy as np

from agent.car.gps.fixes import Fixes
from agent.car.interfaces.reconnecting import ReconnectingReader

# gpsd's longest reports (SKY with every satellite in view) are a few KB; a "line" longer
# than this is not gpsd talking, and is dropped instead of being buffered forever.
MAX_LINE_BYTES = 1 << 16


def _finite(v, lo: float = -math.inf, hi: float = math.inf) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) and lo <= f <= hi else None


def decode_reports(lines: list[bytes]) -> tuple[list[dict], int]:
    """gpsd's JSON lines -> (the reports that are JSON objects, how many lines were not)."""
    reports, bad = [], 0
    for line in lines:
        if not line.strip():
            continue
        try:
            r = json.loads(line) if len(line) <= MAX_LINE_BYTES else None
        except (ValueError, RecursionError):  # JSONDecodeError and UnicodeDecodeError too
            r = None
        if isinstance(r, dict):
            reports.append(r)
        else:
            bad += 1
    return reports, bad


def _tpv_row(r: dict, th: float) -> tuple | None:
    """A TPV report's Fixes row, or None when it is not a usable fix."""
    if r.get("class") != "TPV":
        return None
    mode = r.get("mode", 0)
    if isinstance(mode, bool) or not isinstance(mode, int) or mode < 2:
        return None
    lat, lon, ts = _finite(r.get("lat"), -90, 90), _finite(r.get("lon"), -180, 180), r.get("time")
    if lat is None or lon is None or not isinstance(ts, str) or (lat == 0.0 and lon == 0.0):
        return None
    try:
        t_utc = datetime.fromisoformat(ts.replace("Z", "+00:00")).timestamp()
    except (ValueError, OverflowError, OSError):
        return None
    speed, track = _finite(r.get("speed"), 0.0), _finite(r.get("track"), 0.0, 360.0)
    speed = np.nan if speed is None else speed
    track = np.nan if track is None else track
    return (t_utc, th, lat, lon, speed, track, np.nan, 1, np.nan)


def tpv_to_fixes(reports: list[dict], t_host: list[float]) -> Fixes:
    """The TPV reports with a fix (mode >= 2, a real position and time) as Fixes; anything
    else (other classes, missing or non-numeric fields) is left out."""
    rows = []
    for r, th in zip(reports, t_host, strict=True):
        row = _tpv_row(r, th) if isinstance(r, dict) else None
        if row is not None:
            rows.append(row)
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
            if len(buf) > MAX_LINE_BYTES:
                self.counts["bad_json"] += 1  # no newline in sight: not gpsd
                buf = b""
            reports, bad = decode_reports(lines)
            if bad:
                self.counts["bad_json"] += bad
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
