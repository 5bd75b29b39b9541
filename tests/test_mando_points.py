"""CAN FD and point radars: the Hyundai/Kia (Mando) corner radar's point cycles from opendbc's
DBC, encoded here with cantools (the test's own encoder, not the simulator's): metadata frame,
five points a 64-byte frame, CRC-16 frame. The decoder's points, its CRC and cycle rules,
the CAN FD signals past the first 8 bytes, candump's ## lines through both readers, and the
SocketCAN canfd_frame records."""

from __future__ import annotations

import binascii
import shutil
import struct
from pathlib import Path

import cantools
import numpy as np
import pytest

from agent.car.can_frames import CAN_EFF_FLAG, FrameBatch
from agent.car.interfaces.socketcan import CAN_MTU, CANFD_MTU, frames_from_raw
from agent.car.io.candump import write_frames
from agent.car.io.canlog import read_can_log
from agent.car.radar import decoder as dec
from agent.car.radar.bitfields import MessageLayout
from agent.car.radar.decoder import BusDecoders, RadarDecoder
from agent.car.radar.detections import Detections
from agent.car.radar.profile import load_radars
from agent.model.errors import SkipCounter
from agent.model.vehicle import parse_vehicle

OPENDBC = Path(__file__).resolve().parent / "data" / "opendbc"
DBC = OPENDBC / "hyundai_kia_mando_corner_radar.dbc"
VEHICLE = """
[radar]
profile = "mando-corner"
dbc = "hyundai_kia_mando_corner_radar.dbc"
[[radar.sensors]]
id = 0
yaw_deg = 135.0
[[radar.sensors]]
id = 1
yaw_deg = -135.0
"""


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC), strict=False)


@pytest.fixture
def setup(tmp_path):
    shutil.copyfile(DBC, tmp_path / DBC.name)
    v = parse_vehicle(VEHICLE, tmp_path / "vehicle.toml")
    return load_radars(v.radar, v.sensors)


def _cycle(db, base: int, points: list[tuple[float, float, float]]) -> list[tuple[int, bytes]]:
    """One cycle of the group at ``base`` (0x100 or 0x200): (distance m, azimuth rad, range
    rate m/s) per point, encoded by cantools, the CRC over metadata and point frames."""
    meta = db.get_message_by_frame_id(base)
    pts = db.get_message_by_frame_id(base + 1)
    crc = db.get_message_by_frame_id(base + 4)
    zero = {s.name: max(0.0, s.minimum or 0.0) for s in meta.signals}
    frames = [(base, meta.encode({**zero, "RADAR_POINT_COUNT": len(points)}))]
    for k in range((len(points) + 4) // 5):
        vals = {s.name: 0 for s in pts.signals}
        vals.update({"MESSAGE_ID": k + 1, "LAYOUT_ID": 0})
        for j, (d, az, rv) in enumerate(points[5 * k : 5 * k + 5]):
            vals[f"POINT_{j + 1}_DISTANCE"] = d
            vals[f"POINT_{j + 1}_AZIMUTH"] = az
            vals[f"POINT_{j + 1}_REL_VELOCITY"] = rv
        frames.append((base + 1, pts.encode(vals)))
    c = binascii.crc_hqx(b"".join(p for _, p in frames), 0xFFFF)
    frames.append((base + 4, crc.encode({"CRC16": c})))
    return frames


def _batch(frames: list[tuple[float, int, bytes]], channel: str = "can0") -> FrameBatch:
    return FrameBatch.from_lists(
        [f[0] for f in frames], [f[1] for f in frames], [f[2] for f in frames], channel,
        [True] * len(frames),
    )  # fmt: skip


def _timed(cycles: list[list[tuple[int, bytes]]], t0: float = 10.0, period: float = 0.05):
    out = []
    for k, frames in enumerate(cycles):
        for i, (cid, p) in enumerate(frames):
            out.append((t0 + k * period + 0.0003 * i, cid, p))
    return out


def _points(rng: np.random.Generator, n: int) -> list[tuple[float, float, float]]:
    return [
        (float(d), float(a), float(v))
        for d, a, v in zip(
            rng.uniform(1, 60, n), rng.uniform(-1.2, 1.2, n), rng.uniform(-20, 20, n), strict=True
        )
    ]


def test_points_signals_past_8_bytes_equal_cantools(db):
    """Every signal of the 64-byte points frame (they lie at any bit up to 511) and of the
    metadata frame, on random payloads: our bit fields against cantools' decoding."""
    rng = np.random.default_rng(5)
    for name in ("RADAR_POINTS_0x101", "RADAR_POINTS_METADATA_0x100"):
        msg = db.get_message_by_name(name)
        lay = MessageLayout.from_message(msg)
        data = rng.integers(0, 256, (40, 64)).astype(np.uint8)
        ours = lay.decode(data)
        for i in range(len(data)):
            ref = msg.decode(bytes(data[i]), decode_choices=False)
            for sig, v in ref.items():
                assert ours[sig][i] == pytest.approx(v), (name, sig)
        if name == "RADAR_POINTS_0x101":  # every bit of a points frame is a signal
            assert (lay.pack_raw(lay.raw(data), len(data)) == data).all()


def test_point_cycles_decode_to_their_points(db, setup):
    rng = np.random.default_rng(1)
    want = {0: [], 1: []}
    cycles = []
    for k in range(6):
        for s, base in ((0, 0x100), (1, 0x200)):
            pts = _points(rng, [0, 1, 5, 7, 13, 65][k])  # empty, part frames, 13 full ones
            want[s].append(pts)
            cycles.append(_cycle(db, base, pts))
    batch = _batch(_timed(cycles))
    d = BusDecoders(setup)
    got = Detections.concat([d.push(batch), d.flush()])
    assert d.skips.total() == 0 and d.cycles == 12
    for s in (0, 1):
        mine = got.take(got.sensor == s)
        flat = [p for c in want[s] for p in c]
        assert len(mine) == len(flat) == 91  # the empty places of the last frames skipped
        d_m, a_m, v_m = (np.array(x) for x in zip(*flat, strict=True))
        assert np.hypot(mine.dist_long_m, mine.dist_lat_m) == pytest.approx(d_m, abs=1 / 128)
        az = np.arctan2(mine.dist_lat_m, mine.dist_long_m)
        assert az == pytest.approx(a_m, abs=1 / 1024)
        assert mine.range_rate_mps == pytest.approx(v_m, abs=1 / 64)
        assert np.isnan(mine.vrel_long_mps).all() and np.isnan(mine.tangential_mps).all()
        # point places: 0..n-1 within each cycle, in order
        assert mine.obj_id.tolist() == [i for c in want[s] for i in range(len(c))]
    # One frame at a time gives the same.
    d1 = BusDecoders(setup)
    one = [d1.push(batch.take(slice(i, i + 1))) for i in range(len(batch))] + [d1.flush()]
    one = Detections.concat(one)
    assert one.dist_long_m.tolist() == got.dist_long_m.tolist()
    assert one.t.tolist() == got.t.tolist()


def test_a_cycle_whose_crc_fails_is_dropped_and_counted(db, setup):
    rng = np.random.default_rng(2)
    cycles = [_cycle(db, 0x100, _points(rng, 8)) for _ in range(4)]
    cid, p = cycles[1][1]
    cycles[1][1] = (cid, p[:20] + bytes([p[20] ^ 0x10]) + p[21:])  # one bit on the bus
    cycles[2] = cycles[2][:-1]  # its CRC frame lost: the next metadata frame comes first
    d = RadarDecoder(setup.buses[0])
    got = Detections.concat([d.push(_batch(_timed(cycles))), d.flush()])
    assert len(got) == 16  # cycles 0 and 3
    assert d.skips.counts[dec.R_CRC] == 1 and d.skips.counts[dec.R_NO_CRC] == 1
    # A cycle whose CRC frame never comes is dropped at the timeout.
    late = _timed([_cycle(db, 0x100, _points(rng, 3))[:-1]]) + [(20.0, 0x7FF, b"")]
    d2 = RadarDecoder(d.profile)
    assert len(Detections.concat([d2.push(_batch(late)), d2.flush()])) == 0
    assert d2.skips.counts[dec.R_NO_CRC] == 1


def test_candump_fd_lines_through_both_readers(db, tmp_path):
    rng = np.random.default_rng(3)
    frames = _timed([_cycle(db, 0x100, _points(rng, 12)) for _ in range(30)])
    fd = _batch(frames, "can1")
    classic = FrameBatch.from_lists([fd.t[0] + 1e-4] * 20, [0x123] * 20, [b"\x01\x02"] * 20, "can0")
    both = FrameBatch.concat([fd, classic])
    both = both.take(np.argsort(both.t, kind="stable"))
    log = tmp_path / "fd.log"
    write_frames(log, both)
    text = log.read_text()
    assert " can1 101##1" in text and " can1 104##1" in text and " can0 123#0102" in text
    got = {}
    for fast in (True, False):
        skips = SkipCounter()
        got[fast] = FrameBatch.concat(list(read_can_log(log, skips, fast=fast)))
        assert skips.total() == 0
        b = got[fast]
        assert b.width == 64 and b.fd.sum() == len(fd)
        assert set(b.channels) == {"can0", "can1"}
        assert (b.channel_names()[b.fd] == "can1").all()
        assert b.dlc[b.fd & (b.can_id == 0x101)].tolist() == [64] * 90
        assert b.dlc[b.fd & (b.can_id == 0x104)].tolist() == [3] * 30
    for f in ("t", "can_id", "dlc", "data", "fd", "channel"):
        assert np.array_equal(getattr(got[True], f), getattr(got[False], f)), f
    assert np.array_equal(got[True].data[got[True].fd], fd.data)


def test_socketcan_canfd_frame_records(db):
    """struct canfd_frame (72 bytes) and struct can_frame (16) side by side, as a CAN FD
    socket hands them over, with the record sizes recvmmsg reports."""
    payload = _cycle(db, 0x100, [(5.0, 0.5, -3.0)] * 5)[1][1]
    fd_rec = struct.pack("<IBBBB", 0x101, 64, 0x01, 0, 0) + payload
    classic = struct.pack("<IB3x", 0x123 | CAN_EFF_FLAG, 2) + b"\x01\x02" + bytes(6)
    raw = fd_rec + classic + bytes(CANFD_MTU - CAN_MTU)
    stamps = struct.pack("@qqqq", 100, 500_000_000, 100, 600_000_000)
    sizes = bytes([CANFD_MTU, CAN_MTU])
    batch, errors = frames_from_raw(raw, stamps, CANFD_MTU, sizes, "can3")
    assert not errors and batch.channels == ("can3",)
    assert batch.fd.tolist() == [True, False]
    assert batch.dlc.tolist() == [64, 2]
    assert bytes(batch.data[0]) == payload
    assert bytes(batch.data[1, :2]) == b"\x01\x02" and not batch.data[1, 2:].any()
    assert batch.can_id.tolist() == [0x101, 0x123 | CAN_EFF_FLAG]
    assert batch.t.tolist() == pytest.approx([100.5, 100.6])


def test_the_mando_profile_refuses_what_does_not_fit(tmp_path):
    from agent.model.errors import InputError

    shutil.copyfile(DBC, tmp_path / DBC.name)
    three = VEHICLE + "[[radar.sensors]]\nid = 2\n"
    v = parse_vehicle(three, tmp_path / "vehicle.toml")
    with pytest.raises(InputError, match="3 sensors on one bus but .* has 2 point groups"):
        load_radars(v.radar, v.sensors)
    bad = VEHICLE.replace('dbc = "', 'sensor_of_message = { RADAR_POINTS_0x301 = 0 }\ndbc = "')
    v = parse_vehicle(bad, tmp_path / "vehicle.toml")
    with pytest.raises(InputError, match="RADAR_POINTS_0x301"):
        load_radars(v.radar, v.sensors)
