"""Ingestion: malformed, unknown, forged and replayed messages are rejected and counted;
accepted ones are stored and fused; datagram sockets and spool files as sources."""

from __future__ import annotations

import os
import time

import msgpack
import pytest
from fusion_msgs import KEYS, MODEL, T0, make_msg

from agent.backend.ingest import DatagramSource, Ingestor, SpoolReader, validate
from agent.backend.store import FusionStore
from agent.car.sinks.datagram import open_datagram_sink
from agent.car.sinks.spool import SpoolSink
from agent.model.auth import sign
from agent.model.belief import BeliefMap, update


def wire(msg: dict, key: bytes | None = None) -> bytes:
    key = key if key is not None else KEYS[msg["vehicle_id"]]
    return msgpack.packb(sign(msg, key), use_bin_type=True)


@pytest.fixture
def ingest(tmp_path):
    store = FusionStore(tmp_path / "fusion.sqlite")
    ing = Ingestor(
        store, KEYS, BeliefMap(lambda sid: MODEL), {"A-001", "A-002"}, clock=lambda: T0 + 100.0
    )
    yield ing
    store.close()


def submit(ing, data, source="udp"):
    with ing.store.transaction():
        return ing.submit(data, source)


def test_an_accepted_message_is_stored_and_fused(ingest):
    v = submit(ingest, wire(make_msg()))
    assert v.kind == "accepted" and (v.vehicle_id, v.seq) == ("probe-01", 1)
    c = ingest.store.counters()
    assert c["accepted"] == 1 and c["observations"] == 2
    beliefs = {r[0]: r for r in ingest.store.beliefs()}
    assert beliefs["A-001"][1] == pytest.approx(update(0.5, True, MODEL.measurement))
    assert beliefs["A-002"][1] == pytest.approx(update(0.5, False, MODEL.measurement))
    assert beliefs["A-001"][2] == T0 + 30.0  # last seen: the segment's end
    assert ingest.store.report_count() == 1


@pytest.mark.parametrize(
    "data, reason",
    [
        (b"", "empty datagram"),
        (b"\xc1garbage", "not msgpack"),
        (msgpack.packb([1, 2, 3]), "not a map"),
        (wire(make_msg()) + b"\x01", "trailing bytes after the message"),
        (msgpack.packb({**make_msg(), "schema": "other/9"}), "wrong or missing schema"),
        (msgpack.packb({**make_msg(), "seq": -1}), "bad seq"),
        (msgpack.packb({**make_msg(), "seq": True}), "bad seq"),
        (msgpack.packb({**make_msg(), "vehicle_id": ""}), "bad vehicle_id"),
        (msgpack.packb({**make_msg(), "segment": {"t_start": 5.0}}), "bad segment times"),
        (
            msgpack.packb({**make_msg(), "stalls": [{"id": "A-001", "occupied": "yes"}]}),
            "bad stall",
        ),
        (
            msgpack.packb({**make_msg(), "stalls": [{"id": "A-001", "occupied": True}] * 2}),
            "duplicate stall",
        ),
        (
            msgpack.packb(
                {**make_msg(), "stalls": [{"id": "A", "occupied": True, "p_occupied": 1.5}]}
            ),
            "bad stall",
        ),
        (wire(make_msg(t_end=T0 + 100.0 + 3600.0)), "segment ends in the future"),
    ],
)
def test_malformed_messages_are_rejected_and_counted(ingest, data, reason):
    v = submit(ingest, data)
    assert (v.kind, v.reason) == ("malformed", reason)
    c = ingest.store.counters()
    assert c["malformed"] == 1 and c[f"malformed: {reason}"] == 1
    assert "accepted" not in c and ingest.store.beliefs() == []


def test_forged_messages_are_rejected_and_counted(ingest):
    msg = make_msg()
    signed = sign(msg, KEYS["probe-01"])
    signed["stalls"][0]["occupied"] = False  # changed after signing
    assert submit(ingest, msgpack.packb(signed)).reason == "bad hmac"
    # Signed with another vehicle's key: vehicle_id picks the key, so it does not verify.
    assert submit(ingest, wire(msg, KEYS["probe-02"])).reason == "bad hmac"
    assert submit(ingest, msgpack.packb(msg)).reason == "not signed"
    assert submit(ingest, wire(make_msg("probe-99"), b"9" * 32)).kind == "unknown_vehicle"
    c = ingest.store.counters()
    assert c["forged"] == 3 and c["forged: bad hmac"] == 2 and c["forged: not signed"] == 1
    assert c["unknown_vehicle"] == 1
    assert ingest.store.beliefs() == [] and ingest.store.report_count() == 0
    # A forgery does not use up the seq: the genuine message is still accepted.
    assert submit(ingest, wire(msg)).kind == "accepted"


def test_replays_are_rejected_and_counted_across_restarts(tmp_path):
    def open_ingestor():
        store = FusionStore(tmp_path / "f.sqlite")
        ing = Ingestor(store, KEYS, BeliefMap(lambda sid: MODEL), clock=lambda: T0 + 100.0)
        ing.restore()
        return ing

    ing = open_ingestor()
    data = wire(make_msg(seq=5))
    assert submit(ing, data).kind == "accepted"
    assert submit(ing, data).kind == "replayed"
    # Same seq, other content, correctly signed: still the vehicle's seq seen before.
    assert submit(ing, wire(make_msg(seq=5, stalls={"A-001": False}))).kind == "replayed"
    assert submit(ing, wire(make_msg("probe-02", seq=5))).kind == "accepted"  # other car
    p_before = ing.beliefs.belief("A-001").p_occupied
    ing.store.close()
    ing = open_ingestor()  # a restart
    assert ing.beliefs.belief("A-001").p_occupied == p_before
    assert submit(ing, data).kind == "replayed"
    c = ing.store.counters()
    assert c["replayed"] == 3 and c["accepted"] == 2
    assert c["replayed: copy of a stored report"] == 2
    assert c["replayed: seq reused for other content"] == 1
    assert ing.beliefs.belief("A-001").observations == 2  # the replays fused nothing
    ing.store.close()


def test_a_late_report_is_fused_in_time_order(ingest):
    submit(ingest, wire(make_msg(seq=2, t_end=T0 + 60.0, stalls={"A-001": False})))
    submit(ingest, wire(make_msg(seq=1, t_end=T0 + 30.0, stalls={"A-001": True})))
    b = ingest.beliefs.belief("A-001")
    # As if "occupied" at +30 s came first, then "free" at +60 s.
    p = update(0.5, True, MODEL.measurement)
    p = MODEL.markov.predict(p, 30.0)
    assert b.p_occupied == pytest.approx(update(p, False, MODEL.measurement))
    assert b.t == T0 + 60.0 and ingest.beliefs.recomputed == 1


def test_stalls_not_in_the_map_are_fused_and_counted(ingest):
    submit(ingest, wire(make_msg(stalls={"A-001": True, "Z-999": True})))
    assert ingest.store.counters()["stalls not in map"] == 1
    assert {r[0] for r in ingest.store.beliefs()} == {"A-001", "Z-999"}


def test_validate_accepts_the_documented_example():
    assert validate(make_msg()) is None
    assert validate({**make_msg(), "stalls": []}) is None  # a segment that saw no stall


def test_datagrams_over_real_udp_and_unix_sockets(ingest, tmp_path):
    udp = DatagramSource("udp", "127.0.0.1:0")
    unix = DatagramSource("unix", str(tmp_path / "fuse.sock"))
    try:
        with (
            open_datagram_sink(f"udp://{udp.address}") as s1,
            open_datagram_sink(f"unix://{unix.address}") as s2,
        ):
            assert s1.send_bytes(wire(make_msg(seq=1)))
            assert s1.send_bytes(b"\x93\x01\x02")  # a msgpack array: malformed
            assert s2.send_bytes(wire(make_msg(seq=2)))
            assert s2.send_bytes(wire(make_msg(seq=2)))  # replayed
        got = []
        deadline = time.monotonic() + 5.0
        while len(got) < 4 and time.monotonic() < deadline:
            got += [(src.kind, d) for src in (udp, unix) for d, _ in src.recv_batch(10)]
            time.sleep(0.01)
        with ingest.store.transaction():
            kinds = [ingest.submit(d, k).kind for k, d in got]
        assert sorted(kinds) == ["accepted", "accepted", "malformed", "replayed"]
        assert udp.received == 2 and unix.received == 2
    finally:
        udp.close()
        unix.close()
    assert not (tmp_path / "fuse.sock").exists()  # the socket file is removed


def test_spool_files_are_read_once_and_torn_tails_counted(ingest, tmp_path):
    spool_dir = tmp_path / "incoming" / "probe-01"
    with SpoolSink(spool_dir, fsync=False) as sink:
        for seq in (1, 2, 3):
            sink.write(sign(make_msg(seq=seq), KEYS["probe-01"]))
    reader = SpoolReader([tmp_path / "incoming"], settle_s=60.0)
    with ingest.store.transaction():
        assert reader.scan(ingest) == 3
    with ingest.store.transaction():
        assert reader.scan(ingest) == 0  # nothing new: nothing read twice
    (f,) = list(spool_dir.glob("spool-*.msgpack"))
    whole = wire(make_msg(seq=4))
    with open(f, "ab") as fh:
        fh.write(whole[:20])  # the writer is in the middle of a record
    with ingest.store.transaction():
        assert reader.scan(ingest) == 0
    assert ingest.store.counters().get("malformed", 0) == 0  # not yet torn: may complete
    with open(f, "ab") as fh:
        fh.write(whole[20:])
    with ingest.store.transaction():
        assert reader.scan(ingest) == 1  # completed: read from where it stopped
    with open(f, "ab") as fh:
        fh.write(wire(make_msg(seq=5))[:10])
    old = time.time() - 3600
    os.utime(f, (old, old))  # untouched for an hour: torn for good (a crash)
    with ingest.store.transaction():
        assert reader.scan(ingest) == 0
        reader.scan(ingest)
    c = ingest.store.counters()
    assert c["accepted"] == 4 and c["malformed: spool: torn tail"] == 1
    assert "replayed" not in c
