"""The fusion service's HTTP server on real sockets: 400 for bad parameters (never a 500),
/free ranked by beliefs computed by hand, the page's change cursor, and the limits on
what a client may cost (header size, a deadline for the request head, a thread per
client, a cap on connections)."""

from __future__ import annotations

import contextlib
import gzip
import json
import socket
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from fusion_by_hand import CALIBRATION, PRIOR, by_hand

from agent.errors import SkipCounter
from agent.fusion import http as fhttp
from agent.fusion.auth import sign
from agent.fusion.calibration import load_calibration
from agent.fusion.service import FusionService, ServiceConfig
from agent.io.stallmap import load_stall_map
from agent.sinks.spool import SpoolSink

REPO = Path(__file__).resolve().parents[1]
MAP = REPO / "replay_logs" / "lot" / "map.geojson"
T = 1_715_695_200.0  # the service's clock: fixed, so that beliefs can be computed by hand
KEY = b"k" * 32


def message(seq: int, t_end: float, stalls: dict[str, bool], vid: str = "probe-01") -> dict:
    msg = {
        "schema": "parkagent.occupancy/1",
        "vehicle_id": vid,
        "seq": seq,
        "segment": {"id": f"s{seq}", "t_start": t_end - 30, "t_end": t_end, "points": 500},
        "stalls": [{"id": k, "occupied": v} for k, v in stalls.items()],
        "gaps": [],
        "clusters": [],
    }
    return sign(msg, KEY)


class Live:
    """A FusionService in this process, its HTTP server started; messages go in through
    its spool directory."""

    def __init__(self, tmp: Path):
        (tmp / "cal.toml").write_text(CALIBRATION)
        (tmp / "spool").mkdir()
        self.stall_map = load_stall_map(MAP, SkipCounter())
        cfg = ServiceConfig(
            db=tmp / "fusion.sqlite",
            calibration=load_calibration(tmp / "cal.toml"),
            keys={"probe-01": KEY},
            stall_map=self.stall_map,
            spool=[tmp / "spool"],
            spool_settle_s=0.0,
            http="127.0.0.1:0",
            clock=lambda: T,
        )
        self.svc = FusionService(cfg, log=lambda text: None)
        self.svc.http.start()
        self.url = self.svc.http.url
        self.sink = SpoolSink(tmp / "spool" / "probe-01", fsync=False)

    def send(self, *msgs: dict) -> None:
        for m in msgs:
            self.sink.write(m)
        self.sink.flush()
        assert self.svc.ingest_spool() == len(msgs)

    def get(self, path: str, headers: dict | None = None):
        req = urllib.request.Request(self.url + path.lstrip("/"), headers=headers or {})
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, dict(r.headers), r.read()

    def json(self, path: str):
        return json.loads(self.get(path)[2])

    def close(self) -> None:
        self.sink.close()
        self.svc.close()


@pytest.fixture
def live(tmp_path):
    svc = Live(tmp_path)
    yield svc
    svc.close()


def centroid(ring) -> tuple[float, float]:
    return float(ring[:, 1].mean()), float(ring[:, 0].mean())


def test_free_over_http_ranks_the_fused_beliefs_computed_by_hand(live):
    ids = live.stall_map.ids
    a, b, c, d = ids[0], ids[1], ids[2], ids[3]
    obs = {
        a: [(T - 1200, False), (T - 600, False)],  # free twice
        b: [(T - 600, True)],
        c: [(T - 60, False)],  # free a minute ago
        d: [(T - 1200, False), (T - 60, True)],
    }
    live.send(
        message(1, T - 1200, {a: False, d: False}),
        message(2, T - 600, {a: False, b: True}),
        message(3, T - 60, {c: False, d: True}),
    )
    lat, lon = centroid(live.stall_map.polygons_lonlat[0])
    for eta in (0, 900):
        doc = live.json(f"/free?lat={lat}&lon={lon}&radius_m=12&eta_s={eta}&limit=100")
        got = {s["id"]: s for s in doc["stalls"]}
        assert {a, b, c, d} <= set(got)
        for sid, o in obs.items():
            assert got[sid]["p_free"] == pytest.approx(1 - by_hand(o, T + eta), abs=1e-4)
            assert got[sid]["age_s"] == pytest.approx(T - o[-1][0], abs=0.1)
        p_free = [s["p_free"] for s in doc["stalls"]]
        assert p_free == sorted(p_free, reverse=True)
        assert got[a]["distance_m"] < 0.5  # the query stands on stall a
        unseen = [s for s in doc["stalls"] if not s["observed"]]
        assert unseen and all(s["p_free"] == 1 - PRIOR for s in unseen)
        assert doc["t"] == T and doc["t_arrival"] == T + eta
    # within 12 m: a's neighbours in its row only, nothing of the far end of the lot
    assert doc["in_radius"] < len(ids) // 2


@pytest.mark.parametrize(
    "path",
    [
        "/map.geojson?t=1e300",
        "/map.geojson?t=nan",
        "/map.geojson?t=-5",
        "/map.geojson?t=yesterday",
        "/map.geojson?t=1&t=2",
        "/map.geojson?time=1",
        "/free",
        "/free?lat=42.3",
        "/free?lat=42.3&lon=-83.7&radius_m=1e9",
        "/free?lat=42.3&lon=-83.7&limit=100000",
        "/free?lat=42.3&lon=-83.7&eta_s=inf",
        "/free?lat=%00&lon=-83.7",
        "/view.json?since=../../etc",
        "/free?" + "&".join(f"p{k}=1" for k in range(40)),
    ],
)
def test_bad_parameters_are_400_with_the_reason(live, path):
    with pytest.raises(urllib.error.HTTPError) as e:
        live.get(path)
    assert e.value.code == 400
    assert json.loads(e.value.read())["error"]
    assert live.svc.http.counters()["errors"] == 0  # no 500 behind it


def test_the_map_at_a_valid_time_still_answers(live):
    doc = live.json(f"/map.geojson?t={T + 3600}")
    assert doc["t"] == T + 3600 and len(doc["features"]) == len(live.stall_map)
    assert {f["properties"]["group"] for f in doc["features"]} == {"A", "B"}


def test_view_json_gives_what_changed_since_the_cursor(live):
    ids = live.stall_map.ids
    live.send(message(1, T - 300, {ids[0]: True, ids[1]: False}))
    full = live.json("/view.json")
    assert full["full"] and len(full["stalls"]) == len(ids)
    s0 = {s["id"]: s for s in full["stalls"]}[ids[0]]
    assert s0["p0"] == pytest.approx(by_hand([(T - 300, True)], T - 300), abs=1e-6)
    assert s0["t0"] == T - 300 and s0["veh"] == "probe-01" and s0["n"] == 1
    assert full["counts"]["total"] == {
        "group": "all",
        "stalls": len(ids),
        "free": 1,
        "occupied": 1,
        "unseen": len(ids) - 2,
        "expected_free": pytest.approx(full["counts"]["total"]["expected_free"]),
    }
    cur = full["cursor"]
    same = live.json(f"/view.json?since={cur}")
    assert not same["full"] and same["stalls"] == [] and same["cursor"] == cur
    live.send(message(2, T - 100, {ids[5]: True}))
    delta = live.json(f"/view.json?since={cur}")
    assert not delta["full"] and [s["id"] for s in delta["stalls"]] == [ids[5]]
    assert delta["stalls"][0]["t0"] == T - 100 and delta["cursor"] != cur
    assert delta["counts"]["total"]["occupied"] == 2
    # a cursor of another run of the service: everything again
    other = "0123abcd-1." + cur.rpartition(".")[2]
    assert live.json(f"/view.json?since={other}")["full"]


def test_page_and_static_files_are_served_by_the_service(live):
    status, headers, body = live.get("/")
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    assert b'src="static/app.js"' in body and b"static/app.css" in body
    assert b"http://" not in body and b"https://" not in body  # nothing from the internet
    assert "script-src 'self'" in headers["Content-Security-Policy"]
    for name, ctype in (("app.js", "text/javascript"), ("app.css", "text/css")):
        status, headers, body = live.get(f"/static/{name}")
        assert status == 200 and headers["Content-Type"].startswith(ctype) and len(body) > 500
        assert b"http://" not in body.replace(b"http://www.w3.org/2000/svg", b"")
    for bad in ("/static/../http.py", "/static/http.py", "/static/", "/static/app.js/x"):
        with pytest.raises(urllib.error.HTTPError) as e:
            live.get(bad)
        assert e.value.code == 404


def test_large_answers_are_gzipped_when_asked(live):
    _, headers, body = live.get("/view.json", {"Accept-Encoding": "gzip"})
    assert headers.get("Content-Encoding") == "gzip"
    doc = json.loads(gzip.decompress(body))
    assert doc["full"] and len(doc["stalls"]) == len(live.stall_map)
    _, headers, plain = live.get("/view.json")
    assert "Content-Encoding" not in headers and json.loads(plain)["full"]


# -- limits on what a client may cost ---------------------------------------------------


def raw(url: str, data: bytes, timeout: float = 10.0) -> bytes:
    """Sends bytes on a fresh connection, returns what the server answered."""
    host, port = url.split("//")[1].rstrip("/").rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=timeout) as s:
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            s.sendall(data)
        out = b""
        while True:
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            out += chunk
        return out


def test_three_megabytes_of_headers_are_refused(live):
    pad = b"".join(b"X-Pad-%d: %s\r\n" % (k, b"a" * 30_000) for k in range(100))
    assert len(pad) > 3_000_000
    answer = raw(live.url, b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + pad + b"\r\n")
    assert answer.startswith(b"HTTP/1.0 431"), answer[:80]
    # a long request line too
    answer = raw(live.url, b"GET /free?lat=" + b"1" * 100_000 + b" HTTP/1.1\r\n\r\n")
    assert answer.startswith(b"HTTP/1.0 431"), answer[:80]
    # a head within the cap is served
    ok = raw(live.url, b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"a" * 8000 + b"\r\n\r\n")
    assert ok.startswith(b"HTTP/1.0 200") and ok.endswith(b"ok\n")


def connect(url: str) -> socket.socket:
    host, port = url.split("//")[1].rstrip("/").rsplit(":", 1)
    return socket.create_connection((host, int(port)), timeout=30)


def closed_by_server(s: socket.socket) -> bool:
    s.setblocking(False)
    try:
        return s.recv(1) == b""
    except BlockingIOError:
        return False
    except ConnectionResetError:
        return True
    finally:
        s.setblocking(True)


def test_a_slow_client_is_cut_off_at_the_deadline_however_it_trickles(live, monkeypatch):
    monkeypatch.setattr(fhttp, "HEAD_DEADLINE_S", 1.0)
    trickler, idle = connect(live.url), connect(live.url)
    t0 = time.monotonic()
    trickler.sendall(b"GET /healthz HTTP/1.1\r\n")
    closed = {}
    # a header byte every 0.2 s: no single read ever waits long, only a deadline on the
    # whole head ends it (without one it would last the whole 30 s)
    while time.monotonic() - t0 < 30 and len(closed) < 2:
        for name, s in (("trickler", trickler), ("idle", idle)):
            if name not in closed and closed_by_server(s):
                closed[name] = time.monotonic() - t0
        if "trickler" not in closed:
            try:
                trickler.sendall(b"X")
            except (BrokenPipeError, ConnectionResetError):
                closed["trickler"] = time.monotonic() - t0
        time.sleep(0.2)
    trickler.close()
    idle.close()
    assert set(closed) == {"trickler", "idle"}
    assert all(0.9 <= t < 25 for t in closed.values()), closed


def test_a_thread_per_client_and_a_cap_on_connections(tmp_path, monkeypatch):
    class Views:
        def stats(self):
            return {"ok": True}

    server = fhttp.MapServer("127.0.0.1:0", Views(), max_connections=3)
    server.start()
    held = []
    try:
        # three clients that send nothing hold their threads ...
        held = [connect(server.url) for _ in range(3)]
        deadline = time.monotonic() + 20
        while server.counters()["active"] < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert server.counters()["active"] == 3
        # ... the next is refused at once with a 503, not queued behind them
        answer = raw(server.url, b"GET /stats HTTP/1.0\r\n\r\n")
        assert answer.startswith(b"HTTP/1.0 503"), answer[:80]
        assert server.counters()["refused"] == 1
        # one stalled client leaves, and a new one is served while two others stall
        held.pop().close()
        deadline = time.monotonic() + 20
        while server.counters()["active"] > 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        answer = raw(server.url, b"GET /stats HTTP/1.0\r\n\r\n")
        assert answer.startswith(b"HTTP/1.0 200") and answer.endswith(b'{"ok":true}\n')
        assert not any(closed_by_server(s) for s in held)  # still stalled, still open
    finally:
        for s in held:
            s.close()
        server.stop()


def test_concurrent_clients_are_served_side_by_side(live):
    """Eight clients at once, each answered in full (a thread each, none lost)."""
    lat, lon = centroid(live.stall_map.polygons_lonlat[3])
    results, errors = [], []

    def client():
        try:
            results.append(live.json(f"/free?lat={lat}&lon={lon}&radius_m=30"))
        except Exception as e:  # noqa: BLE001 - collected for the assertion
            errors.append(e)

    threads = [threading.Thread(target=client) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors and len(results) == 8
    assert all(r["stalls"] == results[0]["stalls"] for r in results)
