"""Writes CAN frames as candump -L text, the log format canplayer replays.

One line per frame: ``(1700000000.123456) can0 60B#0011223344556677``; the id in 3 hex
digits for 11-bit frames and 8 for 29-bit (extended) ones, which is how candump, canplayer
and every reader tell the two apart; the payload as 2 upper-case hex digits per byte (none
for DLC 0). A can_id is extended when it carries CAN_EFF_FLAG (the FrameBatch convention,
agent.car.can_frames), or when it is above 0x7FF (which no 11-bit frame is), so an extended
0x60A is written ``0000060A`` and read back as the extended frame it was.

CAN FD frames are written as candump does: ``101##1`` then up to 64 bytes, the digit after
``##`` being the frame's flags (1: bit-rate switch, how FD radars send). Each frame's
interface name is its own where the frames come from several buses (``iface`` one name per
frame), so canplayer puts each back on its bus (``canplayer vcan0=can0 vcan1=can1``).

The lines are laid out in a fixed-width byte matrix with numpy and the padding cells masked
out, so writing a million frames takes a fraction of a second. The timestamp's microseconds
are rounded from the binary value like ``"%.6f"`` (it can differ from printf's only within
1e-10 s of a rounding boundary).
"""

from __future__ import annotations

import gzip
import io
from collections.abc import Sequence
from pathlib import Path
from typing import IO

import numpy as np

from agent.car.can_frames import CAN_EFF_FLAG, CAN_EFF_MASK, CAN_SFF_MASK, FD_BYTES, FD_LENGTHS

_HEXCHARS = np.frombuffer(b"0123456789ABCDEF", np.uint8)
_DIGITS = np.frombuffer(b"0123456789", np.uint8)
_CHUNK = 1 << 16
FD_FLAGS_BRS = 1  # the flags digit written after "##": bit-rate switch


def _as_payloads(
    data: np.ndarray | Sequence[bytes | bytearray], dlc: np.ndarray | Sequence[int] | None, n: int
) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(data, np.ndarray):
        d = np.asarray(data, np.uint8)
        if d.ndim != 2 or d.shape[0] != n or d.shape[1] > FD_BYTES:
            raise ValueError(f"data must be uint8 [n, <=64], not {d.shape}")
        width = 8 if d.shape[1] <= 8 else FD_BYTES
        if d.shape[1] < width:
            d = np.pad(d, ((0, 0), (0, width - d.shape[1])))
        lengths = np.full(n, data.shape[1], np.int64) if dlc is None else np.asarray(dlc)
    else:
        if len(data) != n:
            raise ValueError("data and t differ in length")
        lengths = np.fromiter((len(p) for p in data), np.int64, n)
        if (lengths > FD_BYTES).any():
            raise ValueError("CAN frames carry at most 64 bytes")
        width = 8 if n == 0 or lengths.max() <= 8 else FD_BYTES
        pad = bytes(width)
        d = np.frombuffer(b"".join(bytes(p) + pad[len(p) :] for p in data), np.uint8)
        d = d.reshape(n, width)
        if dlc is not None:
            lengths = np.asarray(dlc)
    lengths = np.asarray(lengths, np.int64)
    if lengths.shape != (n,) or (lengths < 0).any() or (lengths > d.shape[1]).any():
        raise ValueError(f"dlc must be n values in 0..{d.shape[1]}")
    return d, lengths


def _ifaces(iface: str | Sequence[str], n: int) -> tuple[list[bytes], np.ndarray]:
    """(names, index of each frame's name)."""
    names = [iface] if isinstance(iface, str) else None
    if names is not None:
        index = np.zeros(n, np.int64)
    else:
        arr = np.asarray(iface, dtype=object)
        if arr.shape != (n,):
            raise ValueError("iface must be one name or one per frame")
        uniq, index = np.unique(arr.astype(str), return_inverse=True)
        names = [str(u) for u in uniq]
    for name in names:
        # the readers split at whitespace and read ASCII only
        printable = name.isascii() and name.isprintable()
        if not name or not printable or any(c.isspace() for c in name):
            raise ValueError(f"bad interface name {name!r}")
    return [x.encode("ascii") for x in names], np.asarray(index, np.int64).reshape(n)


def format_candump(
    t: np.ndarray,
    can_id: np.ndarray,
    data: np.ndarray | Sequence[bytes | bytearray],
    dlc: np.ndarray | Sequence[int] | None = None,
    iface: str | Sequence[str] = "can0",
    fd: np.ndarray | Sequence[bool] | None = None,
) -> bytes:
    """The candump -L lines (each ending in a newline) of the frames, as ASCII bytes.
    ``iface``: one interface name, or one per frame; ``fd``: which frames are CAN FD (by
    default those with more than 8 bytes)."""
    t = np.asarray(t, np.float64)
    n = t.shape[0]
    can_id = np.asarray(can_id, np.int64)
    if can_id.shape != (n,):
        raise ValueError("t and can_id differ in length")
    if n == 0:
        return b""
    if not np.isfinite(t).all() or (t < 0).any():
        raise ValueError("timestamps must be finite and >= 0")
    ident = can_id & ~CAN_EFF_FLAG
    if (can_id < 0).any() or (ident > CAN_EFF_MASK).any():
        raise ValueError("CAN ids must be in 0..0x1FFFFFFF, with or without CAN_EFF_FLAG")
    names, which = _ifaces(iface, n)
    payload, lengths = _as_payloads(data, dlc, n)
    is_fd = lengths > 8 if fd is None else np.asarray(fd, bool).reshape(n) | (lengths > 8)
    if not np.isin(lengths[is_fd], FD_LENGTHS).all():
        raise ValueError(f"a CAN FD frame's length is one of {FD_LENGTHS}")
    ext = ((can_id & CAN_EFF_FLAG) != 0) | (ident > CAN_SFF_MASK)
    return b"".join(
        _format_chunk(t[i : i + _CHUNK], ident[i : i + _CHUNK], ext[i : i + _CHUNK],
                      payload[i : i + _CHUNK], lengths[i : i + _CHUNK], names,
                      which[i : i + _CHUNK], is_fd[i : i + _CHUNK])
        for i in range(0, n, _CHUNK)
    )  # fmt: skip


def _format_chunk(t, can_id, ext, payload, lengths, names: list[bytes], which, is_fd) -> bytes:
    n = t.shape[0]
    width = payload.shape[1]
    sec = np.floor(t)
    usec = np.rint((t - sec) * 1e6).astype(np.int64)  # t - sec is exact
    sec = sec.astype(np.int64) + (usec >= 1_000_000)
    usec = np.where(usec >= 1_000_000, usec - 1_000_000, usec)
    n_sec = max(1, len(str(int(sec.max()))))
    n_if = max(len(x) for x in names)
    table = np.zeros((len(names), n_if), np.uint8)
    for k, x in enumerate(names):
        table[k, : len(x)] = np.frombuffer(x, np.uint8)
    if_len = np.array([len(x) for x in names], np.int64)[which]
    fd_cols = np.empty((n, 2), np.uint8)
    fd_cols[:, 0] = ord("#")
    fd_cols[:, 1] = _HEXCHARS[FD_FLAGS_BRS]
    cols = [
        np.full((n, 1), ord("("), np.uint8),
        _decimal(sec, n_sec),  # 2: seconds, right-aligned, leading cells masked
        np.full((n, 1), ord("."), np.uint8),
        _decimal(usec, 6),
        np.frombuffer(b") ", np.uint8)[None, :].repeat(n, 0),
        table[which],  # the interface's name, its padding masked
        np.full((n, 1), ord(" "), np.uint8),
        _hex(can_id, 8),
        np.full((n, 1), ord("#"), np.uint8),
        fd_cols,  # "#" and the flags of a CAN FD frame, masked for a classic one
        _HEXCHARS[np.stack([payload >> 4, payload & 15], axis=2).reshape(n, 2 * width)],
        np.full((n, 1), ord("\n"), np.uint8),
    ]
    m = np.concatenate(cols, axis=1)
    keep = np.ones(m.shape, bool)
    # Leading zeros of the seconds (but its last digit).
    c0 = 1
    sec_digits = 1 + (sec[:, None] >= 10 ** np.arange(1, n_sec, dtype=np.int64)[None, :]).sum(1)
    j = np.arange(n_sec)[None, :]
    keep[:, c0 : c0 + n_sec] = j >= (n_sec - sec_digits)[:, None]
    c_if = 1 + n_sec + 1 + 6 + 2
    keep[:, c_if : c_if + n_if] = np.arange(n_if)[None, :] < if_len[:, None]
    c_id = c_if + n_if + 1
    keep[:, c_id : c_id + 5] = ext[:, None]  # 11-bit ids: 3 digits
    c_fd = c_id + 8 + 1
    keep[:, c_fd : c_fd + 2] = is_fd[:, None]
    c_data = c_fd + 2
    keep[:, c_data : c_data + 2 * width] = np.arange(2 * width)[None, :] < (2 * lengths)[:, None]
    return m[keep].tobytes()


def _decimal(v: np.ndarray, width: int) -> np.ndarray:
    p = 10 ** np.arange(width - 1, -1, -1, dtype=np.int64)
    return _DIGITS[(v[:, None] // p[None, :]) % 10]


def _hex(v: np.ndarray, width: int) -> np.ndarray:
    s = 4 * np.arange(width - 1, -1, -1, dtype=np.int64)
    return _HEXCHARS[(v[:, None] >> s[None, :]) & 15]


def write_candump(
    path_or_file: str | Path | IO,
    t: np.ndarray,
    can_id: np.ndarray,
    data_list_or_array: np.ndarray | Sequence[bytes | bytearray],
    dlc: np.ndarray | Sequence[int] | None = None,
    iface: str | Sequence[str] = "can0",
    fd: np.ndarray | Sequence[bool] | None = None,
) -> int:
    """Writes the frames as candump -L lines; returns the number of lines.

    ``path_or_file``: a path (``.gz`` is compressed; the file is replaced) or an open file,
    text or binary, which is appended to and left open. ``data_list_or_array``: a list of
    payloads (bytes), or a uint8 [n, k<=64] array with ``dlc`` per frame (default k).
    ``iface``: one interface name or one per frame; ``fd``: the CAN FD frames.
    """
    text = format_candump(t, can_id, data_list_or_array, dlc, iface, fd)
    if isinstance(path_or_file, str | Path):
        p = Path(path_or_file)
        opener = gzip.open if p.suffix.lower() == ".gz" else open
        with opener(p, "wb") as f:
            f.write(text)
    elif isinstance(path_or_file, io.TextIOBase):
        path_or_file.write(text.decode("ascii"))
    else:
        path_or_file.write(text)
    return int(np.asarray(t).shape[0])


def write_frames(path_or_file: str | Path | IO, batch) -> int:
    """A FrameBatch as candump -L lines, each frame on its own channel (an unnamed channel
    is written as can0)."""
    names = np.array([c or "can0" for c in batch.channels], dtype=object)
    iface = names[0] if len(names) == 1 else names[batch.channel]
    return write_candump(
        path_or_file, batch.t, batch.can_id, batch.data, batch.dlc, iface, batch.fd
    )
