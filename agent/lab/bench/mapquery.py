"""Section (e): the "find me a space" query (``GET /free``) on a 20,000-stall map.

A town's worth of parking: 100 lots on a 10 x 10 grid 200 m apart (2 km x 2 km), each
four rows of 50 stalls (2.5 m x 5 m) along two aisles, 20,000 stalls in all, 15,000 of them
with a belief in the service's database. A ``FusionService`` serves it over HTTP on
loopback in the child (one CPU for the server and the client both: what a query costs the
machine), and the child asks, at random points of the town:

- ``/healthz``: the floor of one HTTP request on this server (the baseline of the same run);
- ``/free`` within 300 m (the default radius: ~1,500 stalls in it) and within 2,000 m (the
  cap: the whole map);
- ``/free`` right after a commit of a message of 20 stalls (the page's and the query's
  arrays are brought up to date first: the live case);
- and, in the process, the ranking alone, and its search for the stalls in the radius: the
  k-d tree against a scan of the distance to every stall (vectorised), the same stalls.

Target: ``/free`` within 300 m answers in under 50 ms at p95 (issue 17), the whole HTTP
round trip on loopback.
"""

from __future__ import annotations

import http.client
import json
import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from agent.backend.freespace import FreeQuery, great_circle_m, in_radius, rank_free
from agent.backend.mapview import from_local
from agent.backend.service import FusionService, ServiceConfig
from agent.backend.store import FusionStore
from agent.car.sinks.spool import SpoolSink
from agent.model.auth import sign
from agent.model.calibration import parse_calibration
from agent.model.stallmap import StallMap

TARGET_P95_S = 0.050
LOTS_PER_SIDE = 10
LOT_SPACING_M = 200.0
ROWS, PER_ROW = 4, 50
STALL_W_M, STALL_L_M = 2.5, 5.0
AISLE_M = 7.0
OBSERVED_SHARE = 0.75
ORIGIN = (-83.71, 42.29)  # (lon, lat): Ann Arbor, where the shipped trips are
CALIBRATION = {
    "schema": "parkagent.calibration/1",
    "kinds": {
        "perpendicular": {
            "type1": 0.05,
            "type2": 0.08,
            "prior_occupancy": 0.7,
            "turnover_per_h": 1.0,
        }
    },
}


def town_map():
    """The 20,000-stall StallMap (ids L001-001 ...)."""
    ids, rings = [], []
    # rows: a pair facing an aisle, then another pair
    row_y = [0.0, STALL_L_M + AISLE_M, 2 * STALL_L_M + AISLE_M, 3 * STALL_L_M + 2 * AISLE_M]
    for lot in range(LOTS_PER_SIDE * LOTS_PER_SIDE):
        ox = (lot % LOTS_PER_SIDE) * LOT_SPACING_M
        oy = (lot // LOTS_PER_SIDE) * LOT_SPACING_M
        k = 0
        for r in range(ROWS):
            for j in range(PER_ROW):
                x, y = ox + j * STALL_W_M, oy + row_y[r]
                sq = np.array(
                    [[x, y], [x + STALL_W_M, y], [x + STALL_W_M, y + STALL_L_M], [x, y + STALL_L_M]]
                )
                k += 1
                ids.append(f"L{lot + 1:03d}-{k:03d}")
                rings.append(from_local(sq - 1000.0, ORIGIN))
    return StallMap(ids, ["perpendicular"] * len(ids), rings)


def _request(port: int, path: str) -> tuple[float, bytes]:
    t0 = time.perf_counter()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.request("GET", path)
        r = conn.getresponse()
        body = r.read()
        if r.status != 200:
            raise RuntimeError(f"{path}: HTTP {r.status}: {body[:200]!r}")
    finally:
        conn.close()
    return time.perf_counter() - t0, body


def _summary(xs: list[float]) -> dict:
    xs = sorted(xs)
    return {
        "n": len(xs),
        "p50_s": statistics.median(xs),
        "p95_s": xs[min(len(xs) - 1, math.ceil(0.95 * len(xs)) - 1)],
        "max_s": xs[-1],
    }


def scan(table, lat: float, lon: float, radius_m: float) -> np.ndarray:
    """The straightforward search: the distance to every stall (numpy, vectorised)."""
    ll = table.geom.centroid_lonlat
    return np.flatnonzero(great_circle_m(lat, lon, ll[:, 1], ll[:, 0]) <= radius_m)


def child(args: dict, emit) -> None:
    """Child task: builds the town, serves it, times the queries."""
    n_queries = int(args.get("queries", 200))
    rng = np.random.default_rng(17)
    now = 1_715_695_200.0
    t_build = time.perf_counter()
    stall_map = town_map()
    work = Path(tempfile.mkdtemp(prefix="parkagent-bench-free-"))
    db = work / "fusion.sqlite"
    with FusionStore(db) as store, store.transaction():
        seen = rng.random(len(stall_map)) < OBSERVED_SHARE
        store.put_beliefs(
            (
                sid,
                float(rng.uniform(0.02, 0.98)),
                now - float(rng.exponential(1800.0)),
                1,
                1,
                "probe-01",
                1,
            )
            for sid, s in zip(stall_map.ids, seen, strict=True)
            if s
        )
    key = b"b" * 32
    (work / "spool").mkdir()
    cfg = ServiceConfig(
        db=db,
        calibration=parse_calibration(CALIBRATION),
        keys={"probe-02": key},
        stall_map=stall_map,
        spool=[work / "spool"],
        spool_settle_s=0.0,
        http="127.0.0.1:0",
        clock=lambda: now,
    )
    svc = FusionService(cfg, log=lambda text: None)
    svc.http.start()
    port = svc.http.httpd.server_address[1]
    build_s = time.perf_counter() - t_build
    centres = svc.geometry.centroid_lonlat

    def point() -> tuple[float, float]:
        c = centres[int(rng.integers(len(centres)))]
        return float(c[1]) + rng.normal(0, 2e-4), float(c[0]) + rng.normal(0, 2e-4)

    def free_path(radius: float) -> str:
        lat, lon = point()
        return f"/free?lat={lat:.7f}&lon={lon:.7f}&radius_m={radius:g}&eta_s=300&limit=20"

    cold_s, _ = _request(port, free_path(300.0))  # the first: the arrays loaded in full
    results: dict = {"stalls": len(stall_map), "observed": int(seen.sum()), "build_s": build_s}
    results["cold_s"] = cold_s
    results["healthz"] = _summary([_request(port, "/healthz")[0] for _ in range(n_queries)])
    sizes = []
    times = []
    for _ in range(n_queries):
        dt, body = _request(port, free_path(300.0))
        times.append(dt)
        sizes.append(json.loads(body)["in_radius"])
    results["free_300"] = _summary(times)
    results["in_radius_300"] = int(statistics.median(sizes))
    wide = [_request(port, free_path(2000.0)) for _ in range(max(10, n_queries // 4))]
    results["free_2000"] = _summary([dt for dt, _ in wide])
    results["in_radius_2000"] = int(statistics.median(json.loads(b)["in_radius"] for _, b in wide))
    # live: a message of 20 stalls committed before each query
    after = []
    with SpoolSink(work / "spool" / "probe-02", fsync=False) as sink:
        for seq in range(1, max(10, n_queries // 4) + 1):
            stalls = rng.choice(len(stall_map), 20, replace=False)
            msg = {
                "schema": "parkagent.occupancy/1",
                "vehicle_id": "probe-02",
                "seq": seq,
                "segment": {"id": f"b{seq}", "t_start": now - 30, "t_end": now, "points": 900},
                "stalls": [
                    {"id": stall_map.ids[i], "occupied": bool(rng.random() < 0.5)} for i in stalls
                ],
                "gaps": [],
                "clusters": [],
            }
            sink.write(sign(msg, key))
            sink.flush()
            if svc.ingest_spool() != 1:
                raise RuntimeError("the bench's message was not ingested")
            after.append(_request(port, free_path(300.0))[0])
    results["free_after_commit"] = _summary(after)
    # in process: the whole ranking, and its search: the k-d tree against a scan
    ranking, tree, brute = [], [], []
    with svc._table_lock:
        svc._sync_table()
        table = svc.table
        for _ in range(max(20, n_queries // 2)):
            lat, lon = point()
            q = FreeQuery(lat, lon, 300.0, 300.0, 20)
            t0 = time.perf_counter()
            rank_free(table, q, now)
            t1 = time.perf_counter()
            cand = in_radius(table, q)
            d = great_circle_m(lat, lon, centres[cand, 1], centres[cand, 0])
            got = np.sort(cand[d <= q.radius_m])
            t2 = time.perf_counter()
            want = scan(table, lat, lon, q.radius_m)
            t3 = time.perf_counter()
            if not np.array_equal(got, want):
                raise RuntimeError(f"the k-d tree and the scan disagree at {lat}, {lon}")
            ranking.append(t1 - t0)
            tree.append(t2 - t1)
            brute.append(t3 - t2)
    results["rank"] = _summary(ranking)
    results["search_tree"] = _summary(tree)
    results["search_scan"] = _summary(brute)
    svc.close()
    emit({"kind": "result", **results})
