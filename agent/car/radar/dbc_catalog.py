"""A DBC file as plain data: what the radar profiles read of it, without cantools.

The profiles (agent.car.radar.profile) need of a DBC its messages (name, id, 11- or 29-bit,
length, in the file's order) and the integer signals of each as bit fields: exactly what
``MessageLayout.from_message`` makes of a cantools ``Message``. Extracted once from a parsed
DBC, that is a few lists of numbers and names, which agent.car.radar.dbc_cache keeps as JSON
so that a later start neither imports cantools nor parses the file.

A message whose layout cannot be made (a signal that does not fit the bit-field scheme)
keeps the ValueError's text: it is raised when a profile asks for that message's layout,
as ``from_message`` would raise it, and not for a message no profile uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from agent.car.can_frames import CAN_EFF_FLAG, frame_key
from agent.car.radar.bitfields import BitField, MessageLayout

# A signal in JSON: these BitField attributes, in this order.
_FIELD_ATTRS = (
    "name", "start", "length", "big_endian", "signed", "scale", "offset", "minimum", "maximum",
)  # fmt: skip
_CANTOOLS_EXT = 0x80000000  # cantools' mark of a 29-bit id in its frame-id table
_CANTOOLS_SFF_MAX = 0x7FF  # cantools looks an id above this up as a 29-bit one


@dataclass(frozen=True)
class DbcMessage:
    """One message of a DBC: its integer, non-multiplexed signals, in the DBC's order."""

    name: str
    frame_id: int  # as in the DBC (cantools): without CAN_EFF_FLAG
    extended: bool
    length: int
    fields: tuple[BitField, ...] = ()
    error: str | None = None  # why its layout cannot be made (from_message's ValueError)

    @property
    def key(self) -> int:
        """Its id as a FrameBatch can_id (agent.car.radar.profile.message_key)."""
        return frame_key(self.frame_id, self.extended)

    def layout(self) -> MessageLayout:
        """What ``MessageLayout.from_message`` makes of it. Raises ValueError as that does."""
        if self.error is not None:
            raise ValueError(self.error)
        fields = {f.name: f for f in self.fields}
        return MessageLayout(self.name, self.frame_id, self.length, fields, self.extended)


@dataclass(frozen=True)
class DbcCatalog:
    """A DBC's messages, in the file's order, with cantools' two look-ups."""

    messages: tuple[DbcMessage, ...]

    @cached_property
    def by_name(self) -> dict[str, DbcMessage]:
        """Name -> message; the last of a repeated name, as in cantools' table."""
        return {m.name: m for m in self.messages}

    @cached_property
    def _by_cantools_id(self) -> dict[int, DbcMessage]:
        return {m.frame_id | (_CANTOOLS_EXT if m.extended else 0): m for m in self.messages}

    def by_frame_id(self, frame_id: int) -> DbcMessage | None:
        """cantools' ``get_message_by_frame_id`` (None for its KeyError): an id above 0x7FF
        is looked up among the 29-bit messages, a lower one among the 11-bit ones."""
        if frame_id > _CANTOOLS_SFF_MAX:
            frame_id |= _CANTOOLS_EXT
        return self._by_cantools_id.get(frame_id)


def catalog_from_database(db) -> DbcCatalog:
    """The catalog of a cantools ``Database`` (what from_message makes of each message)."""
    out = []
    for msg in db.messages:
        extended = bool(getattr(msg, "is_extended_frame", False))
        try:
            fields = tuple(MessageLayout.from_message(msg).fields.values())
            error = None
        except ValueError as e:
            fields, error = (), str(e)
        length = int(msg.length)
        out.append(DbcMessage(msg.name, int(msg.frame_id), extended, length, fields, error))
    return DbcCatalog(tuple(out))


# --- JSON -------------------------------------------------------------------------------------


def catalog_to_json(cat: DbcCatalog) -> list:
    """The catalog as JSON-ready lists (floats round-trip exactly through json)."""
    return [
        [
            m.name,
            m.frame_id,
            m.extended,
            m.length,
            m.error,
            [[getattr(f, a) for a in _FIELD_ATTRS] for f in m.fields],
        ]
        for m in cat.messages
    ]


def catalog_from_json(data: object) -> DbcCatalog:
    """The catalog that catalog_to_json wrote. Raises ValueError on anything else (a
    damaged or foreign file must not become a wrong decoder)."""
    if not isinstance(data, list):
        raise ValueError("not a list of messages")
    # Signals written alike (the ESR's Target1..Target64 each have the same eleven) become
    # one BitField: a frozen value, so nothing can tell, but building and checking each once
    # and comparing layouts by identity was most of a 64-slot radar's start.
    same: dict[str, BitField] = {}
    return DbcCatalog(tuple(_message(m, same) for m in data))


def _message(m: object, same: dict[str, BitField]) -> DbcMessage:
    if not (isinstance(m, list) and len(m) == 6):
        raise ValueError("a message is not [name, id, extended, length, error, signals]")
    name, frame_id, extended, length, error, fields = m
    if not (
        isinstance(name, str)
        and _is_int(frame_id)
        and 0 <= frame_id < CAN_EFF_FLAG
        and isinstance(extended, bool)
        and _is_int(length)
        and length >= 0
        and (error is None or isinstance(error, str))
        and isinstance(fields, list)
    ):
        raise ValueError(f"a malformed message: {m!r:.80}")
    return DbcMessage(
        name, frame_id, extended, length, tuple(_shared(f, same) for f in fields), error
    )


def _shared(f: object, same: dict[str, BitField]) -> BitField:
    """The BitField of ``f``, the one made before for a signal written the same way (its
    repr: -0.0 and 0.0, 1 and 1.0 stay apart)."""
    key = repr(f)
    got = same.get(key)
    if got is None:
        got = same[key] = _field(f)
    return got


def _field(f: object) -> BitField:
    if not (isinstance(f, list) and len(f) == len(_FIELD_ATTRS)):
        raise ValueError("a signal is not [name, start, length, big, signed, scale, ...]")
    name, start, length, big, signed, scale, offset, lo, hi = f
    if not (
        isinstance(name, str)
        and _is_int(start)
        and _is_int(length)
        and isinstance(big, bool)
        and isinstance(signed, bool)
        and _is_number(scale)
        and _is_number(offset)
        and (lo is None or _is_number(lo))
        and (hi is None or _is_number(hi))
    ):
        raise ValueError(f"a malformed signal: {f!r:.80}")
    lo, hi = (None if v is None else float(v) for v in (lo, hi))
    # BitField's own checks refuse a length or a start bit it cannot read
    return BitField(name, start, length, big, signed, float(scale), float(offset), lo, hi)


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)
