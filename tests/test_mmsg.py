"""agent.interfaces.mmsg: recvmmsg through ctypes, on real sockets.

CAN_RAW needs the VM (tests/vcan: the daemon's live tests read through this); the same
system call and control messages (SO_TIMESTAMPNS, SO_RXQ_OVFL) work on a UDP socket on
loopback, which every host has.
"""

from __future__ import annotations

import select
import socket
import struct
import time

import numpy as np
import pytest

from agent.interfaces import mmsg
from agent.interfaces.mmsg import SO_RXQ_OVFL, SO_TIMESTAMPNS, MultiRecv


def test_recvmmsg_is_there():
    assert MultiRecv.available(), "no recvmmsg in this C library: the daemon reads frame by frame"


@pytest.fixture
def pair():
    r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r.bind(("127.0.0.1", 0))
    r.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    r.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    w = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield r, w
    r.close()
    w.close()


def frame(i: int) -> bytes:
    return struct.pack("<I4xQ", i, i * 0x0101010101010101 & (2**64 - 1))


def test_frames_and_stamps_in_order(pair):
    r, w = pair
    r.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)  # room for all 300
    t0 = time.time()
    for i in range(300):
        w.sendto(frame(i), r.getsockname())
    m = MultiRecv(r.fileno(), 128, 16)
    got, stamps, drops = [], [], 0
    # On a loaded machine loopback delivery may lag the sender (the kernel's softirq
    # runs later): an empty read is not the end until all 300 are in or time is up.
    deadline = time.monotonic() + 60.0
    while len(got) < 300 and time.monotonic() < deadline:
        n, lengths, st, ovfl = m.recv(128)
        drops = max(drops, ovfl or 0)
        if n == 0:
            select.select([r], [], [], 0.5)
            continue
        assert (lengths == 16).all()
        got += [bytes(row) for row in m.data[:n]]
        stamps.append(st)
    assert drops == 0, "the socket dropped datagrams: its receive buffer is too small"
    assert got == [frame(i) for i in range(300)]
    st = np.concatenate(stamps)
    t = st[:, 0] + st[:, 1] * 1e-9
    # Each datagram's own kernel receive time (seconds and nanoseconds parsed apart): within
    # the run, and in order but for the microseconds a loaded machine's loopback may swap
    # (the stamp is taken on the CPU that queued the datagram).
    assert (st[:, 1] >= 0).all() and (st[:, 1] < 1_000_000_000).all()
    assert t0 - 1.0 <= t.min() and t.max() <= time.time() + 1.0
    assert (np.diff(t) >= -1e-3).all()
    assert m.recv(128)[0] == 0  # empty: EAGAIN is no error


def test_the_sockets_drop_count_arrives(pair):
    r, w = pair
    r.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)  # a few datagrams
    m = MultiRecv(r.fileno(), 64, 16)
    for i in range(400):
        w.sendto(frame(i), r.getsockname())
    first = 0
    while (n := m.recv(64)[0]) > 0:
        first += n
    assert 0 < first < 400
    # the next datagram queued after the drops carries the socket's running total
    w.sendto(frame(999), r.getsockname())
    n, _, _, ovfl = m.recv(64)
    assert n == 1 and ovfl == 400 - first


def test_a_short_datagram_keeps_its_length(pair):
    r, w = pair
    w.sendto(b"abc", r.getsockname())
    w.sendto(frame(1), r.getsockname())
    n, lengths, _, _ = MultiRecv(r.fileno(), 8, 16).recv(8)
    assert n == 2 and lengths.tolist() == [3, 16]


def test_control_messages_walked_one_by_one():
    hdr = struct.Struct("@Nii")
    ts = hdr.pack(hdr.size + 16, socket.SOL_SOCKET, SO_TIMESTAMPNS) + struct.pack("@qq", 7, 9)
    ov = hdr.pack(hdr.size + 4, socket.SOL_SOCKET, SO_RXQ_OVFL) + struct.pack("@I", 42)
    pad = b"\0" * (mmsg._cmsg_align(len(ov)) - len(ov))
    assert mmsg._walk(ov + pad + ts) == ((7, 9), 42)  # either order
    assert mmsg._walk(ts + ov) == ((7, 9), 42)
    assert mmsg._walk(b"") == (None, None)
