"""The fusion service under load and over time (issue 16, item 4): datagrams the kernel
drops are counted, old messages are stale and never overwrite newer beliefs, late ones are
fused in their place, NaN anywhere is malformed. Real msgpack bytes, a real UDP socket."""

from __future__ import annotations

import math
import socket
import time

import msgpack
import pytest
from fusion_msgs import KEYS, MODEL, T0, make_msg

from agent.backend.ingest import DatagramSource, Ingestor
from agent.backend.store import FusionStore
from agent.model.auth import sign
from agent.model.belief import MAX_HISTORY, BeliefMap


def wire(msg: dict) -> bytes:
    return msgpack.packb(sign(msg, KEYS[msg["vehicle_id"]]), use_bin_type=True)


def ingestor(tmp_path, name="f.sqlite", model=MODEL, **kw) -> Ingestor:
    store = FusionStore(tmp_path / name)
    kw.setdefault("clock", lambda: T0 + 3600.0)
    return Ingestor(store, KEYS, BeliefMap(lambda sid: model), **kw)


def submit(ing: Ingestor, data: bytes):
    with ing.store.transaction():
        return ing.submit(data, "udp")


# -------------------------------------------------------------------------- UDP drops


def test_datagrams_the_kernel_drops_are_counted():
    src = DatagramSource("udp", "127.0.0.1:0", rcvbuf=1)  # the kernel's smallest queue
    try:
        assert src.rcvbuf_bytes < 16384
        host, port = src.address.rsplit(":", 1)
        data = wire(make_msg())
        sent = 500  # fewer than the loopback backlog (1000): the socket is what drops
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for _ in range(sent):
                tx.sendto(data, (host, int(port)))
        got = 0
        deadline = time.monotonic() + 10
        while got + src.update_drops() < sent and time.monotonic() < deadline:
            got += len(src.recv_batch(1000))
        assert src.dropped > 0
        assert got + src.dropped == sent
        # The same count rides along with the next datagram (SO_RXQ_OVFL).
        n = src.dropped
        src.dropped = 0
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(data, (host, int(port)))
        deadline = time.monotonic() + 10
        while not src.recv_batch(1) and time.monotonic() < deadline:
            pass
        assert src.dropped == n
    finally:
        src.close()


def test_the_service_shows_the_drops_and_its_queue(tmp_path):
    from agent.backend.service import FusionService, ServiceConfig
    from agent.model.calibration import parse_calibration

    cal = parse_calibration(
        {
            "schema": "parkagent.calibration/1",
            "kinds": {"perpendicular": {"type1": 0.1, "type2": 0.1}},
        },
        "c",
    )
    cfg = ServiceConfig(
        db=tmp_path / "f.sqlite", calibration=cal, keys=KEYS, udp=["127.0.0.1:0"], rcvbuf_bytes=1
    )
    with FusionService(cfg, log=lambda text: None) as svc:
        src = svc.sources[0]
        host, port = src.address.rsplit(":", 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for seq in range(1, 301):
                tx.sendto(wire(make_msg(seq=seq, t_end=time.time() - 400 + seq)), (host, int(port)))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            svc.ingest_datagrams(svc.sources)
            st = svc.stats()
            if st["accepted"] + st["dropped"][f"udp:{src.address}"] >= 300:
                break
        st = svc.stats()
        assert st["dropped"][f"udp:{src.address}"] > 0
        assert st["accepted"] + st["dropped"][f"udp:{src.address}"] == 300
        assert st["rcvbuf_bytes"][f"udp:{src.address}"] == src.rcvbuf_bytes


def test_the_default_queue_is_sized(tmp_path):
    src = DatagramSource("udp", "127.0.0.1:0")
    try:
        # What the kernel granted: 16 MiB asked for (doubled by the kernel), at least the
        # default 208 KiB either way; the stats show the granted figure.
        assert src.rcvbuf_bytes >= 200_000
    finally:
        src.close()


# ------------------------------------------------------------------------------ stale


def test_a_signed_message_dated_1970_is_stale(tmp_path):
    ing = ingestor(tmp_path, max_age_s=7 * 86400.0)
    assert submit(ing, wire(make_msg(seq=1, t_end=T0 + 60))).kind == "accepted"
    before = dict(ing.beliefs.beliefs)
    v = submit(ing, wire(make_msg(seq=2, t_end=86400.0 + 30.0)))  # 2 January 1970
    assert (v.kind, v.reason) == ("stale", "older than the age limit")
    assert ing.beliefs.beliefs == before
    assert ing.store.report_count() == 1 and ing.store.counters()["stale"] == 1


def test_late_messages_are_fused_in_their_place_and_never_overwrite_newer_ones(tmp_path):
    """The same five messages in time order and in reverse: the same beliefs; the stall's
    last judgement and vehicle stay the newest message's."""
    msgs = [
        make_msg(("probe-01", "probe-02")[i % 2], 10 + i, T0 + 60.0 * i, {"A-001": i % 3 != 0})
        for i in range(5)
    ]
    a = ingestor(tmp_path, "a.sqlite")
    b = ingestor(tmp_path, "b.sqlite")
    for m in msgs:
        assert submit(a, wire(m)).kind == "accepted"
    for m in reversed(msgs):
        assert submit(b, wire(m)).kind == "accepted"
    pa, pb = a.beliefs.belief("A-001"), b.beliefs.belief("A-001")
    assert pb.t == pa.t == T0 + 240.0 and pb.observations == pa.observations == 5
    assert pb.p_occupied == pytest.approx(pa.p_occupied, abs=1e-12)
    newest = msgs[-1]
    for ing in (a, b):
        row = {r[0]: r for r in ing.store.beliefs()}["A-001"]
        assert row[2] == T0 + 240.0
        assert row[4:] == (int(newest["stalls"][0]["occupied"]), newest["vehicle_id"], 14)


def test_older_than_the_map_keeps_of_a_stall_is_stale(tmp_path):
    ing = ingestor(tmp_path, clock=lambda: T0 + 10 * 86400.0)
    n = MAX_HISTORY + 20  # more passes than a stall keeps
    for i in range(n):
        m = make_msg("probe-01", 1 + i, T0 + 60.0 * (i + 1), {"A-001": True})
        assert submit(ing, wire(m)).kind == "accepted"
    kept = ing.beliefs.history["A-001"]
    assert len(kept) < n  # the oldest are forgotten
    before = ing.beliefs.belief("A-001")
    late = make_msg("probe-02", 1, T0 + 30.0, {"A-001": False})  # before all it keeps
    v = submit(ing, wire(late))
    assert (v.kind, v.reason) == ("stale", "older than the map keeps of its stalls")
    assert ing.beliefs.belief("A-001") == before
    # A late one within what it keeps is fused in its place.
    within = make_msg("probe-02", 2, kept[len(kept) // 2][0] + 1.0, {"A-001": False})
    assert submit(ing, wire(within)).kind == "accepted"
    after = ing.beliefs.belief("A-001")
    assert after.t == before.t and after.observations == before.observations + 1


def test_the_age_check_survives_a_restart(tmp_path):
    ing = ingestor(tmp_path, clock=lambda: T0 + 10 * 86400.0)
    # Longer than the stall model's horizon: a restart keeps only that much of it.
    assert MODEL.markov.horizon_s() < 60.0 * (MAX_HISTORY + 40)
    for i in range(MAX_HISTORY + 40):
        submit(ing, wire(make_msg("probe-01", 1 + i, T0 + 60.0 * (i + 1), {"A-001": True})))
    ing.store.close()
    again = ingestor(tmp_path, clock=lambda: T0 + 10 * 86400.0)
    again.restore()
    v = submit(again, wire(make_msg("probe-02", 1, T0 + 30.0, {"A-001": False})))
    assert v.kind == "stale"


# ------------------------------------------------------------------------------ NaN


@pytest.mark.parametrize(
    "edit",
    [
        lambda m: m["segment"].update(points=math.nan),
        lambda m: m["segment"].update(heading_deg=math.inf),
        lambda m: m.update(gaps=[{"start": [math.nan, 42.3], "end": [1.0, 2.0]}]),
        lambda m: m.update(clusters=[{"center": [-83.7, -math.inf], "points": 3}]),
        lambda m: m.update(extra={"deep": [[0.5, math.nan]]}),
        lambda m: m["stalls"][0].update(p_occupied=math.nan),
    ],
)
def test_nan_anywhere_is_malformed(tmp_path, edit):
    ing = ingestor(tmp_path)
    m = make_msg()
    edit(m)
    v = submit(ing, wire(m))  # signed with the NaN: the HMAC is right, the number is not
    assert v.kind == "malformed" and "not finite" in v.reason
    assert ing.store.report_count() == 0 and not ing.beliefs.beliefs
