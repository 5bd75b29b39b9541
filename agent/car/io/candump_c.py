"""The candump reader's compiled fast path (agent/car/io/_candump.c), loaded through ctypes.

It parses the plain form of a candump line (the one candump -L writes) and leaves every other
line to canlog.py's numpy and general parsers, which it equals on the lines it takes. Optional
as the detection's kernels are (agent.car.detect.kernels): without a C compiler at install, or
with PARKAGENT_KERNELS=numpy, ``parse_block`` returns None and the numpy path reads the log.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np

from agent.car import cext

MAX_NAMES = 64  # distinct interface names a block may hold on this path (_candump.c)
# Payload rows: classic frames' 8 bytes, or CAN FD's 64 for a block with an FD frame in it
# (the C function stops at the first and is called again: writing 64 bytes a row for
# every classic frame cost a 64-slot radar's log more than parsing it).
CLASSIC_WIDTH, FD_WIDTH = 8, 64
WIDER = -2  # what the C function returns at a frame too wide for the rows
TOO_MANY = -1  # ... at more lines than the arrays hold
# Rows allocated per byte of a block, before any counting: a candump line of a frame is
# 30 bytes or more; a block of shorter lines (blank, damaged) is counted and parsed again.
# (Counting the newlines first cost a 64-slot radar's log a fifth of its parse.)
BYTES_PER_LINE_GUESS = 16


def _load():
    lib = cext.load("agent.car.io._candump")
    if lib is None:
        return None
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.parkagent_candump_block.argtypes = [p, i64, i64, i64] + [p] * 12
    lib.parkagent_candump_block.restype = i64
    return lib


LIB = _load()


@dataclass
class ParsedBlock:
    starts: np.ndarray  # int64 [n], each line's first byte
    ends: np.ndarray  # int64 [n], its newline
    ok: np.ndarray  # bool [n], parsed here; the other fields hold only where ok
    t: np.ndarray  # float64 [n]
    can_id: np.ndarray  # uint32 [n], with CAN_EFF_FLAG for 8-digit ids
    nbytes: np.ndarray  # uint8 [n]
    fd: np.ndarray  # bool [n]
    data: np.ndarray  # uint8 [n, 8] (a block with a CAN FD frame: [n, 64]), zero past nbytes
    name: np.ndarray  # int16 [n], index into names
    names: list[bytes]  # the interface names met, in order


def parse_block(block: bytes) -> ParsedBlock | None:
    """The lines of ``block`` (whole lines, each ending in a newline); None where the
    compiled path is not there."""
    if LIB is None:
        return None
    cap = len(block) // BYTES_PER_LINE_GUESS + 1
    counted = False
    width = CLASSIC_WIDTH
    buf = np.frombuffer(block, np.uint8)
    name_lo = np.empty(MAX_NAMES, np.int64)
    name_len = np.empty(MAX_NAMES, np.int64)
    n_names = np.zeros(1, np.int64)
    while True:
        starts = np.empty(cap, np.int64)
        ends = np.empty(cap, np.int64)
        ok = np.empty(cap, np.uint8)
        t = np.empty(cap, np.float64)
        can_id = np.empty(cap, np.uint32)
        nbytes = np.empty(cap, np.uint8)
        fd = np.empty(cap, np.uint8)
        data = np.empty((cap, width), np.uint8)
        name = np.empty(cap, np.int16)
        arrays = (starts, ends, ok, t, can_id, nbytes, fd, data, name, name_lo, name_len, n_names)
        n = LIB.parkagent_candump_block(
            buf.ctypes.data, len(block), cap, width, *(a.ctypes.data for a in arrays)
        )
        if n == WIDER and width == CLASSIC_WIDTH:
            width = FD_WIDTH
        elif n == TOO_MANY and not counted:
            cap, counted = block.count(b"\n"), True
        else:
            break
    if n < 0:  # cannot be (the lines were counted): the numpy path reads this block
        return None
    if n < cap:
        starts, ends, ok, t, can_id = starts[:n], ends[:n], ok[:n], t[:n], can_id[:n]
        nbytes, fd, data, name = nbytes[:n], fd[:n], data[:n], name[:n]
    k = int(n_names[0])
    names = [
        block[a : a + b] for a, b in zip(name_lo[:k].tolist(), name_len[:k].tolist(), strict=True)
    ]
    return ParsedBlock(
        starts, ends, ok.view(bool), t, can_id, nbytes, fd.view(bool), data, name, names
    )
