"""29-bit frames with the radar's ids on real SocketCAN: the daemon's reader (kernel filters
from the profile, the raw recvmsg loop) never hands them over as radar frames, and the
unfiltered reader of `parkagent record` keeps them as 29-bit frames (CAN_EFF_FLAG), which
the candump writer writes with 8 hex digits.

The first 300 frames of the real ARS408 recording are sent onto vcan0, each followed by its
29-bit twin (the same number, the same payload), with J1939-style frames in between."""

from __future__ import annotations

import errno
import queue
import socket
import struct
import time

import numpy as np
import pytest

from agent.car.can_frames import CAN_EFF_FLAG, FrameBatch
from agent.car.interfaces.socketcan import CanReader
from agent.car.io.candump import format_candump
from agent.car.io.canlog import read_can_log
from agent.car.radar.decoder import R_UNKNOWN, RadarDecoder
from agent.car.radar.detections import Detections
from agent.car.radar.profile import load_profile
from agent.model.errors import SkipCounter
from agent.model.vehicle import RadarProfileConfig

pytestmark = pytest.mark.vcan
N_FRAMES = 300
J1939 = 0x18FEF100
FIELDS = ("sensor", "obj_id", "dist_long_m", "dist_lat_m", "vrel_long_mps", "rcs_dbsm")


def _send(iface: str, records: list[bytes]) -> None:
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
        s.bind((iface,))
        for rec in records:
            for _ in range(1000):
                try:
                    s.send(rec)
                    break
                except OSError as e:  # the socket's send queue is full: let it drain
                    if e.errno != errno.ENOBUFS:
                        raise
                    time.sleep(0.001)
            else:
                raise AssertionError("vcan would not take a frame")


def _drain(q: queue.Queue) -> FrameBatch:
    out = []
    while not q.empty():
        kind, b = q.get_nowait()
        assert kind == "frames"
        out.append(b)
    return FrameBatch.concat(out)


def _decode(profile, batch: FrameBatch) -> tuple[Detections, RadarDecoder]:
    d = RadarDecoder(profile)
    return Detections.concat([d.push(batch), d.flush()]), d


def test_29bit_frames_with_radar_ids_are_not_radar_frames(vcan, ars408_candump):
    profile = load_profile(RadarProfileConfig(), [0])
    base = FrameBatch.concat(list(read_can_log(ars408_candump, SkipCounter(), fast=True)))
    base = base.take(slice(0, N_FRAMES))
    records, keys = [], []
    for i in range(len(base)):
        cid, dlc = int(base.can_id[i]), int(base.dlc[i])
        payload = bytes(base.data[i])
        for raw_id in (cid, cid | CAN_EFF_FLAG) + ((J1939 | CAN_EFF_FLAG,) if i % 10 == 0 else ()):
            records.append(struct.pack("=IB3x8s", raw_id, dlc, payload))
            keys.append(raw_id)
    n_radar = int(np.isin(base.can_id, profile.can_ids()).sum())

    q_radar: queue.Queue = queue.Queue()
    q_all: queue.Queue = queue.Queue()
    radar = CanReader(vcan, profile.can_ids(), q_radar)  # the daemon's reader
    everything = CanReader(vcan, None, q_all)  # `parkagent record`'s reader
    readers = (radar, everything)
    for r in readers:
        r.start()
    try:
        for r in readers:
            assert r.connected.wait(30), r.last_error
        _send(vcan, records)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (
            radar.counts["frames"] < n_radar or everything.counts["frames"] < len(records)
        ):
            time.sleep(0.05)
        time.sleep(0.3)  # nothing more may come (a 29-bit frame let through would)
    finally:
        for r in readers:
            r.stop()
        for r in readers:
            r.join(10)
    for r in readers:
        assert r.counts["socket_drops"] == 0, dict(r.counts)

    got = _drain(q_radar)
    want_ids = base.can_id[np.isin(base.can_id, profile.can_ids())]
    assert got.can_id.tolist() == want_ids.tolist()  # the kernel filters took every twin out
    det, d = _decode(profile, got)
    want, wd = _decode(profile, base)
    assert len(det) == len(want) > 0 and d.cycles == wd.cycles
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(det, name), getattr(want, name), err_msg=name)

    rec = _drain(q_all)
    assert rec.can_id.tolist() == keys  # 29-bit frames keep CAN_EFF_FLAG
    lines = format_candump(rec.t, rec.can_id, rec.data, rec.dlc, iface=vcan).decode().splitlines()
    ids = [ln.split()[2].split("#")[0] for ln in lines]
    assert ids[:3] == [f"{int(base.can_id[0]):03X}", f"{int(base.can_id[0]):08X}", "18FEF100"]
    assert [len(x) == 8 for x in ids] == [bool(k & CAN_EFF_FLAG) for k in keys]
    # Decoding the whole recording of the bus: the twins are unknown ids, skipped.
    all_det, all_d = _decode(profile, rec)
    assert len(all_det) == len(want)
    assert all_d.skips.as_dict() == {R_UNKNOWN: len(keys) - len(base)}
