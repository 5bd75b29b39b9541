"""The CAN side of the harness: players that put a trip's frames on the bus at the recorded
pace (a python-can bus, a raw AF_CAN socket), and the observer that stamps what canplayer
sends. The python-can player and the observer know the wall-clock time every frame
actually went out: on a loaded machine that is not the recorded pace, and it is what the
daemon stamped the frame with (trip_mode replays the trip with those times)."""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time

from agent.car.can_frames import CAN_EFF_FLAG, split_key
from agent.car.interfaces.mmsg import SO_RXQ_OVFL, SO_TIMESTAMPNS
from agent.car.interfaces.socketcan import CANFD_MTU, SO_RCVBUFFORCE


class FrameObserver(threading.Thread):
    """The harness's own raw socket on the channel (no filter): the kernel receive time of
    every frame canplayer sends. The first one fixes the playback's start (t0); all of them
    are the times the trip as played gets, and canplayer's timing error against the log."""

    def __init__(self, channel: str, fd: bool = False):
        super().__init__(name=f"observe-{channel}", daemon=True)
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self.mtu = CANFD_MTU if fd else 16
        if fd:  # CAN FD frames reach only a socket that asks for them
            self.sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
        with contextlib.suppress(OSError):
            self.sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 16 << 20)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        # Error frames are not canplayer's; no error mask (the default is none).
        self.sock.bind((channel,))
        self.sock.settimeout(0.2)
        self.first = threading.Event()
        self.t0: float | None = None
        self.stamps: list[float] = []
        self.dropped = 0
        self._halt = threading.Event()

    def run(self) -> None:
        anc = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)
        while not self._halt.is_set():
            try:
                _frame, ancdata, _f, _a = self.sock.recvmsg(self.mtu, anc)
            except TimeoutError:
                continue
            except OSError:
                if self._halt.is_set():
                    break
                time.sleep(0.05)
                continue
            t = None
            for level, kind, value in ancdata:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = struct.unpack("@qq", value[:16])
                    t = sec + nsec * 1e-9
                elif level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL:
                    self.dropped = int.from_bytes(value[:4], "little")
            t = time.time() if t is None else t
            self.stamps.append(t)
            if self.t0 is None:
                self.t0 = t
                self.first.set()

    def wait_t0(self) -> float:
        """The wall-clock time of the first frame (waits for it)."""
        self.first.wait()
        return self.t0

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2)
        self.sock.close()


class PythonCanPlayer(threading.Thread):
    """Plays a FrameBatch at its recorded pace through a python-can bus (for interfaces
    canplayer cannot reach, such as udp_multicast on a host without CAN). ``sent_at[i]``
    is the wall-clock time frame i was sent (NaN if it was not)."""

    def __init__(self, frames, interface: str, channel: str):
        super().__init__(name="python-can-player", daemon=True)
        self.frames = frames
        self.interface = interface
        self.channel = channel
        self.first = threading.Event()
        self.t0: float | None = None
        self.sent = 0
        self.errors = 0
        self.sent_at = [math.nan] * len(frames)
        self._halt = threading.Event()

    def run(self) -> None:
        import can

        f = self.frames
        rel = f.t - f.t[0]
        with can.Bus(interface=self.interface, channel=self.channel) as bus:
            t0 = time.time()
            self.t0 = t0
            self.first.set()
            i, n = 0, len(f)
            while i < n and not self._halt.is_set():
                now = time.time() - t0
                if rel[i] > now:
                    time.sleep(min(rel[i] - now, 0.01))
                    continue
                while i < n and rel[i] <= now:
                    k = int(f.dlc[i])
                    ident, ext = split_key(f.can_id[i])  # python-can: id and flag apart
                    msg = can.Message(
                        arbitration_id=ident, is_extended_id=ext, data=bytes(f.data[i, :k])
                    )
                    try:
                        bus.send(msg)
                        self.sent_at[i] = time.time()
                        self.sent += 1
                    except Exception:  # noqa: BLE001 - counted; the play goes on
                        self.errors += 1
                    i += 1

    def wait_t0(self) -> float:
        """The wall-clock time of the first frame (waits for it)."""
        self.first.wait()
        return self.t0

    def stop(self) -> None:
        self._halt.set()


def raw_can_id(can_id) -> int:
    """struct can_frame's can_id of a FrameBatch id (the same but for ids > 0x7FF that
    lack the flag, which only a 29-bit frame can have)."""
    ident, ext = split_key(can_id)
    return ident | CAN_EFF_FLAG if ext else ident


class SocketCanPlayer(threading.Thread):
    """Plays a FrameBatch at its recorded pace on a raw AF_CAN socket, riding out the
    faults the tests inject: a send on a down link (ENETDOWN) loses that frame, as on a
    real bus; an interface that is deleted (ENODEV/ENXIO) is re-bound once it is back."""

    def __init__(self, frames, channel: str):
        super().__init__(name="socketcan-player", daemon=True)
        self.frames = frames
        self.channel = channel
        self.first = threading.Event()
        self.t0: float | None = None
        self.sent = 0
        self.lost = 0
        self.rebinds = 0
        self.position = 0
        self._halt = threading.Event()

    def _bind(self) -> socket.socket | None:
        try:
            sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        except OSError:
            return None
        try:
            sock.bind((self.channel,))
        except OSError:
            sock.close()
            return None
        return sock

    def run(self) -> None:
        f = self.frames
        rel = f.t - f.t[0]
        recs = [
            struct.pack("=IB3x8s", raw_can_id(f.can_id[i]), int(f.dlc[i]), bytes(f.data[i]))
            for i in range(len(f))
        ]  # fmt: skip
        sock = self._bind()
        t0 = time.monotonic()
        self.t0 = time.time()
        self.first.set()
        i, n = 0, len(recs)
        try:
            while i < n and not self._halt.is_set():
                now = time.monotonic() - t0
                if rel[i] > now:
                    time.sleep(min(rel[i] - now, 0.005))
                    continue
                while i < n and rel[i] <= now:
                    if sock is None:
                        sock = self._bind()
                        if sock is not None:
                            self.rebinds += 1
                    if sock is None:
                        self.lost += 1
                    else:
                        try:
                            sock.send(recs[i])
                            self.sent += 1
                        except OSError as e:
                            self.lost += 1
                            if e.errno in (19, 6):  # ENODEV, ENXIO: the interface is gone
                                sock.close()
                                sock = None
                    i += 1
                    self.position = i
        finally:
            if sock is not None:
                sock.close()

    def wait_t0(self) -> float:
        """The wall-clock time of the first frame (waits for it)."""
        self.first.wait()
        return self.t0

    def stop(self) -> None:
        self._halt.set()
