"""A batch of CAN frames (classic and CAN FD) as arrays: the unit that sources hand to the
pipeline.

Per-frame Python objects are too slow for a replay at 100x real time, so every source
(log file, SocketCAN) hands over frames in batches of parallel numpy arrays.

``can_id`` follows the SocketCAN (and cantools) convention: an 11-bit (standard) frame's
id as is (0..0x7FF), a 29-bit (extended) frame's id with CAN_EFF_FLAG set. The two formats
are different frames on the bus, even with the same number: another ECU's extended
0x0000060A is not the radar's 11-bit 0x60A, and without the flag the two would look the
same. A value > 0x7FF without the flag never occurs in a batch (no 11-bit frame has it).

CAN FD frames carry up to 64 bytes: a batch that holds one with more than 8 has ``data`` 64
bytes wide, else 8 (classic logs stay as compact as they were). ``fd`` marks the CAN FD
frames (a 3-byte frame may be either; candump writes the two as ``#`` and ``##``).

``channel``: the bus each frame came from, an index into ``channels`` (candump -L's
interface name in a log file, python-can's channel live). Several radars with the same ids
on several buses are several sensors only by it. A source that does not know the bus gives
one unnamed channel ``""``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# linux/can.h
CAN_EFF_FLAG = 0x80000000  # set in can_id: a 29-bit (extended) frame
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
CLASSIC_BYTES = 8  # payload of a classic CAN frame
FD_BYTES = 64  # payload of a CAN FD frame
# The payload lengths a CAN FD frame can have (DLC 9..15 code 12, 16, 20, 24, 32, 48, 64).
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def frame_key(arbitration_id: int, extended: bool) -> int:
    """The FrameBatch can_id of a frame: the 11-bit id as is, a 29-bit one with
    CAN_EFF_FLAG. An id above 0x7FF is 29-bit whatever ``extended`` says (no 11-bit frame
    carries it)."""
    arbitration_id = int(arbitration_id)
    if extended or arbitration_id > CAN_SFF_MASK:
        return (arbitration_id & CAN_EFF_MASK) | CAN_EFF_FLAG
    return arbitration_id


def split_key(can_id: int) -> tuple[int, bool]:
    """(arbitration id, extended) of a FrameBatch can_id: the inverse of frame_key."""
    can_id = int(can_id)
    if can_id & CAN_EFF_FLAG or can_id > CAN_SFF_MASK:
        return can_id & CAN_EFF_MASK, True
    return can_id, False


def format_key(can_id: int) -> str:
    """A FrameBatch can_id as candump writes it: 3 hex digits (11-bit) or 8 (29-bit)."""
    ident, ext = split_key(can_id)
    return f"{ident:08X}" if ext else f"{ident:03X}"


def _pad(data: np.ndarray, width: int) -> np.ndarray:
    if data.shape[1] >= width:
        return data
    out = np.zeros((data.shape[0], width), np.uint8)
    out[:, : data.shape[1]] = data
    return out


@dataclass(frozen=True)
class FrameBatch:
    t: np.ndarray  # float64 [n], receive time, seconds since the epoch (host clock)
    can_id: np.ndarray  # uint32 [n], 11-bit id, or 29-bit id | CAN_EFF_FLAG
    dlc: np.ndarray  # uint8 [n], number of data bytes (0..8, CAN FD 0..64)
    data: np.ndarray  # uint8 [n, 8] (or [n, 64] with CAN FD frames), zero padded past dlc
    channel: np.ndarray | None = None  # int16 [n], index into channels (None: all 0)
    channels: tuple[str, ...] = ("",)  # the buses' names; "" an unnamed one
    fd: np.ndarray | None = None  # bool [n], a CAN FD frame (None: all classic)

    def __post_init__(self) -> None:
        n = self.t.shape[0]
        if self.channel is None:
            object.__setattr__(self, "channel", np.zeros(n, np.int16))
        if self.fd is None:
            object.__setattr__(self, "fd", np.zeros(n, bool))
        if not self.channels:
            object.__setattr__(self, "channels", ("",))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def width(self) -> int:
        """Bytes per payload row: 8, or 64 when the batch holds CAN FD frames."""
        return int(self.data.shape[1])

    def channel_names(self) -> np.ndarray:
        """The channel name of every frame (an object array; for reports, not hot paths)."""
        return np.array(self.channels, dtype=object)[self.channel]

    @staticmethod
    def empty() -> FrameBatch:
        return FrameBatch(
            t=np.empty(0, np.float64),
            can_id=np.empty(0, np.uint32),
            dlc=np.empty(0, np.uint8),
            data=np.empty((0, CLASSIC_BYTES), np.uint8),
        )

    @staticmethod
    def from_lists(
        t: list[float],
        can_id: list[int],
        payloads: list[bytes | bytearray],
        channel: str | list[str] = "",
        fd: list[bool] | None = None,
    ) -> FrameBatch:
        """``channel``: one name for all frames, or one per frame."""
        n = len(t)
        width = FD_BYTES if any(len(p) > CLASSIC_BYTES for p in payloads) else CLASSIC_BYTES
        data = np.zeros((n, width), np.uint8)
        dlc = np.zeros(n, np.uint8)
        for i, p in enumerate(payloads):
            k = min(len(p), width)
            dlc[i] = k
            if k:
                data[i, :k] = np.frombuffer(bytes(p[:k]), np.uint8)
        if isinstance(channel, str):
            names: tuple[str, ...] = (channel,)
            ch = np.zeros(n, np.int16)
        else:
            names_l, ch_l = [], []
            index: dict[str, int] = {}
            for c in channel:
                if c not in index:
                    index[c] = len(names_l)
                    names_l.append(c)
                ch_l.append(index[c])
            names = tuple(names_l) or ("",)
            ch = np.array(ch_l, np.int16).reshape(n)
        return FrameBatch(
            t=np.asarray(t, np.float64),
            can_id=np.asarray(can_id, np.uint32),
            dlc=dlc,
            data=data,
            channel=ch,
            channels=names,
            fd=None if fd is None else np.asarray(fd, bool).reshape(n),
        )

    @staticmethod
    def concat(batches: list[FrameBatch]) -> FrameBatch:
        batches = [b for b in batches if len(b)]
        if not batches:
            return FrameBatch.empty()
        if len(batches) == 1:
            return batches[0]
        width = max(b.width for b in batches)
        names = batches[0].channels
        if all(b.channels == names for b in batches):
            channel = np.concatenate([b.channel for b in batches])
        else:
            index: dict[str, int] = {}
            for b in batches:
                for c in b.channels:
                    index.setdefault(c, len(index))
            names = tuple(index)
            channel = np.concatenate(
                [np.array([index[c] for c in b.channels], np.int16)[b.channel] for b in batches]
            )
        return FrameBatch(
            t=np.concatenate([b.t for b in batches]),
            can_id=np.concatenate([b.can_id for b in batches]),
            dlc=np.concatenate([b.dlc for b in batches]),
            data=np.concatenate([_pad(b.data, width) for b in batches]),
            channel=channel.astype(np.int16),
            channels=names,
            fd=np.concatenate([b.fd for b in batches]),
        )

    def canonical(self) -> FrameBatch:
        """The same frames with a canonical layout: 8 bytes wide unless a frame carries more,
        and only the channels used, sorted by name. Readers hand out canonical batches, so
        how a log was cut into blocks never shows in what they give."""
        data = self.data
        if data.shape[1] > CLASSIC_BYTES and not (self.dlc > CLASSIC_BYTES).any():
            data = np.ascontiguousarray(data[:, :CLASSIC_BYTES])
        used = np.unique(self.channel)
        names = tuple(self.channels[i] for i in used.tolist())
        channel, channels = self.channel, self.channels
        order = sorted(range(len(names)), key=names.__getitem__)
        if names != self.channels or order != list(range(len(names))):
            remap = np.zeros(len(self.channels), np.int16)
            remap[used[order]] = np.arange(len(order), dtype=np.int16)
            channel = remap[self.channel]
            channels = tuple(names[i] for i in order) or ("",)
        if data is self.data and channel is self.channel:
            return self
        return FrameBatch(self.t, self.can_id, self.dlc, data, channel, channels, self.fd)

    def take(self, idx: np.ndarray | slice) -> FrameBatch:
        return FrameBatch(
            self.t[idx],
            self.can_id[idx],
            self.dlc[idx],
            self.data[idx],
            self.channel[idx],
            self.channels,
            self.fd[idx],
        )


class FrameBuffer:
    """Frames appended batch by batch and taken from the front, in amortised O(new frames):
    the driver holds seconds of frames while the GPS catches up, and a replay appends to
    them thousands of times (concatenating all that is held at each append was a third of
    a 64-slot radar's replay). Frames are only ever written past the last one held, and
    room is made in new arrays, so a ``view`` handed out is never overwritten."""

    def __init__(self) -> None:
        self._names: dict[str, int] = {}
        self._start = 0  # first frame held
        self._end = 0  # one past the last
        self._width = CLASSIC_BYTES
        self._cap = 0
        self._alloc(1024)

    def _alloc(self, cap: int) -> None:
        """New arrays of ``cap`` frames, what is held moved to their front."""
        lo, hi = self._start, self._end
        old = (
            (self.t, self.can_id, self.dlc, self.data, self.channel, self.fd) if self._cap else None
        )
        self.t = np.empty(cap, np.float64)
        self.can_id = np.empty(cap, np.uint32)
        self.dlc = np.empty(cap, np.uint8)
        self.data = np.zeros((cap, self._width), np.uint8)
        self.channel = np.empty(cap, np.int16)
        self.fd = np.empty(cap, bool)
        if old is not None:
            n = hi - lo
            self.t[:n], self.can_id[:n], self.dlc[:n] = old[0][lo:hi], old[1][lo:hi], old[2][lo:hi]
            self.data[:n, : old[3].shape[1]] = old[3][lo:hi]
            self.channel[:n], self.fd[:n] = old[4][lo:hi], old[5][lo:hi]
        self._cap, self._start, self._end = cap, 0, hi - lo

    def __len__(self) -> int:
        return self._end - self._start

    def append(self, batch: FrameBatch) -> None:
        m = len(batch)
        if m == 0:
            return
        if batch.width > self._width:
            self._width = batch.width  # the rows widen once (the first CAN FD frame)
            self._alloc(self._cap)
        if self._end + m > self._cap:
            self._alloc(max(2 * (len(self) + m), 1024))
        remap = np.array(
            [self._names.setdefault(c, len(self._names)) for c in batch.channels], np.int16
        )
        sl = slice(self._end, self._end + m)
        self.t[sl] = batch.t
        self.can_id[sl] = batch.can_id
        self.dlc[sl] = batch.dlc
        self.data[sl, : batch.width] = batch.data
        self.channel[sl] = remap[batch.channel]
        self.fd[sl] = batch.fd
        self._end += m

    def times(self) -> np.ndarray:
        """The receive times of the frames held."""
        return self.t[self._start : self._end]

    def view(self, lo: int, hi: int) -> FrameBatch:
        """Frames [lo, hi) of those held (0: the first held)."""
        sl = slice(self._start + lo, self._start + hi)
        names = tuple(self._names) or ("",)
        return FrameBatch(
            self.t[sl],
            self.can_id[sl],
            self.dlc[sl],
            self.data[sl],
            self.channel[sl],
            names,
            self.fd[sl],
        )

    def drop(self, k: int) -> None:
        """Forgets the first ``k`` frames held."""
        self._start += min(k, len(self))
