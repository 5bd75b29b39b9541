"""The gpsd source against a TPV stream served on loopback, and gpsd's TPV decoding of
the real corpus (the .chk reports are what gpsd itself produced)."""

import json
import queue
import socket
import threading

import numpy as np
import pytest

from agent.car.interfaces.gpsd import GpsdReader, tpv_to_fixes

TPV = {
    "class": "TPV",
    "mode": 3,
    "time": "2024-05-14T12:35:19.000Z",
    "lat": 42.2931,
    "lon": -83.7161,
    "speed": 2.5,
    "track": 91.0,
}


def test_tpv_rows():
    reports = [
        TPV,
        {**TPV, "mode": 1},  # no fix
        {**TPV, "lat": 0.0, "lon": 0.0},  # empty fields
        {"class": "SKY"},
        {k: v for k, v in TPV.items() if k != "time"},  # no time: cannot be placed
    ]
    f = tpv_to_fixes(reports, [1.0] * len(reports))
    assert len(f) == 1
    assert f.t_utc[0] == pytest.approx(1715690119.0)
    assert f.course_deg[0] == 91.0 and f.t_host[0] == 1.0


def test_corpus_tpv_reports_decode(data_dir):
    chk = data_dir / "gpsd-nmea" / "bu353s4.log.chk"
    reports = [json.loads(x) for x in chk.read_text().splitlines() if x.startswith("{")]
    tpv = [r for r in reports if r.get("class") == "TPV" and r.get("mode", 0) >= 2 and "time" in r]
    f = tpv_to_fixes(reports, [0.0] * len(reports))
    assert len(f) == len(tpv) > 10
    np.testing.assert_allclose(f.lat_deg, [r["lat"] for r in tpv])


def test_reader_gets_fixes_and_reconnects():
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    q: queue.Queue = queue.Queue()
    watch_requests = []

    def serve(n_clients: int) -> None:
        for _ in range(n_clients):
            conn, _ = srv.accept()
            watch_requests.append(conn.recv(1024))
            conn.sendall(b'{"class":"VERSION"}\n' + json.dumps(TPV).encode() + b"\n")
            conn.close()  # gpsd restarted: the reader must come back

    server = threading.Thread(target=serve, args=(2,), daemon=True)
    server.start()
    reader = GpsdReader("127.0.0.1", port, q, reopen_s=0.05)
    reader.start()
    try:
        got = [q.get(timeout=5), q.get(timeout=5)]
    finally:
        reader.stop()
        reader.join(5)
        srv.close()
    assert all(kind == "fixes" and len(f) == 1 for kind, f in got)
    assert watch_requests[0].startswith(b"?WATCH=")
    assert reader.counts["reconnects"] >= 1
