"""Writes CAN frames as candump -L text, the log format canplayer replays.

One line per frame: ``(1700000000.123456) can0 60B#0011223344556677``; the id in 3 hex
digits for 11-bit frames and 8 for 29-bit (extended) ones, which is how candump, canplayer
and every reader tell the two apart; the payload as 2 upper-case hex digits per byte (none
for DLC 0). A can_id is extended when it carries CAN_EFF_FLAG (the FrameBatch convention,
agent.car.can_frames), or when it is above 0x7FF (which no 11-bit frame is), so an extended
0x60A is written ``0000060A`` and read back as the extended frame it was.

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

from agent.car.can_frames import CAN_EFF_FLAG, CAN_EFF_MASK, CAN_SFF_MASK

_HEXCHARS = np.frombuffer(b"0123456789ABCDEF", np.uint8)
_DIGITS = np.frombuffer(b"0123456789", np.uint8)
_CHUNK = 1 << 16


def _as_payloads(
    data: np.ndarray | Sequence[bytes | bytearray], dlc: np.ndarray | Sequence[int] | None, n: int
) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(data, np.ndarray):
        d = np.asarray(data, np.uint8)
        if d.ndim != 2 or d.shape[0] != n or d.shape[1] > 8:
            raise ValueError(f"data must be uint8 [n, <=8], not {d.shape}")
        if d.shape[1] < 8:
            d = np.pad(d, ((0, 0), (0, 8 - d.shape[1])))
        lengths = np.full(n, data.shape[1], np.int64) if dlc is None else np.asarray(dlc)
    else:
        if len(data) != n:
            raise ValueError("data and t differ in length")
        lengths = np.fromiter((len(p) for p in data), np.int64, n)
        if (lengths > 8).any():
            raise ValueError("classic CAN frames carry at most 8 bytes")
        pad = bytes(8)
        d = np.frombuffer(b"".join(bytes(p) + pad[len(p) :] for p in data), np.uint8)
        d = d.reshape(n, 8)
        if dlc is not None:
            lengths = np.asarray(dlc)
    lengths = np.asarray(lengths, np.int64)
    if lengths.shape != (n,) or (lengths < 0).any() or (lengths > 8).any():
        raise ValueError("dlc must be n values in 0..8")
    return d, lengths


def format_candump(
    t: np.ndarray,
    can_id: np.ndarray,
    data: np.ndarray | Sequence[bytes | bytearray],
    dlc: np.ndarray | Sequence[int] | None = None,
    iface: str = "can0",
) -> bytes:
    """The candump -L lines (each ending in a newline) of the frames, as ASCII bytes."""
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
    if not iface or not (iface.isascii() and iface.isprintable()) or " " in iface:
        raise ValueError(f"bad interface name {iface!r}")  # the readers split at whitespace
    payload, lengths = _as_payloads(data, dlc, n)
    ext = ((can_id & CAN_EFF_FLAG) != 0) | (ident > CAN_SFF_MASK)
    return b"".join(
        _format_chunk(t[i : i + _CHUNK], ident[i : i + _CHUNK], ext[i : i + _CHUNK],
                      payload[i : i + _CHUNK], lengths[i : i + _CHUNK], iface.encode("ascii"))
        for i in range(0, n, _CHUNK)
    )  # fmt: skip


def _format_chunk(t, can_id, ext, payload, lengths, iface: bytes) -> bytes:
    n = t.shape[0]
    sec = np.floor(t)
    usec = np.rint((t - sec) * 1e6).astype(np.int64)  # t - sec is exact
    sec = sec.astype(np.int64) + (usec >= 1_000_000)
    usec = np.where(usec >= 1_000_000, usec - 1_000_000, usec)
    n_sec = max(1, len(str(int(sec.max()))))
    cols = [
        np.full((n, 1), ord("("), np.uint8),
        _decimal(sec, n_sec),  # 2: seconds, right-aligned, leading cells masked
        np.full((n, 1), ord("."), np.uint8),
        _decimal(usec, 6),
        np.frombuffer(b") " + iface + b" ", np.uint8)[None, :].repeat(n, 0),
        _hex(can_id, 8),
        np.full((n, 1), ord("#"), np.uint8),
        _HEXCHARS[np.stack([payload >> 4, payload & 15], axis=2).reshape(n, 16)],
        np.full((n, 1), ord("\n"), np.uint8),
    ]
    m = np.concatenate(cols, axis=1)
    keep = np.ones(m.shape, bool)
    # Leading zeros of the seconds (but its last digit).
    c0 = 1
    sec_digits = 1 + (sec[:, None] >= 10 ** np.arange(1, n_sec, dtype=np.int64)[None, :]).sum(1)
    j = np.arange(n_sec)[None, :]
    keep[:, c0 : c0 + n_sec] = j >= (n_sec - sec_digits)[:, None]
    c_id = 1 + n_sec + 1 + 6 + 2 + len(iface) + 1
    keep[:, c_id : c_id + 5] = ext[:, None]  # 11-bit ids: 3 digits
    c_data = c_id + 8 + 1
    keep[:, c_data : c_data + 16] = np.arange(16)[None, :] < (2 * lengths)[:, None]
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
    iface: str = "can0",
) -> int:
    """Writes the frames as candump -L lines; returns the number of lines.

    ``path_or_file``: a path (``.gz`` is compressed; the file is replaced) or an open file,
    text or binary, which is appended to and left open. ``data_list_or_array``: a list of
    payloads (bytes), or a uint8 [n, k<=8] array with ``dlc`` per frame (default k).
    """
    text = format_candump(t, can_id, data_list_or_array, dlc, iface)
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
