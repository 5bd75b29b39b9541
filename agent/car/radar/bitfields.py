"""Vectorized DBC signal extraction and packing on uint8 [n, 8] payload arrays.

cantools decodes one frame at a time through Python objects: about 10 us per frame, too slow
for a replay at 100x real time. Here a signal is a shift and a mask on one 64-bit word per
frame, so a whole batch of frames decodes in a few numpy operations.

Bit numbering (as in DBC files):
- little-endian (Intel, ``@1``): the start bit is the LSB, bit ``8 * byte + k`` where k counts
  from the byte's LSB; the signal grows towards higher bytes.
- big-endian (Motorola, ``@0``): the start bit is the MSB, numbered the same way; the signal
  grows towards the LSB of the byte, then on into the MSB of the next byte.
Reading the 8 bytes as one big-endian word makes a Motorola signal a contiguous run of bits
(its LSB sits at word bit ``(7 - start // 8) * 8 + start % 8 - length + 1``); reading them as
one little-endian word does the same for an Intel signal (its LSB is word bit ``start``).

CAN FD payloads (up to 64 bytes): a signal that does not lie within the first 8 bytes is read
from the 8 bytes that start at its first byte (``byte_offset``: the byte of its LSB for
Intel, of its MSB for Motorola), with the same rules within that word. Signals in the first
8 bytes keep offset 0, so a classic message's signals still share one word per byte order.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from agent.car.can_frames import frame_key

_U64_ALL = np.uint64(0xFFFF_FFFF_FFFF_FFFF)


@dataclass(frozen=True)
class BitField:
    """One integer signal of a CAN payload, with its physical scaling."""

    name: str
    start: int  # DBC start bit (MSB for big-endian, LSB for little-endian)
    length: int  # bits, 1..64
    big_endian: bool
    signed: bool = False
    scale: float = 1.0
    offset: float = 0.0
    minimum: float | None = None  # physical range from the DBC, for clipping when packing
    maximum: float | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.length <= 64:
            raise ValueError(f"{self.name}: length {self.length} not in 1..64")
        if self.start < 0 or self.lsb < 0 or self.lsb + self.length > 64:
            raise ValueError(f"{self.name}: does not fit in 8 bytes from its first byte")

    @staticmethod
    def from_signal(sig) -> BitField:
        """From a cantools ``Signal`` (start, length, byte_order, is_signed, scale, offset)."""
        if getattr(sig, "is_float", False):
            raise ValueError(f"{sig.name}: float signals are not supported")
        return BitField(
            name=sig.name,
            start=int(sig.start),
            length=int(sig.length),
            big_endian=sig.byte_order == "big_endian",
            signed=bool(sig.is_signed),
            scale=float(sig.scale),
            offset=float(sig.offset),
            minimum=None if sig.minimum is None else float(sig.minimum),
            maximum=None if sig.maximum is None else float(sig.maximum),
        )

    @cached_property
    def byte_offset(self) -> int:
        """The payload byte where the signal's 8-byte word starts: 0 when the signal lies
        within the first 8 bytes (every classic signal), else its first byte."""
        if self.big_endian:
            in_first = self.start // 8 <= 7 and (7 - self.start // 8) * 8 + self.start % 8 >= (
                self.length - 1
            )
        else:
            in_first = self.start + self.length <= 64
        return 0 if in_first else self.start // 8

    @cached_property
    def lsb(self) -> int:
        """Bit index of the signal's LSB in its 64-bit word (big- or little-endian read of
        the 8 bytes from ``byte_offset``)."""
        byte = self.start // 8 - self.byte_offset
        if self.big_endian:
            return (7 - byte) * 8 + self.start % 8 - self.length + 1
        return byte * 8 + self.start % 8

    @cached_property
    def n_bytes(self) -> int:
        """The payload length a frame needs to carry this signal completely."""
        if self.big_endian:
            # The LSB's byte, counted from the front of the payload.
            return self.byte_offset + 8 - self.lsb // 8
        return (self.start + self.length - 1) // 8 + 1

    @cached_property
    def mask(self) -> np.uint64:
        return _U64_ALL if self.length == 64 else np.uint64((1 << self.length) - 1)

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1

    def raw(self, data: np.ndarray) -> np.ndarray:
        """Raw integer values (int64; two's complement applied for signed signals)."""
        return self.raw_from_word(_word(data, self.big_endian, self.byte_offset))

    def raw_from_word(self, word: np.ndarray) -> np.ndarray:
        u = (word >> np.uint64(self.lsb)) & self.mask
        if self.length == 64 and not self.signed:
            # Values >= 2**63 do not fit int64: such signals are not used by any radar we know.
            return u.astype(np.int64)
        v = u.astype(np.int64)
        if self.signed:
            v = np.where(v >= (1 << (self.length - 1)), v - (1 << self.length), v)
        return v

    def decode(self, data: np.ndarray) -> np.ndarray:
        """Physical values, float64: raw * scale + offset."""
        return self.to_physical(self.raw(data))

    def to_physical(self, raw: np.ndarray) -> np.ndarray:
        return raw.astype(np.float64) * self.scale + self.offset

    def to_raw(self, physical: np.ndarray | float) -> np.ndarray:
        """Physical -> raw (rounded, clipped to the DBC range and to what the bits can hold)."""
        p = np.asarray(physical, np.float64)
        if self.minimum is not None or self.maximum is not None:
            lo = -np.inf if self.minimum is None else self.minimum
            hi = np.inf if self.maximum is None else self.maximum
            p = np.clip(p, min(lo, hi), max(lo, hi))
        r = np.rint((p - self.offset) / self.scale)
        return np.clip(r, self.raw_min, self.raw_max).astype(np.int64)


def _word(data: np.ndarray, big_endian: bool, offset: int = 0) -> np.ndarray:
    """The 8 bytes from ``offset`` of each payload row as one 64-bit word (rows shorter than
    that read as zero-padded)."""
    d = np.asarray(data, dtype=np.uint8)
    if d.ndim != 2 or d.shape[1] < 8:
        raise ValueError(f"payloads must be uint8 [n, >=8], not {d.shape}")
    if offset + 8 > d.shape[1]:
        pad = np.zeros((d.shape[0], offset + 8), np.uint8)
        pad[:, : d.shape[1]] = d
        d = pad
    d = np.ascontiguousarray(d[:, offset : offset + 8])
    return d.view(">u8" if big_endian else "<u8")[:, 0].astype(np.uint64)


@dataclass(frozen=True)
class MessageLayout:
    """The integer signals of one message, for vectorized decoding and packing."""

    name: str
    frame_id: int  # as in the DBC (cantools): the id without CAN_EFF_FLAG
    length: int  # DLC from the DBC
    fields: dict[str, BitField]
    extended: bool = False  # a 29-bit message (cantools is_extended_frame)

    @staticmethod
    def from_message(msg) -> MessageLayout:
        """From a cantools ``Message``. Float and multiplexed signals are left out."""
        fields = {}
        for sig in msg.signals:
            if getattr(sig, "is_float", False) or getattr(sig, "multiplexer_ids", None):
                continue
            fields[sig.name] = BitField.from_signal(sig)
        extended = bool(getattr(msg, "is_extended_frame", False))
        return MessageLayout(msg.name, int(msg.frame_id), int(msg.length), fields, extended)

    def __getitem__(self, name: str) -> BitField:
        return self.fields[name]

    def __contains__(self, name: object) -> bool:
        return name in self.fields

    @property
    def can_id(self) -> int:
        """The message's id as a FrameBatch can_id (CAN_EFF_FLAG set when extended)."""
        return frame_key(self.frame_id, self.extended)

    @property
    def min_dlc(self) -> int:
        """Bytes a frame must carry so that every signal is complete."""
        return max((f.n_bytes for f in self.fields.values()), default=0)

    @property
    def width(self) -> int:
        """Bytes of a payload row for this message: 8 (classic) or 64 (CAN FD)."""
        return 8 if self.length <= 8 else 64

    def raw(self, data: np.ndarray, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        names = list(self.fields) if names is None else list(names)
        words: dict[tuple[bool, int], np.ndarray] = {}
        out = {}
        for n in names:
            f = self.fields[n]
            key = (f.big_endian, f.byte_offset)
            if key not in words:
                words[key] = _word(data, f.big_endian, f.byte_offset)
            out[n] = f.raw_from_word(words[key])
        return out

    def decode(self, data: np.ndarray, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Physical values (float64) of the named signals (all by default)."""
        return {n: self.fields[n].to_physical(r) for n, r in self.raw(data, names).items()}

    def pack_raw(self, raw: Mapping[str, np.ndarray | int], n: int | None = None) -> np.ndarray:
        """Packs raw integer values (arrays of n, or scalars) into uint8 [n, width] payloads
        (width 8, or 64 for a CAN FD message).

        Signals not named are 0. Values are masked to the signal's width (two's complement
        for negative values of signed signals).
        """
        if n is None:
            sizes = [np.size(v) for v in raw.values() if np.ndim(v) > 0]
            n = sizes[0] if sizes else 1
        words: dict[tuple[bool, int], np.ndarray] = {}
        for name, value in raw.items():
            f = self.fields[name]
            v = np.broadcast_to(np.asarray(value, np.int64), (n,))
            u = v.astype(np.uint64) & f.mask  # astype wraps negatives: two's complement
            key = (f.big_endian, f.byte_offset)
            if key not in words:
                words[key] = np.zeros(n, np.uint64)
            words[key] |= u << np.uint64(f.lsb)
        out = np.zeros((n, max(self.width, 8)), np.uint8)
        for (big, off), w in words.items():
            b = w.astype(">u8" if big else "<u8").view(np.uint8).reshape(n, 8)
            stop = min(off + 8, out.shape[1])
            out[:, off:stop] |= b[:, : stop - off]
        return out

    def pack(self, physical: Mapping[str, np.ndarray | float], n: int | None = None) -> np.ndarray:
        """Packs physical values (scaled, rounded, clipped to the DBC range) into [n, 8]."""
        return self.pack_raw({k: self.fields[k].to_raw(v) for k, v in physical.items()}, n)
