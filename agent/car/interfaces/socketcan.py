"""The live radar source: a python-can bus read on its own thread.

The receive path never waits on processing: frames are gathered into small batches (a few
tens of milliseconds) and handed to a bounded queue; if the consumer ever fell so far
behind that the queue filled, the batch is counted as dropped rather than blocking the
socket (whose kernel buffer would then overflow). The socket's receive buffer is enlarged
to absorb bursts while a batch is handed over.

SocketCAN is opened through python-can (which binds the socket, sets the kernel
``can_filters`` and subscribes to every error-frame class), and then read straight from
its socket, a batch of frames per ``recvmmsg`` (agent.car.interfaces.mmsg; ``recvmsg`` a frame
at a time where the C library lacks it): python-can's ``recv()`` builds a ``Message`` per
frame and manages about 2,200 frames/s under the test VM's emulated CPU, the recvmsg loop
about 20,000, and a saturated 1 Mbit/s bus carries about 8,000. Reading the socket
directly also gets ``SO_RXQ_OVFL``, the kernel's count of frames the socket itself
dropped because its buffer was full: the only sign of such a loss (python-can has no room
for it; neither error frames nor the interface's counters show it). Other python-can
interfaces (pcan, kvaser, virtual, udp_multicast...) are read through ``bus.recv()`` and
their ids matched here (python-can's software filters would drop the error frames too).

CAN FD (``fd=True``, for a profile whose messages are longer than 8 bytes): python-can
enables CAN_RAW_FD_FRAMES on the socket, which then hands over struct canfd_frame records
(CANFD_MTU, 72 bytes) as well as classic ones (16); the interface itself must carry them
(``ip link set can0 mtu 72``; ``mtu_of`` tells what it has). Every batch carries the
reader's channel name, so the frames of several buses (one reader each) stay apart.

Faults it survives, and how:
- the interface going down: the socket reports ENETDOWN once, then is silent until the
  link is up again, when the same socket receives again (seen on vcan): counted as
  link_down (and link_up when frames come back), the bus is kept;
- the interface disappearing (a USB adapter unplugged, ``ip link del``): ENODEV, and the
  old socket stays deaf even when an interface of that name comes back: the bus is
  closed and reopened with a back-off, and counted (a changed ifindex, checked once a
  second, triggers the same);
- bus-off, error-passive and controller problems: error frames are counted by class;
  they are not data;
- receive overflow: error frames with CAN_ERR_CRTL_RX_OVERFLOW (the controller's FIFO),
  the interface's rx_dropped / rx_over_errors / rx_fifo_errors / rx_missed_errors
  counters in sysfs, and the socket's own SO_RXQ_OVFL count are all reported.
"""

from __future__ import annotations

import contextlib
import errno
import queue
import select
import socket
import struct
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from agent.car.can_frames import (
    CAN_EFF_FLAG,
    CAN_EFF_MASK,
    CAN_SFF_MASK,
    FD_BYTES,
    FrameBatch,
    frame_key,
    split_key,
)
from agent.car.interfaces.mmsg import SO_RXQ_OVFL, SO_TIMESTAMPNS, MultiRecv

# linux/can.h (CAN_EFF_FLAG, CAN_EFF_MASK and CAN_SFF_MASK from agent.car.can_frames)
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_MTU = 16  # struct can_frame
CANFD_MTU = 72  # struct canfd_frame
# linux/can/error.h
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
# asm-generic/socket.h
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)

RCVBUF_BYTES = 8 << 20  # the kernel doubles it: ~20,000 frames, seconds of a full bus
SYSFS_COUNTERS = (
    "rx_packets",
    "rx_dropped",
    "rx_over_errors",
    "rx_fifo_errors",
    "rx_missed_errors",
    "rx_errors",
)
# Counters whose growth means frames were lost on the receive side.
LOSS_COUNTERS = ("rx_dropped", "rx_over_errors", "rx_fifo_errors", "rx_missed_errors")
IFF_UP = 0x1
_TIMESPEC = struct.Struct("@qq")
_ANC_BYTES = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(4)
_DRAIN_AT_STOP_S = 2.0


def interface_counters(channel: str) -> dict[str, int]:
    """The kernel's counters for the interface (empty where there is no sysfs entry)."""
    base = Path("/sys/class/net") / channel / "statistics"
    out = {}
    for name in SYSFS_COUNTERS:
        with contextlib.suppress(OSError, ValueError):
            out[name] = int((base / name).read_text())
    return out


def mtu_of(channel: str) -> int | None:
    """The interface's MTU from sysfs: 16 classic CAN only, 72 CAN FD (None: unknown)."""
    try:
        return int((Path("/sys/class/net") / channel / "mtu").read_text())
    except (OSError, ValueError):
        return None


def link_state(channel: str) -> str:
    """'up', 'down' or 'absent', from sysfs (no netlink needed: the unit forbids it)."""
    try:
        flags = int((Path("/sys/class/net") / channel / "flags").read_text(), 16)
    except (OSError, ValueError):
        return "absent"
    return "up" if flags & IFF_UP else "down"


def classify_error_frame(can_id: int, data: bytes) -> list[str]:
    """Names for the conditions an error frame reports (linux/can/error.h)."""
    names = []
    if can_id & CAN_ERR_BUSOFF:
        names.append("bus_off")
    if can_id & CAN_ERR_RESTARTED:
        names.append("restarted")
    if can_id & CAN_ERR_CRTL and len(data) > 1:
        if data[1] & CAN_ERR_CRTL_RX_OVERFLOW:
            names.append("rx_overflow")
        if data[1] & CAN_ERR_CRTL_TX_OVERFLOW:
            names.append("tx_overflow")
        if data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            names.append("error_passive")
        elif data[1] & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
            names.append("error_warning")
    if can_id & (CAN_ERR_PROT | CAN_ERR_BUSERROR):
        names.append("bus_error")
    if can_id & CAN_ERR_ACK:
        names.append("no_ack")
    if can_id & CAN_ERR_LOSTARB:
        names.append("lost_arbitration")
    if can_id & CAN_ERR_TX_TIMEOUT:
        names.append("tx_timeout")
    if can_id & CAN_ERR_TRX:
        names.append("transceiver")
    return names or ["other_error"]


def frames_from_raw(
    raw: bytes | bytearray,
    stamps: bytes | bytearray,
    mtu: int = CAN_MTU,
    sizes: bytes | bytearray | None = None,
    channel: str = "",
) -> tuple[FrameBatch, list]:
    """struct can_frame (or canfd_frame) records and their struct timespec stamps -> (data
    frames, error frames as (can_id, data) pairs). Remote frames are left out; they carry
    no data. A 29-bit frame keeps CAN_EFF_FLAG in its can_id (the FrameBatch convention).

    ``mtu``: the record size in ``raw`` (72 on a CAN FD socket, where ``sizes``, one uint8
    per record, says which were 72-byte canfd_frames and which 16-byte can_frames: both
    have the id at byte 0, the length at byte 4 and the data from byte 8)."""
    rec = np.frombuffer(raw, np.uint8).reshape(-1, mtu)
    ts = np.frombuffer(stamps, np.int64).reshape(-1, 2)
    t = ts[:, 0] + ts[:, 1] * 1e-9
    if sizes is None:
        fd = np.full(rec.shape[0], mtu == CANFD_MTU)
    else:
        fd = np.frombuffer(sizes, np.uint8) == CANFD_MTU
    ident = rec[:, 0:4].copy().view("<u4").ravel()
    err = (ident & CAN_ERR_FLAG) != 0
    errors = []
    if err.any():
        for i in np.flatnonzero(err):
            errors.append((int(ident[i]) & CAN_EFF_MASK, bytes(rec[i, 8 : 8 + min(rec[i, 4], 8)])))
    keep = ~err & ((ident & CAN_RTR_FLAG) == 0)
    if not keep.all():
        rec, t, ident, fd = rec[keep], t[keep], ident[keep], fd[keep]
    can_id = np.where(
        ident & CAN_EFF_FLAG, ident & (CAN_EFF_FLAG | CAN_EFF_MASK), ident & CAN_SFF_MASK
    )
    dlc = np.minimum(rec[:, 4], np.where(fd, FD_BYTES, 8)).astype(np.uint8)
    width = FD_BYTES if (dlc > 8).any() else 8
    data = rec[:, 8 : 8 + width].copy()
    # The kernel leaves bytes past the dlc as they were; FrameBatch wants them zero.
    data[np.arange(width)[None, :] >= dlc[:, None]] = 0
    batch = FrameBatch(
        t=t.astype(np.float64),
        can_id=can_id.astype(np.uint32),
        dlc=dlc,
        data=data,
        channels=(channel,),
        fd=fd,
    )
    return batch, errors


def _exact_filter(can_id: int) -> dict:
    """The python-can filter that passes the frames of one FrameBatch id and no other."""
    ident, ext = split_key(can_id)
    return {"can_id": ident, "can_mask": CAN_EFF_MASK if ext else CAN_SFF_MASK, "extended": ext}


class _Reopen(Exception):
    """The socket is deaf for good (interface gone or re-created): open a new bus."""


class CanReader(threading.Thread):
    """Reads frames from a python-can bus and puts ("frames", FrameBatch) on ``out``.

    ``counts``: frames (handed over), frames_dropped_queue_full, socket_drops (SO_RXQ_OVFL),
    error_frame_<class>, link_down, link_up, opened, reconnects, open_failed, recv_failed.
    """

    def __init__(
        self,
        channel: str,
        can_ids: list[int] | None,
        out: queue.Queue,
        interface: str = "socketcan",
        batch_s: float = 0.02,
        batch_max: int = 1024,
        reopen_s: float = 0.5,
        bitrate: int | None = None,
        raw: bool | None = None,
        fd: bool = False,
        label: str | None = None,
    ):
        super().__init__(name=f"can-{channel}", daemon=True)
        self.channel = channel
        # The channel name its batches carry (the vehicle file's name for this bus, which
        # may be another interface's: a bench replays can0's frames on vcan0).
        self.label = channel if label is None else label
        self.interface = interface
        self.fd = fd  # CAN FD frames wanted (CAN_RAW_FD_FRAMES)
        self.mtu = CANFD_MTU if fd else CAN_MTU
        # One exact-match kernel filter per id: the kernel drops every other frame before
        # it reaches us, which matters on a shared, busy vehicle bus. ``can_ids`` are
        # FrameBatch ids (29-bit ones with CAN_EFF_FLAG); "extended" makes python-can put
        # CAN_EFF_FLAG in the mask, so an 11-bit filter never passes a 29-bit frame of
        # the same number, nor the other way round. None: every frame (recording the bus).
        self.filters = None if can_ids is None else [_exact_filter(i) for i in can_ids]
        self.out = out
        self.batch_s = batch_s
        self.batch_max = batch_max
        self.reopen_s = reopen_s
        self.bitrate = bitrate
        self.raw = (interface == "socketcan") if raw is None else raw
        self._wanted = None if can_ids is None else frozenset(int(i) for i in can_ids)
        self.counts: Counter = Counter()
        self.connected = threading.Event()
        self.link_is_down = False
        self.last_error: str | None = None
        self.rcvbuf_bytes: int | None = None
        self.counters_at_start: dict[str, int] = interface_counters(channel)
        self._halt = threading.Event()
        self._bus = None
        self._ifindex: int | None = None
        self._ovfl_base: int | None = None

    def stop(self) -> None:
        self._halt.set()

    # -- opening -------------------------------------------------------------------------

    def _open(self):
        import can

        kwargs = {}
        if self.bitrate and self.interface != "socketcan":
            # socketcan's rate belongs to the kernel link (systemd-networkd sets it).
            kwargs["bitrate"] = self.bitrate
        # SocketCAN filters in the kernel, which lets error frames through every filter.
        # python-can filters other interfaces in software, error frames included, so there
        # the ids are matched here instead (see _receive).
        if self.fd:
            kwargs["fd"] = True
        bus = can.Bus(
            interface=self.interface,
            channel=self.channel,
            can_filters=self.filters if self.interface == "socketcan" else None,
            receive_own_messages=False,
            **kwargs,
        )
        sock = getattr(bus, "socket", None)
        if isinstance(sock, socket.socket) and sock.family == getattr(socket, "AF_CAN", -1):
            # SO_RCVBUF is capped by net.core.rmem_max (~208 KiB, some 280 frames); as root
            # SO_RCVBUFFORCE is not. Either way the kernel says what it granted.
            for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
                try:
                    sock.setsockopt(socket.SOL_SOCKET, opt, RCVBUF_BYTES)
                    break
                except OSError:
                    continue
            self.rcvbuf_bytes = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            with contextlib.suppress(OSError):
                self._ifindex = socket.if_nametoindex(self.channel)
        self._ovfl_base = None
        return bus

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                self._bus = self._open()
            except Exception as e:  # noqa: BLE001 - any failure to open is retried
                self._note_error("open_failed", e)
                self._halt.wait(self.reopen_s)
                continue
            self.counts["opened"] += 1
            self.connected.set()
            self.link_is_down = False
            try:
                sock = getattr(self._bus, "socket", None)
                if self.raw and isinstance(sock, socket.socket):
                    self._receive_raw(sock)
                else:
                    self._receive(self._bus)
            except _Reopen as e:
                self.counts["interface_gone"] += 1
                self.last_error = str(e)
            except Exception as e:  # noqa: BLE001 - link down, device gone: reopen
                self._note_error("recv_failed", e)
            finally:
                self.connected.clear()
                with contextlib.suppress(Exception):
                    self._bus.shutdown()
                self._bus = None
            if not self._halt.is_set():
                self.counts["reconnects"] += 1
                self._halt.wait(self.reopen_s)

    def _note_error(self, what: str, e: Exception) -> None:
        self.counts[what] += 1
        self.last_error = f"{type(e).__name__}: {e}"

    def _link_down(self) -> None:
        # The link went down: the socket stays bound and receives again once the link is
        # up, so it is kept (reopening would only fail the same way).
        self.counts["link_down"] += 1
        self.last_error = "link down"
        self.link_is_down = True
        self.connected.clear()

    def _frames_flowing(self) -> None:
        if self.link_is_down:
            self.link_is_down = False
            self.counts["link_up"] += 1
        if not self.connected.is_set():
            self.connected.set()

    def _check_ifindex(self) -> None:
        if self._ifindex is None:
            return
        try:
            now = socket.if_nametoindex(self.channel)
        except OSError:
            raise _Reopen(f"{self.channel} is gone") from None
        if now != self._ifindex:
            raise _Reopen(f"{self.channel} was re-created (ifindex {self._ifindex} -> {now})")

    # -- the raw SocketCAN loop ------------------------------------------------------------

    def _receive_raw(self, sock: socket.socket) -> None:
        # recvmmsg where the C library has it: a batch of frames per system call
        self._mrecv = (
            MultiRecv(sock.fileno(), self.batch_max, self.mtu) if MultiRecv.available() else None
        )
        poller = select.poll()
        poller.register(sock.fileno(), select.POLLIN | select.POLLERR)
        raw = bytearray()
        stamps = bytearray()
        self._sizes = bytearray()  # the size of each record in raw (16 or 72)
        n = 0
        deadline = time.monotonic() + self.batch_s
        next_check = time.monotonic() + 1.0
        try:
            while not self._halt.is_set():
                wait_ms = max(0.0, deadline - time.monotonic()) * 1000.0
                if poller.poll(wait_ms):
                    n += self._drain_raw(sock, raw, stamps, self.batch_max - n)
                now = time.monotonic()
                if n and (now >= deadline or n >= self.batch_max):
                    self._hand_over_raw(raw, stamps)
                    raw, stamps, n = bytearray(), bytearray(), 0
                if now >= deadline:
                    deadline = now + self.batch_s
                if now >= next_check:
                    next_check = now + 1.0
                    self._check_ifindex()
            # Stopping (SIGTERM): what the kernel already holds was received before the
            # stop, so it is read and handed over too; the open segment needs it.
            t_end = time.monotonic() + _DRAIN_AT_STOP_S
            while time.monotonic() < t_end:
                got = self._drain_raw(sock, raw, stamps, self.batch_max)
                if got:
                    self._hand_over_raw(raw, stamps)
                    raw, stamps = bytearray(), bytearray()
                if got < self.batch_max:
                    break
        except OSError as e:
            if e.errno in (errno.ENODEV, errno.ENXIO):
                raise _Reopen(f"{self.channel}: {e.strerror}") from None
            raise
        finally:
            if raw:
                self._hand_over_raw(raw, stamps)

    def _drain_raw(self, sock: socket.socket, raw: bytearray, stamps: bytearray, limit: int) -> int:
        """Reads what the socket holds now (at most ``limit`` frames), without waiting."""
        if getattr(self, "_mrecv", None) is not None:
            return self._drain_mmsg(raw, stamps, limit)
        recvmsg = sock.recvmsg
        got = 0
        while got < limit:
            try:
                frame, anc, _flags, _addr = recvmsg(self.mtu, _ANC_BYTES, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            except OSError as e:
                if e.errno == errno.ENETDOWN:
                    self._link_down()
                    break
                raise
            if len(frame) != CAN_MTU and not (self.fd and len(frame) == CANFD_MTU):
                self.counts["odd_size_frames"] += 1
                continue
            stamp = None
            for level, kind, value in anc:
                if level != socket.SOL_SOCKET:
                    continue
                if kind == SO_TIMESTAMPNS:
                    stamp = value[: _TIMESPEC.size]
                elif kind == SO_RXQ_OVFL and len(value) >= 4:
                    self._note_overflow(int.from_bytes(value[:4], "little"))
            if stamp is None or len(stamp) != _TIMESPEC.size:
                now = time.time()
                stamp = _TIMESPEC.pack(int(now), int((now % 1.0) * 1e9))
            raw += frame + bytes(self.mtu - len(frame))
            stamps += stamp
            self._sizes.append(len(frame))
            got += 1
        if got:
            self._frames_flowing()
        return got

    def _drain_mmsg(self, raw: bytearray, stamps: bytearray, limit: int) -> int:
        """_drain_raw by recvmmsg: the same frames, stamps and counts, a batch per call."""
        mr = self._mrecv
        got = 0
        while got < limit:
            want = limit - got
            try:
                n, lengths, st, ovfl = mr.recv(want)
            except OSError as e:
                if e.errno == errno.ENETDOWN:
                    self._link_down()
                    break
                raise
            if n == 0:
                break
            if ovfl is not None:
                self._note_overflow(ovfl)
            ok = (lengths == CAN_MTU) | ((lengths == CANFD_MTU) & self.fd)
            if not ok.all():
                self.counts["odd_size_frames"] += int(n - ok.sum())
            no_stamp = st[:, 0] < 0
            if no_stamp.any():
                now = time.time()
                st[no_stamp] = (int(now), int((now % 1.0) * 1e9))
            raw += mr.data[:n][ok].tobytes()
            stamps += st[ok].tobytes()
            self._sizes += lengths[ok].astype(np.uint8).tobytes()
            got += int(ok.sum())
            if n < want:
                break
        if got:
            self._frames_flowing()
        return got

    def _note_overflow(self, total: int) -> None:
        # The counter is the socket's running total; the first value seen is the base (it
        # is 0 on a fresh socket, but the drops before the first frame count too).
        if self._ovfl_base is None:
            self._ovfl_base = 0
        dropped = total - self._ovfl_base
        if dropped > 0:
            self.counts["socket_drops"] += dropped
            self._ovfl_base = total

    def _hand_over_raw(self, raw: bytearray, stamps: bytearray) -> None:
        sizes, self._sizes = self._sizes, bytearray()
        batch, errors = frames_from_raw(raw, stamps, self.mtu, sizes, self.label)
        for can_id, data in errors:
            for name in classify_error_frame(can_id, data):
                self.counts[f"error_frame_{name}"] += 1
        if len(batch):
            self._hand_over(batch)

    # -- the generic python-can loop -------------------------------------------------------

    def _receive(self, bus) -> None:
        t, ids, payloads, fds = [], [], [], []
        deadline = time.monotonic() + self.batch_s
        import can

        t_stop = None
        while True:
            if t_stop is None and self._halt.is_set():
                # Stopping: what the interface already holds came before the stop (as above).
                t_stop = time.monotonic() + _DRAIN_AT_STOP_S
            try:
                msg = bus.recv(timeout=self.batch_s if t_stop is None else 0.0)
            except can.CanOperationError as e:
                if e.error_code != errno.ENETDOWN:
                    raise
                self._link_down()
                if t_stop is not None:
                    break
                continue
            if msg is None and t_stop is not None:
                break
            if msg is not None:
                self._frames_flowing()
                if msg.is_error_frame:
                    for name in classify_error_frame(msg.arbitration_id, bytes(msg.data)):
                        self.counts[f"error_frame_{name}"] += 1
                elif not msg.is_remote_frame:
                    key = frame_key(msg.arbitration_id, msg.is_extended_id)
                    if self._wanted is None or key in self._wanted:
                        t.append(msg.timestamp)
                        ids.append(key)
                        payloads.append(msg.data)
                        fds.append(bool(msg.is_fd))
            now = time.monotonic()
            if t and (now >= deadline or len(t) >= self.batch_max):
                self._hand_over(FrameBatch.from_lists(t, ids, payloads, self.label, fds))
                t, ids, payloads, fds = [], [], [], []
            if now >= deadline:
                deadline = now + self.batch_s
            if t_stop is not None and now >= t_stop:
                break
        if t:
            self._hand_over(FrameBatch.from_lists(t, ids, payloads, self.label, fds))

    def _hand_over(self, batch: FrameBatch) -> None:
        try:
            self.out.put_nowait(("frames", batch))
            self.counts["frames"] += len(batch)
        except queue.Full:
            self.counts["frames_dropped_queue_full"] += len(batch)

    # -- reporting -----------------------------------------------------------------------

    def interface_losses(self) -> dict[str, int]:
        """Growth of the interface's loss counters since this reader was made."""
        now = interface_counters(self.channel)
        out = {}
        for name in LOSS_COUNTERS:
            if name in now:
                d = now[name] - self.counters_at_start.get(name, 0)
                if d > 0:
                    out[name] = d
        return out

    def snapshot(self) -> dict:
        """Counts and state for STATUS= and the stats file (read from another thread:
        a Counter copy is safe enough for reporting)."""
        counts = dict(self.counts)
        return {
            "kind": "can",
            "channel": self.channel,
            "label": self.label,
            "interface": self.interface,
            "link": link_state(self.channel) if self.interface == "socketcan" else "n/a",
            "fd": self.fd,
            "connected": self.connected.is_set(),
            "counts": counts,
            "interface_losses": self.interface_losses(),
            "rcvbuf_bytes": self.rcvbuf_bytes,
            "last_error": self.last_error,
        }
