"""Vector BLF files checked before python-can reads them.

python-can's BLFReader (the format's reader we use, as for .asc and .trc) has two ways to
be stopped by a damaged or hostile file: an object inside a container whose size field is
0 makes its inner loop yield the same message forever (a hang that fills memory), and a
container is inflated without a limit (a few KB of deflate can claim gigabytes). The walk
here goes through the file as that reader will, each container inflated with a limit, and
returns how much of the file it can be given: everything before the first container that
holds such an object or inflates beyond ``MAX_CONTAINER_BYTES``. What lies beyond is the
caller's "unreadable rest", counted.

The walk mirrors python-can 4's reader (can/io/blf.py): the file header's own size, then
objects of a 16-byte base header ("LOBJ", header size, version, object size, type) padded
to 4 bytes; a LOG_CONTAINER (type 10) holds, stored or deflated, a stream of such objects
that may continue from one container into the next.
"""

from __future__ import annotations

import io
import struct
import zlib
from typing import BinaryIO

FILE_HEADER = struct.Struct("<4sLBBBBBBBBQQLL8H8H")
OBJ_HEADER = struct.Struct("<4sHHLL")
CONTAINER = struct.Struct("<H6xL4x")
LOG_CONTAINER = 10
NO_COMPRESSION = 0
ZLIB_DEFLATE = 2
# Vector's tools and python-can write containers of 128 KiB; one that inflates beyond
# this is not a log of a bus.
MAX_CONTAINER_BYTES = 16 << 20


def safe_length(f: BinaryIO) -> tuple[int | None, str | None]:
    """(bytes from the start of ``f`` that python-can can read without hanging or
    inflating beyond the limit, why it must stop there); (None, None): all of it."""
    head = f.read(FILE_HEADER.size)
    if len(head) < FILE_HEADER.size:
        return None, None  # python-can's own error (counted by the caller)
    header_size = FILE_HEADER.unpack(head)[1]
    pos = FILE_HEADER.size + _skip(f, header_size - FILE_HEADER.size)
    tail = b""
    while True:
        start = pos
        base = f.read(OBJ_HEADER.size)
        if len(base) < OBJ_HEADER.size:
            return None, None
        signature, _, _, obj_size, obj_type = OBJ_HEADER.unpack(base)
        if signature != b"LOBJ":
            return None, None  # python-can stops here with an error of its own
        body = f.read(obj_size - OBJ_HEADER.size) if obj_size >= OBJ_HEADER.size else f.read()
        pos += OBJ_HEADER.size + len(body) + _skip(f, obj_size % 4)
        if obj_type != LOG_CONTAINER or len(body) < CONTAINER.size:
            continue
        method = CONTAINER.unpack_from(body)[0]
        data = body[CONTAINER.size :]
        if method == ZLIB_DEFLATE:
            z = zlib.decompressobj()
            try:
                data = z.decompress(data, MAX_CONTAINER_BYTES)
            except zlib.error:
                return None, None  # python-can raises the same, and stops
            if z.unconsumed_tail:
                return start, f"a container inflates beyond {MAX_CONTAINER_BYTES} bytes"
        elif method != NO_COMPRESSION:
            continue
        tail, stuck = _walk(tail + data)
        if stuck:
            return start, "an object of size 0 (python-can would read it forever)"


def _skip(f: BinaryIO, n: int) -> int:
    return len(f.read(n)) if n > 0 else 0


def _walk(data: bytes) -> tuple[bytes, bool]:
    """The objects of a container's stream as python-can walks them: (what it keeps for
    the next container, whether it meets an object it would never get past)."""
    pos = 0
    n = len(data)
    while True:
        found = data.find(b"LOBJ", pos, pos + 8)
        if found < 0:
            return data[pos:], False  # the rest continues in the next container (or junk)
        if found + OBJ_HEADER.size > n:
            return data[pos:], False
        obj_size = OBJ_HEADER.unpack_from(data, found)[3]
        if obj_size == 0:
            return b"", True
        if found + obj_size > n:
            return data[found:], False
        pos = found + obj_size


class LimitedReader(io.RawIOBase):
    """The first ``limit`` bytes of a binary file, as a file."""

    def __init__(self, f: BinaryIO, limit: int):
        self._f = f
        self._left = limit

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        n = min(len(b), self._left)
        if n <= 0:
            return 0
        data = self._f.read(n)
        b[: len(data)] = data
        self._left -= len(data)
        return len(data)

    def close(self) -> None:
        self._f.close()
        super().close()
