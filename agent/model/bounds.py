"""Bounds on what outsiders' bytes can make us build: sizes checked while decoding, nesting
depth and types checked after, without recursion.

msgpack, JSON and TOML decoders all build nested Python values, and everything that walks
those values afterwards (a canonical form for the HMAC, a schema check, a copy) would
recurse as deep as the input nests: 500 levels of ``[[[...]]]`` in one datagram used to
stop the fusion service with a RecursionError. So every value decoded from outside input
passes ``check_tree`` first (an explicit stack, no recursion), and the decoders run with
their own size limits (msgpack's ``max_*_len``) so that no header can ask for more
memory than the bytes that carry it.

- ``unpack_record``: one msgpack record (a datagram, a spool record, a broker payload) ->
  the value or why not (a counter reason): never an exception.
- ``frame_records``: where the msgpack records of a byte string begin and end (the
  framing of a spool file), without building them; ``starts_map`` tells a record of ours
  from the noise of a torn file.
- ``parse_json`` / ``parse_toml``: a file's text -> its document, or InputError naming
  the file (too deep, a number too long to read, not JSON/TOML).
"""

from __future__ import annotations

import json
import math
import tomllib

import msgpack

from agent.model.errors import InputError

# Deeper than any format of ours by far (a GeoJSON corner is 7 levels down, a message's
# gap corner 4), and far from Python's recursion limit for whatever walks the value.
MAX_DEPTH = 32
# msgpack limits per record. A message has a dozen keys, at most MAX_ITEMS stalls (the
# ingest's cap), ids of at most 64 characters; anything beyond is not a message of ours.
MAX_ITEMS = 10000
MAX_MAP_KEYS = 256
MAX_STR_BYTES = 4096
# The largest record we decode at all: a message with MAX_ITEMS stalls and long ids is
# about 1 MB of msgpack.
MAX_RECORD_BYTES = 2 << 20
_UNPACK_LIMITS = {
    "max_str_len": MAX_STR_BYTES,
    "max_bin_len": MAX_STR_BYTES,
    "max_array_len": MAX_ITEMS,
    "max_map_len": MAX_MAP_KEYS,
    "max_ext_len": 0,  # no extension types (timestamps, ...) in a message
}
R_TOO_DEEP = f"nested deeper than {MAX_DEPTH} levels"
R_KEY_TYPE = "a map key is not a string"
R_NOT_FINITE = "a number is not finite (NaN or infinity)"
R_TYPE = "a value of a type messages do not carry"
R_BIG_INT = "an integer beyond msgpack's 64 bits"
_INT_MIN, _INT_MAX = -(2**63), 2**64 - 1


_PLAIN = frozenset((type(None), bool, str, bytes))


def check_tree(value: object, max_depth: int = MAX_DEPTH, wire: bool = False) -> str | None:
    """None when ``value`` nests at most ``max_depth`` containers deep and, with ``wire``
    (a message), holds only msgpack's plain types, string map keys and finite numbers;
    else the reason, for a counter or an error message. Iterative: any depth is safe."""
    stack = [(value, 0)]
    while stack:
        v, depth = stack.pop()
        t = type(v)
        if t is dict or t is list or t is tuple:
            if depth >= max_depth:
                return R_TOO_DEEP
            if t is dict:
                if wire and not all(type(k) is str for k in v):
                    return R_KEY_TYPE
                items = v.values()
            else:
                items = v
            for x in items:
                tx = type(x)
                if tx is dict or tx is list or tx is tuple:
                    stack.append((x, depth + 1))
                elif not wire or tx in _PLAIN:
                    continue
                elif tx is int:
                    if not _INT_MIN <= x <= _INT_MAX:  # JSON's can be 4,300 digits long
                        return R_BIG_INT
                elif tx is float:
                    if not math.isfinite(x):
                        return R_NOT_FINITE
                elif (why := _wire_scalar(x)) is not None:
                    return why
        elif wire and (why := _wire_scalar(v)) is not None:
            return why
    return None


def _wire_scalar(v: object) -> str | None:
    if isinstance(v, float):
        return None if math.isfinite(v) else R_NOT_FINITE
    if isinstance(v, int) and not isinstance(v, bool):
        return None if _INT_MIN <= v <= _INT_MAX else R_BIG_INT
    if v is None or isinstance(v, bool | str | bytes):
        return None
    if isinstance(v, dict | list | tuple):
        return R_TYPE  # a subclass: not what a decoder builds
    return R_TYPE


def unpack_record(data: bytes) -> tuple[object, str | None]:
    """(the one msgpack value of ``data``, None) or (None, why it is not one we take):
    sizes bounded while decoding, then ``check_tree`` with string keys and finite numbers.
    Never raises for any bytes."""
    if not data:
        return None, "empty record"
    if len(data) > MAX_RECORD_BYTES:
        return None, "record too big"
    try:
        # strict_map_key=False: a non-string key is refused below, with its own reason,
        # instead of as "not msgpack"; an unhashable one (a map as a key) is a TypeError.
        value = msgpack.unpackb(data, raw=False, strict_map_key=False, **_UNPACK_LIMITS)
    except msgpack.ExtraData:
        return None, "trailing bytes after the message"
    except (ValueError, msgpack.FormatError, msgpack.StackError, TypeError):
        # ValueError covers the limits ("exceeds max_array_len"), StackError the C
        # decoder's own depth limit, TypeError an unhashable (map or array) map key.
        return None, "not msgpack"
    why = check_tree(value, wire=True)
    if why is not None:
        return None, why
    return value, None


def frame_records(
    data: bytes, max_records: int | None = None
) -> tuple[list[tuple[int, int]], bool]:
    """The (start, end) of each whole msgpack record at the start of ``data``, in order
    (at most ``max_records``), found without building them; and whether what follows the
    last one is broken (bytes that are not msgpack, or nested beyond the decoder's own
    stack) rather than merely cut off (a record the writer has not finished) or nothing."""
    unpacker = msgpack.Unpacker(max_buffer_size=max(len(data), 1))
    unpacker.feed(data)
    spans: list[tuple[int, int]] = []
    start = 0
    while max_records is None or len(spans) < max_records:
        try:
            unpacker.skip()
        except msgpack.OutOfData:
            return spans, False
        except (ValueError, msgpack.FormatError, msgpack.StackError):
            return spans, True
        end = unpacker.tell()
        spans.append((start, end))
        start = end
    return spans, False


def starts_map(data: bytes, offset: int) -> bool:
    """Whether the msgpack record at ``offset`` is a map (fixmap, map 16, map 32): a
    message, however damaged inside, and not the zeros or noise of a torn file."""
    b = data[offset]
    return 0x80 <= b <= 0x8F or b in (0xDE, 0xDF)


def parse_json(text: str, where: object) -> object:
    """A JSON document, or InputError naming ``where`` (with the line for a syntax error).
    Depth checked: what reads the document afterwards may walk it recursively."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(where, f"not JSON: {e.msg} (column {e.colno})", line=e.lineno) from None
    except RecursionError:
        raise InputError(where, f"not usable: {R_TOO_DEEP}") from None
    except ValueError as e:  # an integer of more digits than Python converts (4300)
        raise InputError(where, f"not usable: {e}") from None
    why = check_tree(doc)
    if why is not None:
        raise InputError(where, f"not usable: {why}")
    return doc


def parse_toml(text: str, where: object) -> dict:
    """A TOML document, or InputError naming ``where`` (tomllib's message keeps its line
    and column)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(where, f"not valid TOML: {e}") from None
    except RecursionError:
        raise InputError(where, f"not usable: {R_TOO_DEEP}") from None
    except ValueError as e:  # an integer of more digits than Python converts
        raise InputError(where, f"not usable: {e}") from None
    why = check_tree(doc)
    if why is not None:
        raise InputError(where, f"not usable: {why}")
    return doc
