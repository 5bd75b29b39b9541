"""The live readers' host-testable parts: raw SocketCAN records -> FrameBatch (what the
fast receive loop hands over), the python-can path on a virtual bus (kernel-style filters,
error frames counted, a full inbox never blocks the reader), and the serial reader's
behaviour when the consumer stops. Real SocketCAN is tested in tests/vcan/."""

import contextlib
import os
import queue
import struct
import time

import can
import numpy as np
import pytest

from agent.car.interfaces.serialgps import SerialGpsReader
from agent.car.interfaces.socketcan import (
    CAN_EFF_FLAG,
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    CanReader,
    classify_error_frame,
    frames_from_raw,
)


def can_frame(can_id: int, data: bytes, dlc: int | None = None, garbage: bytes = b"") -> bytes:
    # struct can_frame: u32 id (with flags), u8 len, 3 pad, 8 data. The kernel may leave
    # old bytes past len: `garbage` fills them.
    payload = (data + garbage + bytes(8))[:8]
    return struct.pack("=IB3x8s", can_id, len(data) if dlc is None else dlc, payload)


def stamp(t: float) -> bytes:
    return struct.pack("@qq", int(t), round((t % 1) * 1e9))


def test_raw_records_become_a_frame_batch():
    recs = [
        (can_frame(0x60A, b"\x01\x02\x03\x04", garbage=b"\xff\xff"), 1700000000.25),
        (can_frame(0x12345678 | CAN_EFF_FLAG, b"\xaa"), 1700000000.5),
        (can_frame(0x60B | CAN_RTR_FLAG, b""), 1700000000.75),  # remote: no data, left out
        (can_frame(CAN_ERR_FLAG | CAN_ERR_BUSOFF, bytes(8)), 1700000001.0),
        (can_frame(0x60B, bytes(range(8))), 1700000001.125),
    ]
    raw = b"".join(r for r, _ in recs)
    stamps = b"".join(stamp(t) for _, t in recs)
    batch, errors = frames_from_raw(raw, stamps)
    assert batch.can_id.tolist() == [0x60A, 0x12345678 | CAN_EFF_FLAG, 0x60B]  # 29-bit: flagged
    assert batch.dlc.tolist() == [4, 1, 8]
    assert batch.data[0].tolist() == [1, 2, 3, 4, 0, 0, 0, 0]  # zero past the dlc
    assert batch.data[2].tolist() == list(range(8))
    np.testing.assert_allclose(batch.t, [1700000000.25, 1700000000.5, 1700000001.125], atol=1e-6)
    assert errors == [(CAN_ERR_BUSOFF, bytes(8))]
    assert classify_error_frame(*errors[0]) == ["bus_off"]


def test_error_frame_classes():
    assert classify_error_frame(CAN_ERR_CRTL, bytes([0, 0x01])) == ["rx_overflow"]
    assert classify_error_frame(CAN_ERR_CRTL, bytes([0, 0x10])) == ["error_passive"]
    assert classify_error_frame(CAN_ERR_CRTL, bytes([0, 0x04])) == ["error_warning"]
    assert classify_error_frame(0x100, b"") == ["restarted"]
    assert classify_error_frame(0, b"") == ["other_error"]


def collect(q: queue.Queue, n: int, timeout_s: float = 5.0) -> list:
    got = []
    deadline = time.monotonic() + timeout_s
    while sum(len(b) for _, b in got) < n and time.monotonic() < deadline:
        with contextlib.suppress(queue.Empty):
            got.append(q.get(timeout=0.05))
    return got


@pytest.fixture
def channel(request) -> str:
    return f"pa-test-{request.node.name}-{os.getpid()}"


def test_python_can_path_filters_batches_and_counts_error_frames(channel):
    q: queue.Queue = queue.Queue()
    reader = CanReader(channel, [0x60A, 0x60B], q, interface="virtual", batch_s=0.01)
    # An unfiltered reader (what `parkagent record` uses) sees every frame.
    everything = CanReader(channel, None, queue.Queue(), interface="virtual", batch_s=0.01)
    reader.start()
    everything.start()
    try:
        assert reader.connected.wait(5) and everything.connected.wait(5)
        with can.Bus(interface="virtual", channel=channel) as tx:
            for i in range(50):
                tx.send(can.Message(arbitration_id=0x60A, data=[i], is_extended_id=False))
                tx.send(can.Message(arbitration_id=0x700, data=[i], is_extended_id=False))
            tx.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))
            tx.send(can.Message(arbitration_id=0x60B, data=b"\x01\x02", is_extended_id=False))
            got = collect(q, 51)
            deadline = time.monotonic() + 5
            while everything.counts["frames"] < 101 and time.monotonic() < deadline:
                time.sleep(0.01)
    finally:
        for r in (reader, everything):
            r.stop()
            r.join(5)
    assert not reader.is_alive()
    frames = [b for kind, b in got if kind == "frames"]
    ids = np.concatenate([b.can_id for b in frames]).tolist()
    assert ids == [0x60A] * 50 + [0x60B]  # 0x700 filtered out, order kept
    data0 = np.concatenate([b.data[:, 0] for b in frames]).tolist()
    assert data0[:50] == list(range(50))
    assert reader.counts["frames"] == 51
    # Error frames pass the id filter, as they pass the kernel's on SocketCAN.
    assert reader.counts["error_frame_bus_off"] == 1
    assert everything.counts["frames"] == 101
    assert everything.counts["error_frame_bus_off"] == 1
    assert everything.snapshot()["counts"]["error_frame_bus_off"] == 1


def test_a_full_inbox_never_blocks_the_reader(channel):
    q: queue.Queue = queue.Queue(maxsize=1)
    reader = CanReader(channel, [0x60A], q, interface="virtual", batch_s=0.005, batch_max=1)
    reader.start()
    try:
        assert reader.connected.wait(5)
        with can.Bus(interface="virtual", channel=channel) as tx:
            for i in range(200):
                tx.send(can.Message(arbitration_id=0x60A, data=[i % 256], is_extended_id=False))
            deadline = time.monotonic() + 5
            while (
                reader.counts["frames"] + reader.counts["frames_dropped_queue_full"] < 200
                and time.monotonic() < deadline
            ):
                time.sleep(0.01)
    finally:
        reader.stop()
        reader.join(5)
    # One batch fits; the rest was counted as dropped, and the reader kept reading.
    assert reader.counts["frames"] == 1
    assert reader.counts["frames_dropped_queue_full"] == 199
    assert not reader.is_alive()


def test_serial_reader_counts_lines_a_full_inbox_could_not_take(tmp_path):
    master, slave = os.openpty()
    link = tmp_path / "gps"
    os.symlink(os.ttyname(slave), link)
    q: queue.Queue = queue.Queue(maxsize=1)
    reader = SerialGpsReader(str(link), 9600, q, reopen_s=0.1)
    reader.start()
    try:
        assert reader.connected.wait(5)
        for i in range(3):
            os.write(master, f"$GPTXT,{i}*00\r\n".encode())
            time.sleep(0.2)  # separate reads, so separate hand-overs
        deadline = time.monotonic() + 5
        while reader.counts["lines_dropped_queue_full"] < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        reader.stop()
        reader.join(5)
        os.close(master)
        os.close(slave)
    assert reader.counts["lines"] == 1
    assert reader.counts["lines_dropped_queue_full"] == 2
    kind, lines = q.get_nowait()
    assert kind == "nmea" and lines[0].endswith("$GPTXT,0*00")
