"""A batch of classic CAN frames as arrays: the unit that sources hand to the pipeline.

Per-frame Python objects are too slow for a replay at 100x real time, so every source
(log file, SocketCAN) hands over frames in batches of parallel numpy arrays.

``can_id`` follows the SocketCAN (and cantools) convention: an 11-bit (standard) frame's
id as is (0..0x7FF), a 29-bit (extended) frame's id with CAN_EFF_FLAG set. The two formats
are different frames on the bus, even with the same number: another ECU's extended
0x0000060A is not the radar's 11-bit 0x60A, and without the flag the two would look the
same. A value > 0x7FF without the flag never occurs in a batch (no 11-bit frame has it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# linux/can.h
CAN_EFF_FLAG = 0x80000000  # set in can_id: a 29-bit (extended) frame
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF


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


@dataclass(frozen=True)
class FrameBatch:
    t: np.ndarray  # float64 [n], receive time, seconds since the epoch (host clock)
    can_id: np.ndarray  # uint32 [n], 11-bit id, or 29-bit id | CAN_EFF_FLAG
    dlc: np.ndarray  # uint8 [n], number of data bytes (0..8)
    data: np.ndarray  # uint8 [n, 8], payload, zero padded past dlc

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @staticmethod
    def empty() -> FrameBatch:
        return FrameBatch(
            t=np.empty(0, np.float64),
            can_id=np.empty(0, np.uint32),
            dlc=np.empty(0, np.uint8),
            data=np.empty((0, 8), np.uint8),
        )

    @staticmethod
    def from_lists(
        t: list[float], can_id: list[int], payloads: list[bytes | bytearray]
    ) -> FrameBatch:
        n = len(t)
        data = np.zeros((n, 8), np.uint8)
        dlc = np.zeros(n, np.uint8)
        for i, p in enumerate(payloads):
            k = min(len(p), 8)
            dlc[i] = k
            if k:
                data[i, :k] = np.frombuffer(bytes(p[:k]), np.uint8)
        return FrameBatch(
            t=np.asarray(t, np.float64), can_id=np.asarray(can_id, np.uint32), dlc=dlc, data=data
        )

    @staticmethod
    def concat(batches: list[FrameBatch]) -> FrameBatch:
        batches = [b for b in batches if len(b)]
        if not batches:
            return FrameBatch.empty()
        if len(batches) == 1:
            return batches[0]
        return FrameBatch(
            t=np.concatenate([b.t for b in batches]),
            can_id=np.concatenate([b.can_id for b in batches]),
            dlc=np.concatenate([b.dlc for b in batches]),
            data=np.concatenate([b.data for b in batches]),
        )

    def take(self, idx: np.ndarray | slice) -> FrameBatch:
        return FrameBatch(self.t[idx], self.can_id[idx], self.dlc[idx], self.data[idx])
