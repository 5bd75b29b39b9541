"""29-bit (extended) CAN frames are never taken for the radar's 11-bit ones.

A radar tap on a real car also carries other ECUs' extended frames (J1939-style ids); one
whose 29-bit id is 0x0000060A is a different frame from the radar's 11-bit Obj_0_Status
0x60A. FrameBatch.can_id marks 29-bit frames with CAN_EFF_FLAG (agent.car.can_frames); these
tests follow the flag through every source (candump through both readers, .asc, raw
SocketCAN records, the python-can live path), the candump writer (`parkagent record`), the
profile's kernel filters and the decoder, on the real ARS408 recording.
"""

from __future__ import annotations

import queue
import struct
import time
from dataclasses import fields
from pathlib import Path

import can
import numpy as np
import pytest

from agent.car.can_frames import CAN_EFF_FLAG, CAN_EFF_MASK, FrameBatch, frame_key, split_key
from agent.car.io.candump import format_candump, write_candump
from agent.car.io.canlog import read_can_log
from agent.car.radar import decoder as dec
from agent.car.radar.decoder import RadarDecoder
from agent.car.radar.detections import Detections
from agent.car.radar.profile import load_profile
from agent.model.errors import SkipCounter
from agent.model.vehicle import RadarProfileConfig

DATA = Path(__file__).resolve().parent / "data"
CORPUS_LOG = DATA / "ars408" / "candump.log"
N_CORPUS = 24878
J1939 = "18FEF100#FFFFFFFF0000FFFF"  # a J1939 CCVS-style frame from another ECU
EXT = 0x80000000


@pytest.fixture(scope="module")
def corpus_lines() -> list[str]:
    return CORPUS_LOG.read_text(encoding="ascii").splitlines()


@pytest.fixture(scope="module")
def conti():
    return load_profile(RadarProfileConfig(), [0])


@pytest.fixture(scope="module")
def corpus(conti) -> tuple[FrameBatch, Detections, RadarDecoder]:
    skips = SkipCounter()
    b = FrameBatch.concat(list(read_can_log(CORPUS_LOG, skips, fast=True)))
    assert skips.total() == 0 and len(b) == N_CORPUS
    det, d = _decode(conti, b)
    return b, det, d


def _decode(profile, batch: FrameBatch) -> tuple[Detections, RadarDecoder]:
    d = RadarDecoder(profile)
    return Detections.concat([d.push(batch), d.flush()]), d


def _assert_same_detections(a: Detections, b: Detections) -> None:
    assert len(a) == len(b)
    for f in fields(Detections):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.dtype == y.dtype, f.name
        assert np.array_equal(x, y, equal_nan=True), f.name


def _read(path: Path, fast: bool) -> tuple[FrameBatch, SkipCounter]:
    skips = SkipCounter()
    return FrameBatch.concat(list(read_can_log(path, skips, chunk_frames=5000, fast=fast))), skips


def _mixed_lines(lines: list[str]) -> tuple[list[str], int]:
    """The recording with 29-bit copies of the radar's frames (same number, same payload,
    same time: decoded as radar data they would open empty cycles and make long ones) and
    J1939 frames interleaved. Returns the lines and the number of 29-bit lines added."""
    out, n_ext = [], 0
    for i, line in enumerate(lines):
        out.append(line)
        ts, iface, frame = line.split()
        cid, data = frame.split("#")
        if cid in ("60A", "60B", "60C", "60D") and i % 3 == 0:
            out.append(f"{ts} {iface} 00000{cid}#{data}")
            n_ext += 1
        if i % 50 == 0:
            out.append(f"{ts} {iface} {J1939}")
            n_ext += 1
    return out, n_ext


# --- candump files: both readers --------------------------------------------------------------


def test_29bit_radar_ids_in_a_candump_file_are_never_decoded(tmp_path, corpus_lines, corpus, conti):
    base, want, want_dec = corpus
    lines, n_ext = _mixed_lines(corpus_lines)
    path = tmp_path / "radar.log"
    path.write_text("\n".join(lines) + "\n", encoding="ascii")

    fast, s_fast = _read(path, fast=True)
    slow, s_slow = _read(path, fast=False)  # python-can's CanutilsLogReader
    assert s_fast.total() == s_slow.total() == 0
    for f in ("t", "can_id", "dlc", "data"):
        assert np.array_equal(getattr(fast, f), getattr(slow, f)), f
    assert len(fast) == N_CORPUS + n_ext

    ext = (fast.can_id & CAN_EFF_FLAG) != 0
    assert int(ext.sum()) == n_ext
    written = [ln.split()[2].split("#")[0] for ln in lines]
    assert [len(c) == 8 for c in written] == ext.tolist()  # 8 hex digits: 29-bit
    assert set(np.unique(fast.can_id[ext]).tolist()) == {
        0x60A | EXT,
        0x60B | EXT,
        0x60C | EXT,
        0x60D | EXT,
        0x18FEF100 | EXT,
    }
    # The 11-bit frames are the recording's, unchanged.
    std = fast.take(~ext)
    for f in ("t", "can_id", "dlc", "data"):
        assert np.array_equal(getattr(std, f), getattr(base, f)), f

    got, d = _decode(conti, fast)
    _assert_same_detections(got, want)
    assert d.cycles == want_dec.cycles == 2001
    assert d.skips.as_dict() == {dec.R_UNKNOWN: n_ext}  # skipped, counted, never decoded
    assert "(29-bit)" in d.skips.examples[dec.R_UNKNOWN][0]

    # The same frames without the flag (what the readers gave before): the copies are
    # decoded as radar frames and the result is wrong. The test above could fail.
    blind = FrameBatch(fast.t, fast.can_id & CAN_EFF_MASK, fast.dlc, fast.data)
    wrong, wd = _decode(conti, blind)
    assert wd.cycles > want_dec.cycles
    assert dec.R_LONG in wd.skips.as_dict() or len(wrong) != len(want)


def test_candump_11bit_id_above_0x7ff_is_damaged(tmp_path):
    # 40 lines of one length (the numpy path's column layouts), then the odd ones alone.
    lines = [f"(1.{i:06d}) can0 {'800' if i % 2 else '7FF'}#00" for i in range(40)]
    lines += ["(2.000000) can0 FFF#00", "(2.000001) can0 00000800#00", "(2.000002) can0 7FF#"]
    path = tmp_path / "odd.log"
    path.write_text("\n".join(lines) + "\n")
    for fast in (True, False):
        b, skips = _read(path, fast)
        # candump never writes "800#": 3 digits are an 11-bit id, and 0x800 is none
        assert b.can_id.tolist() == [0x7FF] * 20 + [0x800 | EXT, 0x7FF]
        assert skips.as_dict() == {"damaged candump line": 21}
        assert f"{path}:2" in skips.examples["damaged candump line"]


def test_asc_extended_frames_keep_the_flag(tmp_path, corpus):
    base = corpus[0].take(slice(0, 200))
    path = tmp_path / "radar.asc"
    with can.ASCWriter(str(path)) as w:
        for i in range(len(base)):
            n = int(base.dlc[i])
            for extended in (False, True):  # each radar frame, then its 29-bit twin
                w.on_message_received(
                    can.Message(
                        timestamp=float(base.t[i]),
                        arbitration_id=int(base.can_id[i]),
                        is_extended_id=extended,
                        data=bytes(base.data[i, :n]),
                    )
                )
    b, skips = _read(path, fast=False)
    assert skips.total() == 0 and len(b) == 2 * len(base)
    assert np.array_equal(b.can_id[0::2], base.can_id)
    assert np.array_equal(b.can_id[1::2], base.can_id | np.uint32(EXT))
    assert np.array_equal(b.data[1::2], base.data)


# --- the candump writer: `parkagent record` ---------------------------------------------------


def test_write_candump_round_trip_keeps_11_and_29_bit(tmp_path):
    ids = np.array(
        [0x60A, 0x60A | EXT, 0 | EXT, 0x7FF | EXT, 0x7FF, 0x800 | EXT, 0x18FEF100 | EXT, 0x000],
        np.uint32,
    )
    t = 1700000000.0 + np.arange(len(ids)) * 0.001
    payloads = [bytes([i]) * (i % 9) for i in range(len(ids))]
    text = format_candump(t, ids, payloads, iface="can1").decode()
    assert [ln.split()[2] for ln in text.splitlines()] == [
        "60A#",
        "0000060A#01",
        "00000000#0202",
        "000007FF#030303",
        "7FF#04040404",
        "00000800#0505050505",
        "18FEF100#060606060606",
        "000#07070707070707",
    ]
    path = tmp_path / "rec.log"
    assert write_candump(path, t, ids, payloads, iface="can1") == len(ids)
    for fast in (True, False):
        b, skips = _read(path, fast)
        assert skips.total() == 0
        assert b.can_id.tolist() == ids.tolist()
        assert [bytes(b.data[i, : b.dlc[i]]) for i in range(len(b))] == payloads
    # A plain id above 0x7FF can only be 29-bit: written so, and read back with the flag.
    assert format_candump(t[:1], np.array([0x800]), [b""]).split()[2] == b"00000800#"
    for bad in (0x40000000, 0x20000000 | EXT, 0x7FFFFFFF):  # RTR/error flags are no ids
        with pytest.raises(ValueError):
            format_candump(t[:1], np.array([bad]), [b""])


def test_corpus_rewritten_byte_for_byte(tmp_path, corpus):
    b = corpus[0]
    out = tmp_path / "radar.log"
    write_candump(out, b.t, b.can_id, b.data, b.dlc)
    assert out.read_bytes() == CORPUS_LOG.read_bytes()


# --- raw SocketCAN records and the python-can live path ---------------------------------------


def _can_frame(can_id: int, data: bytes) -> bytes:
    return struct.pack("=IB3x8s", can_id, len(data), (data + bytes(8))[:8])


def test_frames_from_raw_keeps_the_eff_flag(corpus, conti):
    from agent.car.interfaces.socketcan import frames_from_raw

    base = corpus[0].take(slice(0, 400))
    recs, stamps, want_ids = [], [], []
    for i in range(len(base)):
        cid, pl = int(base.can_id[i]), bytes(base.data[i, : base.dlc[i]])
        t = float(base.t[i])
        for raw_id, key in ((cid, cid), (cid | EXT, cid | EXT), (0x18FEF100 | EXT, None)):
            if key is None and i % 20:
                continue
            recs.append(_can_frame(raw_id, pl))
            stamps.append(struct.pack("@qq", int(t), round((t % 1) * 1e9)))
            want_ids.append(raw_id)
    batch, errors = frames_from_raw(b"".join(recs), b"".join(stamps))
    assert errors == []
    assert batch.can_id.tolist() == want_ids
    ext = (batch.can_id & CAN_EFF_FLAG) != 0
    got, d = _decode(conti, batch)
    want, wd = _decode(conti, batch.take(~ext))
    assert wd.skips.total() == 0 and len(want) > 0
    _assert_same_detections(got, want)
    assert d.skips.as_dict() == {dec.R_UNKNOWN: int(ext.sum())}


def _collect(reader, n: int, q: queue.Queue) -> list[FrameBatch]:
    deadline = time.monotonic() + 5
    while reader.counts["frames"] < n and time.monotonic() < deadline:
        time.sleep(0.01)
    out = []
    while not q.empty():
        kind, b = q.get_nowait()
        assert kind == "frames"
        out.append(b)
    return out


def test_python_can_reader_filters_and_records_29bit_frames(request, conti, tmp_path):
    from agent.car.interfaces.socketcan import CanReader

    channel = f"pa-ext-{request.node.name}"
    q_radar, q_all = queue.Queue(), queue.Queue()
    radar = CanReader(channel, conti.can_ids(), q_radar, interface="virtual", batch_s=0.01)
    everything = CanReader(channel, None, q_all, interface="virtual", batch_s=0.01)  # record
    sent = [
        (0x60A, False, b"\x00\x00\x01\x10"),  # NofObjects 0
        (0x60A, True, b"\x05\x00\x02\x10"),  # another ECU's 29-bit 0x0000060A
        (0x18FEF100, True, b"\xff" * 8),
        (0x60A, False, b"\x00\x00\x02\x10"),
    ]
    for r in (radar, everything):
        r.start()
    try:
        assert radar.connected.wait(5) and everything.connected.wait(5)
        with can.Bus(interface="virtual", channel=channel) as tx:
            for ident, extended, data in sent:
                tx.send(can.Message(arbitration_id=ident, is_extended_id=extended, data=data))
        got_radar = _collect(radar, 2, q_radar)
        got_all = _collect(everything, 4, q_all)
    finally:
        for r in (radar, everything):
            r.stop()
            r.join(5)
    assert np.concatenate([b.can_id for b in got_radar]).tolist() == [0x60A, 0x60A]
    rec = FrameBatch.concat(got_all)
    assert rec.can_id.tolist() == [0x60A, 0x60A | EXT, 0x18FEF100 | EXT, 0x60A]
    # What `parkagent record` writes of it, and what a replay reads back.
    text = format_candump(rec.t, rec.can_id, rec.data, rec.dlc, iface="can0").decode()
    assert [ln.split()[2] for ln in text.splitlines()] == [
        "60A#00000110",
        "0000060A#05000210",
        "18FEF100#FFFFFFFFFFFFFFFF",
        "60A#00000210",
    ]
    path = tmp_path / "radar.log"
    path.write_text(text)
    back, _ = _read(path, fast=True)
    assert np.array_equal(back.can_id, rec.can_id)
    _det, d = _decode(conti, back)
    assert d.cycles == 2 and d.skips.as_dict() == {dec.R_UNKNOWN: 2}


# --- profiles: kernel filters and extended DBC messages ----------------------------------------

EXT_DBC = """VERSION ""
BU_: RADAR
BO_ 2147485194 TRACK_A_0: 8 RADAR
 SG_ LONG_DIST : 7|13@0+ (0.04,0) [0|327.64] "m" XXX
 SG_ LAT_DIST : 10|11@0- (0.04,0) [-40.96|40.92] "m" XXX
BO_ 1547 TRACK_A_1: 8 RADAR
 SG_ LONG_DIST : 7|13@0+ (0.04,0) [0|327.64] "m" XXX
 SG_ LAT_DIST : 10|11@0- (0.04,0) [-40.96|40.92] "m" XXX
"""  # TRACK_A_0: extended 0x0000060A (bit 31 set in DBC); TRACK_A_1: 11-bit 0x60B


def test_the_project_dbc_filters_11bit_frames_only(conti):
    from agent.car.interfaces.socketcan import CanReader

    ids = conti.can_ids()
    assert ids == [0x60A, 0x60B, 0x60C, 0x60D]
    r = CanReader("can0", ids, queue.Queue())
    assert r.filters == [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    assert all(k <= 0x7FF for k in conti.known_ids())  # no extended message in our DBC


def test_extended_dbc_messages_match_only_29bit_frames(tmp_path):
    from agent.car.interfaces.socketcan import CanReader

    p = tmp_path / "ext.dbc"
    p.write_text(EXT_DBC)
    opts = {"object_messages": ["TRACK_A_0", "TRACK_A_1"], "x_signal": "LONG_DIST",
            "y_signal": "LAT_DIST"}  # fmt: skip
    prof = load_profile(RadarProfileConfig(name="generic", dbc=str(p), options=opts), [0])
    assert prof.can_ids() == [0x60B, 0x60A | EXT]
    assert [m.layout.can_id for m in prof.objects] == [0x60A | EXT, 0x60B]
    r = CanReader("can0", prof.can_ids(), queue.Queue())
    assert r.filters == [
        {"can_id": 0x60B, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x60A, "can_mask": 0x1FFFFFFF, "extended": True},
    ]
    frames = prof.encode_cycle(0, 0, {"x_m": [10.0, 20.0], "y_m": [1.0, 2.0]})
    assert [c for c, _ in frames] == [0x60A | EXT, 0x60B]
    # The 11-bit 0x60A (the ARS408's status frame) on the same bus is not TRACK_A_0.
    t = [1.0, 1.0001, 1.0002, 1.2]
    ids = [0x60A, frames[0][0], frames[1][0], 0x7FF]
    b = FrameBatch.from_lists(t, ids, [frames[0][1], frames[0][1], frames[1][1], b""])
    out, d = _decode(prof, b)
    assert out.dist_long_m.tolist() == pytest.approx([10.0, 20.0])
    assert out.obj_id.tolist() == [0, 1] and out.t.tolist() == [1.0001, 1.0001]
    assert d.skips.as_dict() == {dec.R_UNKNOWN: 2}  # 11-bit 0x60A and 0x7FF
    # Shifted per sensor within the 29-bit ids; the flag stays.
    opts2 = {**opts, "sensor_id_shift": 16}
    two = load_profile(RadarProfileConfig(name="generic", dbc=str(p), options=opts2), [0, 1])
    assert two.can_ids() == [0x60B, 0x61B, 0x60A | EXT, 0x61A | EXT]


def test_frame_key_helpers():
    assert frame_key(0x60A, False) == 0x60A
    assert frame_key(0x60A, True) == 0x60A | EXT
    assert frame_key(0x800, False) == 0x800 | EXT  # no 11-bit frame has it
    assert split_key(0x60A | EXT) == (0x60A, True) and split_key(0x60A) == (0x60A, False)
    from agent.lab.harness.players import raw_can_id

    assert raw_can_id(np.uint32(0x60A | EXT)) == 0x60A | EXT
    assert raw_can_id(np.uint32(0x60A)) == 0x60A
    assert raw_can_id(0x18FEF100) == 0x18FEF100 | EXT
