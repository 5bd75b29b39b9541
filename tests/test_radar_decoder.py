"""Radar decoding: bitfields, profiles and cycle assembly, on the real ARS408 recording."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import cantools
import numpy as np
import pytest

from agent.car.can_frames import FrameBatch
from agent.car.io.canlog import read_can_log
from agent.car.radar import decoder as dec
from agent.car.radar.bitfields import BitField, MessageLayout
from agent.car.radar.decoder import RadarDecoder
from agent.car.radar.detections import Detections
from agent.car.radar.profile import (
    PROB_OF_EXIST_VALUE,
    default_dbc_path,
    load_profile,
    prob_exist_from_class,
    prob_exist_to_class,
)
from agent.model.errors import InputError, SkipCounter
from agent.model.vehicle import RadarProfileConfig

DATA = Path(__file__).resolve().parent / "data"
CORPUS_LOG = DATA / "ars408" / "candump.log"


@pytest.fixture(scope="module")
def frames() -> FrameBatch:
    skips = SkipCounter()
    b = FrameBatch.concat(list(read_can_log(CORPUS_LOG, skips, fast=True)))
    assert skips.total() == 0 and len(b) == 24878
    return b


@pytest.fixture(scope="module")
def conti():
    return load_profile(RadarProfileConfig(), [0])


def _decode_all(
    profile, batch: FrameBatch, record: bool = False
) -> tuple[Detections, RadarDecoder]:
    d = RadarDecoder(profile, record_cycles=record)
    out = Detections.concat([d.push(batch), d.flush()])
    return out, d


def _assert_same(a: Detections, b: Detections) -> None:
    assert len(a) == len(b)
    for f in fields(Detections):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.dtype == y.dtype, f.name
        assert np.array_equal(x, y, equal_nan=True), f.name


def _by_hand(lines: list[str]):
    """The recording decoded with plain bit arithmetic from docs/formats.md §1 (CAN protocol)."""
    cycles = []  # [t, nof, n_general]
    objects = []  # (t, ID, DistLong, DistLat, VrelLong, VrelLat, DynProp, RCS, cycle index)
    prob = {}  # (cycle index, ID) -> ProbOfExist class
    for line in lines:
        ts, _, frame = line.split()
        cid, hexdata = frame.split("#")
        b = bytes.fromhex(hexdata)
        cid = int(cid, 16)
        t = float(ts[1:-1])
        if cid == 0x60A:
            cycles.append([t, b[0], 0])  # NofObjects: start bit 7, 8 bits = byte 0
        elif cid == 0x60B:
            cycles[-1][2] += 1
            objects.append(
                (
                    cycles[-1][0],
                    b[0],
                    ((b[1] << 5) | (b[2] >> 3)) * 0.2 - 500,  # 15|13
                    (((b[2] & 0x07) << 8) | b[3]) * 0.2 - 204.6,  # 18|11
                    ((b[4] << 2) | (b[5] >> 6)) * 0.25 - 128,  # 39|10
                    (((b[5] & 0x3F) << 3) | (b[6] >> 5)) * 0.25 - 64,  # 45|9
                    b[6] & 0x07,  # 50|3
                    b[7] * 0.5 - 64,  # 63|8
                    len(cycles) - 1,
                )
            )
        elif cid == 0x60C:
            prob.setdefault((len(cycles) - 1, b[0]), b[6] >> 5)  # ProbOfExist 55|3
    return cycles, objects, prob


# --- bitfields ------------------------------------------------------------------------------


def test_bitfields_equal_cantools_on_every_corpus_frame(frames, conti):
    db = conti.db
    for cid in np.unique(frames.can_id).tolist():
        msg = db.get_message_by_frame_id(cid)
        lay = MessageLayout.from_message(msg)
        sel = frames.can_id == cid
        data, dlc = frames.data[sel], frames.dlc[sel]
        ours = lay.decode(data)
        for i in range(len(data)):
            ref = msg.decode(bytes(data[i, : dlc[i]]), decode_choices=False)
            for name, v in ref.items():
                assert ours[name][i] == pytest.approx(v, abs=1e-9), (msg.name, name, i)
        # Packing the raw values gives back the payload bytes the signals cover.
        n = lay.min_dlc
        assert np.array_equal(lay.pack_raw(lay.raw(data))[:, :n], data[:, :n])


MIXED_DBC = """VERSION ""
BU_: X
BO_ 291 M: 8 X
 SG_ a : 0|12@1- (0.5,1) [-1023|1024.5] "" X
 SG_ b : 13|7@1+ (1,0) [0|127] "" X
 SG_ c : 39|11@0- (0.1,0) [-102.4|102.3] "" X
 SG_ d : 44|4@0+ (1,0) [0|15] "" X
 SG_ e : 48|16@1- (1,0) [-32768|32767] "" X
"""


def test_bitfields_little_endian_and_signed_against_cantools():
    msg = cantools.database.load_string(MIXED_DBC, database_format="dbc").get_message_by_name("M")
    lay = MessageLayout.from_message(msg)
    rng = np.random.default_rng(7)
    data = rng.integers(0, 256, (500, 8), dtype=np.uint8)
    ours = lay.decode(data)
    raw = lay.raw(data)
    assert (raw["a"] < 0).any() and (raw["c"] < 0).any() and (raw["e"] < 0).any()
    for i in range(len(data)):
        ref = msg.decode(bytes(data[i]), decode_choices=False)
        for name, v in ref.items():
            assert ours[name][i] == pytest.approx(v), (name, i)
    packed = lay.pack_raw(raw)
    for i in range(50):
        ref = msg.encode({k: int(raw[k][i]) for k in raw}, scaling=False, strict=True)
        assert bytes(packed[i]) == ref
    # Physical packing rounds and clips into the signal's range.
    f = BitField("x", 7, 8, big_endian=True, scale=0.5, offset=-10, minimum=-10, maximum=100)
    assert f.to_raw(np.array([-20.0, -9.74, 1000.0])).tolist() == [0, 1, 220]  # max 100


# --- the real recording ---------------------------------------------------------------------


def test_corpus_cycles_and_objects_by_hand(frames, conti):
    lines = CORPUS_LOG.read_text(encoding="ascii").splitlines()
    cycles, objects, prob = _by_hand(lines)
    det, d = _decode_all(conti, frames, record=True)
    assert d.skips.total() == 0
    assert d.cycles == len(cycles) == 2001
    # Every status's NofObjects equals the Obj_1_General frames of its cycle, all through.
    rec = np.concatenate(d.cycle_records)
    assert np.array_equal(rec[:, 3], rec[:, 4])
    assert np.array_equal(rec[:, 3], [c[1] for c in cycles])
    assert np.array_equal(rec[:, 0], [c[0] for c in cycles])
    assert all(c[1] == c[2] for c in cycles)
    # Detection values equal the hand arithmetic, object for object, in order.
    o = np.array(objects)
    assert len(det) == len(o) == 5609
    assert np.array_equal(det.t, o[:, 0])  # the Obj_0_Status frame's receive time
    assert np.array_equal(det.obj_id, o[:, 1].astype(np.int16))
    for col, k in (("dist_long_m", 2), ("dist_lat_m", 3), ("vrel_long_mps", 4)):
        assert np.allclose(getattr(det, col), o[:, k], atol=1e-9), col
    assert np.allclose(det.vrel_lat_mps, o[:, 5], atol=1e-9)
    assert np.array_equal(det.dyn_prop, o[:, 6].astype(np.int8))
    assert np.allclose(det.rcs_dbsm, o[:, 7], atol=1e-9)
    assert (det.sensor == 0).all()
    expect_p = [
        PROB_OF_EXIST_VALUE[prob[(int(c), int(i))]] for c, i in zip(o[:, 8], o[:, 1], strict=True)
    ]
    assert np.array_equal(det.prob_exist, expect_p)
    # The recording is a radar standing still: mostly stationary objects, a few far away.
    assert (det.dyn_prop == 1).mean() > 0.8


def test_batch_size_does_not_change_the_result(frames, conti):
    whole, d0 = _decode_all(conti, frames)
    rng = np.random.default_rng(1)
    cuts = np.cumsum(rng.integers(1, 40, 3000))
    cuts = cuts[cuts < len(frames)]
    d = RadarDecoder(conti)
    parts = [
        d.push(frames.take(slice(a, b)))
        for a, b in zip([0, *cuts], [*cuts, len(frames)], strict=True)
    ]
    _assert_same(Detections.concat([*parts, d.flush()]), whole)
    assert d.cycles == d0.cycles
    # One frame at a time (what a live source does), over the first 4000 frames.
    head = frames.take(slice(0, 4000))
    ref, dref = _decode_all(conti, head)
    d1 = RadarDecoder(conti)
    got = [d1.push(head.take(slice(i, i + 1))) for i in range(len(head))]
    # A cycle is emitted as soon as the next status frame arrives, not only at the end.
    assert sum(len(g) for g in got) == len(ref) - int((ref.t == ref.t.max()).sum())
    _assert_same(Detections.concat([*got, d1.flush()]), ref)
    assert d1.cycles == dref.cycles


# --- damaged input --------------------------------------------------------------------------


def _with(frames: FrameBatch, insert: dict[int, tuple[float, int, bytes]], drop=()) -> FrameBatch:
    """The frames with extra frames inserted before the given indices, and some dropped."""
    t, ids, pl = frames.t.tolist(), frames.can_id.tolist(), []
    for i in range(len(frames)):
        pl.append(bytes(frames.data[i, : frames.dlc[i]]))
    rows = []
    for i in range(len(frames)):
        if i in insert:
            rows.append(insert[i])
        if i not in drop:
            rows.append((t[i], ids[i], pl[i]))
    return FrameBatch.from_lists([r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows])


def test_unknown_ids_other_sensors_and_short_frames(frames, conti):
    head = frames.take(slice(0, 3000))
    ref, _ = _decode_all(conti, head)
    i_gen = int(np.flatnonzero(head.can_id == 0x60B)[40])
    bad = _with(
        head,
        {
            10: (head.t[10], 0x123, b"\x00"),  # not in the DBC
            20: (head.t[20], 0x7FF, b""),
            30: (head.t[30], 0x61B, bytes(8)),  # sensor 1's General: not in the vehicle file
        },
    )
    out, d = _decode_all(conti, bad)
    assert d.skips.counts[dec.R_UNKNOWN] == 2
    assert d.skips.counts[dec.R_OTHER_SENSOR] == 1
    assert "id=0x123" in d.skips.examples[dec.R_UNKNOWN][0]
    _assert_same(out, ref)  # nothing else changed
    # A General frame cut to 5 bytes: counted, and its cycle is short (its object is lost,
    # the cycle's other objects are kept).
    pl = [bytes(bad.data[i, : bad.dlc[i]]) for i in range(len(bad))]
    j = int(np.flatnonzero(bad.can_id == 0x60B)[40])
    pl[j] = pl[j][:5]
    cut = FrameBatch.from_lists(bad.t.tolist(), bad.can_id.tolist(), pl)
    out2, d2 = _decode_all(conti, cut)
    assert d2.skips.counts[dec.R_DLC] == 1
    assert d2.skips.counts[dec.R_SHORT] == 1
    assert len(out2) == len(ref) - 1
    # Exactly that object is missing: (its cycle's status time, its ID).
    t_status = head.t[:i_gen][head.can_id[:i_gen] == 0x60A][-1]
    missing = set(zip(ref.t.tolist(), ref.obj_id.tolist(), strict=True)) - set(
        zip(out2.t.tolist(), out2.obj_id.tolist(), strict=True)
    )
    assert missing == {(t_status, int(head.data[i_gen, 0]))}


def test_missing_status_frames(frames, conti):
    head = frames.take(slice(0, 3000))
    ref, dref = _decode_all(conti, head, record=True)
    status = np.flatnonzero(head.can_id == 0x60A)
    rec = np.concatenate(dref.cycle_records)
    # Drop the status of a cycle with objects: the previous cycle gets its Generals too.
    k = int(np.flatnonzero(rec[:, 3] > 0)[5])
    assert k > 0
    out, d = _decode_all(conti, _with(head, {}, drop={int(status[k])}))
    assert d.cycles == dref.cycles - 1
    assert d.skips.counts[dec.R_LONG] == 1  # extras dropped: they belong to a later time
    assert len(out) == len(ref) - int(rec[k, 3])
    assert dec.R_UNMATCHED[2] in d.skips.counts  # their Quality frames have no object left
    # Drop the very first status: the frames before the next status have no cycle.
    out, d = _decode_all(conti, _with(head, {}, drop={int(status[0])}))
    first_gen = int(((head.can_id == 0x60B) & (np.arange(len(head)) < status[1])).sum())
    assert d.skips.counts[dec.R_NO_CYCLE] == 3 * first_gen  # General + Quality + Extended
    assert len(out) == len(ref) - int(rec[0, 3])


def test_timeout_closes_a_silent_sensors_cycle(conti):
    frames = conti.encode_cycle(0, 1, {"DistLong": [5.0, 6.0], "DistLat": [1.0, -1.0]})
    t = [100.0, 100.001, 100.002]
    # Then only vehicle-speed frames, the last one 1 s later, then a late General.
    t += [100.1, 101.0, 101.001]
    ids = [f[0] for f in frames] + [0x300, 0x300, 0x60B]
    pl = [f[1] for f in frames] + [b"\x00\x01", b"\x00\x01", frames[1][1]]
    d = RadarDecoder(conti)
    outs = [
        d.push(FrameBatch.from_lists([a], [b], [c])) for a, b, c in zip(t, ids, pl, strict=True)
    ]
    assert [len(o) for o in outs] == [0, 0, 0, 0, 2, 0]  # closed by the frame at 101.0
    assert outs[4].t.tolist() == [100.0, 100.0]
    assert d.skips.counts[dec.R_LATE] == 1
    assert len(d.flush()) == 0 and d.cycles == 1
    # The same frames in one batch: same detections, same counts.
    whole, d2 = _decode_all(conti, FrameBatch.from_lists(t, ids, pl))
    _assert_same(whole, outs[4])
    assert d2.skips.as_dict() == d.skips.as_dict() and d2.cycles == 1


def test_clock_step_back_loses_no_cycle(frames, conti):
    head = frames.take(slice(0, 3000))
    ref, dref = _decode_all(conti, head)
    twice = FrameBatch.concat([head, head])  # the host clock jumps back by about 18 s
    out, d = _decode_all(conti, twice)
    assert d.skips.total() == 0 and d.cycles == 2 * dref.cycles
    _assert_same(out, Detections.concat([ref, ref]))
    d1 = RadarDecoder(conti)
    got = [d1.push(twice.take(slice(i, i + 7))) for i in range(0, len(twice), 7)]
    _assert_same(Detections.concat([*got, d1.flush()]), out)


def test_random_frame_soup_gives_the_same_result_in_any_batching():
    """Statuses, objects of two sensors, short frames, unknown ids and clock jumps at random:
    one batch, single frames and random cuts give the same detections and skip counts."""
    prof = load_profile(RadarProfileConfig(), [0, 1])
    rng = np.random.default_rng(0)
    ids = [0x60A, 0x60B, 0x60C, 0x60D, 0x61A, 0x61B, 0x61C, 0x300, 0x123, 0x62B]
    p_id = [0.08, 0.3, 0.15, 0.1, 0.05, 0.15, 0.05, 0.05, 0.02, 0.05]
    total_skips = 0
    for _ in range(60):
        n = int(rng.integers(1, 250))
        steps = rng.choice([0.001, 0.01, 0.3, 0.7, -0.8], n, p=[0.7, 0.2, 0.05, 0.03, 0.02])
        data = rng.integers(0, 256, (n, 8)).astype(np.uint8)
        data[:, 0] = rng.integers(0, 5, n)  # few object IDs and NofObjects: joins happen
        b = FrameBatch(
            t=100 + np.cumsum(steps),
            can_id=rng.choice(ids, n, p=p_id).astype(np.uint32),
            dlc=np.where(rng.random(n) < 0.03, 3, 8).astype(np.uint8),
            data=data,
        )
        ref, dref = _decode_all(prof, b)
        total_skips += dref.skips.total()
        cuts = sorted(set(rng.integers(1, max(n, 2), 5).tolist()) - {n}) if n > 1 else []
        for edges in ([*range(n + 1)], [0, *cuts, n]):
            d = RadarDecoder(prof)
            parts = [
                d.push(b.take(slice(x, y))) for x, y in zip(edges[:-1], edges[1:], strict=True)
            ]
            _assert_same(Detections.concat([*parts, d.flush()]), ref)
            assert d.skips.as_dict() == dref.skips.as_dict() and d.cycles == dref.cycles
    assert total_skips > 0  # the soup did exercise the damaged-input paths


# --- encoder --------------------------------------------------------------------------------


def test_encode_cycle_round_trips_through_cantools_and_decoder():
    prof = load_profile(RadarProfileConfig(), [0, 3])
    rng = np.random.default_rng(3)
    n = 12
    obj = {
        "obj_id": np.arange(10, 10 + n),
        "dist_long_m": rng.uniform(-5, 60, n),
        "dist_lat_m": rng.uniform(-20, 20, n),
        "vrel_long_mps": rng.uniform(-10, 10, n),
        "vrel_lat_mps": rng.uniform(-3, 3, n),
        "dyn_prop": rng.integers(0, 8, n),
        "rcs_dbsm": rng.uniform(-10, 30, n),
        "prob_exist": rng.uniform(0, 1, n),
        "Class": rng.integers(0, 7, n),
        "Length": rng.uniform(0, 6, n),
    }
    fr0 = prof.encode_cycle(0, 65537, obj)
    fr3 = prof.encode_cycle(3, 7, {"DistLong": [1.0], "DistLat": [2.0]})
    assert [cid for cid, _ in fr0] == [0x60A] + [0x60B] * n + [0x60C] * n + [0x60D] * n
    assert [cid for cid, _ in fr3] == [0x63A, 0x63B]  # no quality/extended fields given
    db = prof.db
    st = db.decode_message(0x60A, fr0[0][1])
    assert st["NofObjects"] == n and st["MeasCounter"] == 1
    for i in range(n):
        g = db.decode_message(0x60B, fr0[1 + i][1], decode_choices=False)
        assert g["ID"] == 10 + i
        assert g["DistLong"] == pytest.approx(obj["dist_long_m"][i], abs=0.1 + 1e-9)
        assert g["DistLat"] == pytest.approx(obj["dist_lat_m"][i], abs=0.1 + 1e-9)
        assert g["VrelLong"] == pytest.approx(obj["vrel_long_mps"][i], abs=0.125 + 1e-9)
        assert g["DynProp"] == obj["dyn_prop"][i]
        assert g["RCS"] == pytest.approx(obj["rcs_dbsm"][i], abs=0.25 + 1e-9)
        q = db.decode_message(0x60C, fr0[1 + n + i][1], decode_choices=False)
        assert q["ProbOfExist"] == prob_exist_to_class(obj["prob_exist"][i])
        e = db.decode_message(0x60D, fr0[1 + 2 * n + i][1], decode_choices=False)
        assert e["Class"] == obj["Class"][i] and e["ArelLong"] == pytest.approx(0.0)
    # Interleave both sensors' cycles on one bus and decode.
    seq = [fr0[0], fr3[0], *fr0[1:5], fr3[1], *fr0[5:]]
    seq += prof.encode_cycle(0, 2, {"DistLong": [], "DistLat": []})  # closes sensor 0
    seq += prof.encode_cycle(3, 8, {"DistLong": [], "DistLat": []})
    b = FrameBatch.from_lists(list(np.arange(len(seq)) * 1e-3 + 50), *zip(*seq, strict=True))
    out, d = _decode_all(prof, b)
    assert d.skips.total() == 0 and d.cycles == 4
    s0 = out.take(out.sensor == 0)
    assert len(s0) == n and (s0.t == 50.0).all()
    assert np.allclose(s0.dist_long_m, obj["dist_long_m"], atol=0.1 + 1e-9)
    assert np.allclose(s0.dist_lat_m, obj["dist_lat_m"], atol=0.1 + 1e-9)
    assert np.array_equal(s0.dyn_prop, obj["dyn_prop"].astype(np.int8))
    assert np.array_equal(
        s0.prob_exist, prob_exist_from_class(prob_exist_to_class(obj["prob_exist"]))
    )
    s3 = out.take(out.sensor == 3)
    assert s3.dist_long_m.tolist() == [1.0] and np.isnan(s3.prob_exist).all()
    assert s3.t.tolist() == [0.001 + 50]


def test_prob_exist_classes():
    expect = [0, 0.125, 0.375, 0.625, 0.825, 0.945, 0.9945, 0.9995]
    assert PROB_OF_EXIST_VALUE.tolist() == pytest.approx(expect, abs=1e-12)
    assert prob_exist_to_class(PROB_OF_EXIST_VALUE).tolist() == list(range(8))
    assert prob_exist_to_class(np.array([0.0, 0.2499, 0.25, 0.99, 1.0])).tolist() == [0, 1, 2, 6, 7]


# --- profiles -------------------------------------------------------------------------------

GENERIC_DBC = """VERSION ""
BU_: RADAR
BO_ 528 TRACK_A_0: 8 RADAR
 SG_ LONG_DIST : 7|13@0+ (0.04,0) [0|327.64] "m" XXX
 SG_ LAT_DIST : 10|11@0- (0.04,0) [-40.96|40.92] "m" XXX
 SG_ REL_SPEED : 40|16@1- (0.025,0) [-819.2|819.175] "m/s" XXX
 SG_ VALID : 63|1@0+ (1,0) [0|1] "" XXX
BO_ 529 TRACK_A_1: 8 RADAR
 SG_ LONG_DIST : 7|13@0+ (0.04,0) [0|327.64] "m" XXX
 SG_ LAT_DIST : 10|11@0- (0.04,0) [-40.96|40.92] "m" XXX
 SG_ REL_SPEED : 40|16@1- (0.025,0) [-819.2|819.175] "m/s" XXX
 SG_ VALID : 63|1@0+ (1,0) [0|1] "" XXX
BO_ 530 TRACK_A_2: 8 RADAR
 SG_ LONG_DIST : 7|13@0+ (0.04,0) [0|327.64] "m" XXX
 SG_ LAT_DIST : 10|11@0- (0.04,0) [-40.96|40.92] "m" XXX
 SG_ REL_SPEED : 40|16@1- (0.025,0) [-819.2|819.175] "m/s" XXX
 SG_ VALID : 63|1@0+ (1,0) [0|1] "" XXX
"""


def _generic(tmp_path, **extra):
    p = tmp_path / "toy.dbc"
    p.write_text(GENERIC_DBC)
    opts = {
        "object_messages": "TRACK_A_\\d+",
        "x_signal": "LONG_DIST",
        "y_signal": "LAT_DIST",
        "y_positive": "right",
        "vx_signal": "REL_SPEED",
        "vy_signal": "REL_SPEED",
        "valid_signal": "VALID",
    }
    opts.update(extra)
    return load_profile(RadarProfileConfig(name="generic", dbc=str(p), options=opts), [2])


def test_generic_profile_cycles_by_time_gap(tmp_path):
    prof = _generic(tmp_path)
    assert prof.can_ids() == [528, 529, 530]
    db = cantools.database.load_file(str(tmp_path / "toy.dbc"))
    c1 = prof.encode_cycle(2, 0, {"x_m": [10.0, 20.0], "y_m": [1.0, -2.0]})
    assert len(c1) == 3  # the third slot is sent empty (VALID = 0)
    assert db.decode_message(528, c1[0][1])["LAT_DIST"] == pytest.approx(-1.0)  # right-positive
    assert db.decode_message(530, c1[2][1])["VALID"] == 0
    c2 = prof.encode_cycle(2, 0, {"x_m": [30.0], "y_m": [3.0]})
    t = [1.000, 1.001, 1.002, 1.050, 1.051, 1.052, 1.200]
    ids = [c[0] for c in c1 + c2] + [0x7FF]
    pl = [c[1] for c in c1 + c2] + [b""]
    b = FrameBatch.from_lists(t, ids, pl)
    d = RadarDecoder(prof)
    first = d.push(b.take(slice(0, 4)))  # the frame at 1.050 ends the first burst
    assert first.dist_long_m.tolist() == pytest.approx([10.0, 20.0])
    assert first.dist_lat_m.tolist() == pytest.approx([1.0, -2.0])  # back to left-positive
    assert first.t.tolist() == [1.0, 1.0] and first.obj_id.tolist() == [0, 1]
    assert (first.sensor == 2).all() and (first.dyn_prop == dec.DYNPROP_UNKNOWN).all()
    rest = Detections.concat([d.push(b.take(slice(4, None))), d.flush()])
    assert rest.t.tolist() == [1.050] and rest.dist_long_m.tolist() == pytest.approx([30.0])
    assert d.cycles == 2
    assert d.skips.counts[dec.R_UNKNOWN] == 1
    # Same result in one batch and frame by frame.
    whole, _ = _decode_all(prof, b)
    d1 = RadarDecoder(prof)
    single = [d1.push(b.take(slice(i, i + 1))) for i in range(len(b))] + [d1.flush()]
    _assert_same(Detections.concat(single), whole)
    _assert_same(whole, Detections.concat([first, rest]))


def test_generic_polar_profile(tmp_path):
    p = tmp_path / "polar.dbc"
    p.write_text(
        'VERSION ""\nBU_: R\nBO_ 1280 TRACK_1: 8 R\n'
        ' SG_ ANGLE : 12|10@0- (0.1,0) [-51.2|51.1] "deg" X\n'
        ' SG_ RANGE : 18|11@0+ (0.1,0) [0|204.7] "m" X\n'
        ' SG_ STATUS : 7|3@0+ (1,0) [0|7] "" X\n'
    )
    opts = {
        "object_messages": ["TRACK_1"],
        "range_signal": "RANGE",
        "azimuth_signal": "ANGLE",
        "valid_signal": "STATUS",
        "invalid_values": [0],
    }
    prof = load_profile(RadarProfileConfig("generic", str(p), opts), [0])
    frames = prof.encode_cycle(0, 0, {"x_m": [10.0], "y_m": [10.0]})
    b = FrameBatch.from_lists([5.0], [frames[0][0]], [frames[0][1]])
    out, _ = _decode_all(prof, b)
    assert out.dist_long_m[0] == pytest.approx(10.0, abs=0.1)
    assert out.dist_lat_m[0] == pytest.approx(10.0, abs=0.1)


def test_profile_errors(tmp_path):
    with pytest.raises(InputError, match="unknown radar profile"):
        load_profile(RadarProfileConfig(name="bosch"), [0])
    with pytest.raises(InputError, match="unknown option"):
        load_profile(RadarProfileConfig(options={"x_signal": "A"}), [0])
    with pytest.raises(InputError, match="no such file"):
        load_profile(RadarProfileConfig(dbc=str(tmp_path / "none.dbc")), [0])
    with pytest.raises(InputError, match="needs a 'dbc'"):
        load_profile(RadarProfileConfig(name="generic"), [0])
    with pytest.raises(InputError, match="x_signal"):
        _generic(tmp_path, x_signal=None)
    with pytest.raises(InputError, match="sensors 0, 1 on one bus"):
        p = tmp_path / "toy.dbc"
        load_profile(
            RadarProfileConfig(
                "generic", str(p), {"object_messages": ["TRACK_A_0"], "x_signal": "LONG_DIST",
                                    "y_signal": "LAT_DIST"}
            ),
            [0, 1],
        )  # fmt: skip
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a dbc")
    with pytest.raises(InputError):
        load_profile(RadarProfileConfig(dbc=str(bad)), [0])


def test_conti_profile_ids_and_shifted_generic(tmp_path, conti):
    assert default_dbc_path().is_file()
    assert conti.can_ids() == [0x60A, 0x60B, 0x60C, 0x60D]
    prof = load_profile(RadarProfileConfig(), [1, 7])
    assert prof.can_ids() == [0x61A, 0x61B, 0x61C, 0x61D, 0x67A, 0x67B, 0x67C, 0x67D]
    shifted = _generic(tmp_path, sensor_id_shift=16, object_messages=["TRACK_A_0"])
    assert shifted.can_ids() == [528 + 32]  # sensor 2
