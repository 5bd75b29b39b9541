"""Signed occupancy messages: HMAC-SHA256 under a per-vehicle key.

Wire form. A signed message is the occupancy message (docs/formats.md §6 (messages)) with one
more field, ``"hmac"``: 64 lowercase hex digits, the HMAC-SHA256 under the vehicle's key
of the message's *canonical msgpack* without the ``"hmac"`` field. Canonical msgpack:

- every map's keys are strings, written in ascending order of their UTF-8 bytes, at every
  level; arrays keep their order;
- integers in their shortest msgpack form, every float as a float 64 (0xcb), strings as
  str (UTF-8), byte strings as bin, true / false / nil as themselves (what
  ``msgpack.packb(..., use_bin_type=True)`` writes for Python values).

The canonical form is computed from the decoded *values*, not from the bytes received, so
the message may travel as any msgpack encoding of the same values (or as JSON Lines, for
a message whose numbers JSON keeps: a float stays a float) and still verify. The key
names the vehicle: ``vehicle_id`` selects the key, so a vehicle cannot sign for another.
Replays of a whole signed message are caught by ``seq`` (ingest), not here.

Key file (TOML), read by ``parkagent fuse --keys FILE``, one entry a vehicle::

    # parkagent fusion keys: vehicle_id = hex HMAC-SHA256 key (at least 16 bytes)
    [keys]
    "probe-01" = "5f0c...64 hex digits..."

``parkagent fuse --keys FILE --add-key probe-01`` adds a random 32-byte key and prints it;
the vehicle gets the same line in its own key file.
"""

from __future__ import annotations

import hashlib
import hmac as hmac_mod
import re
import secrets
from pathlib import Path

import msgpack

from agent.model.atomic import write_atomic
from agent.model.bounds import MAX_DEPTH, parse_toml
from agent.model.errors import InputError

FIELD = "hmac"
MIN_KEY_BYTES = 16
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


class CanonicalError(ValueError):
    """A value that has no canonical form (a non-string map key, an unknown type)."""


_SCALARS = frozenset((type(None), bool, int, float, str, bytes))


def canonical_value(msg: dict) -> dict:
    """``msg`` without ``"hmac"``, every map's keys in ascending order (code point order
    is UTF-8 byte order), tuples as lists: what ``canonical_bytes`` packs.

    Built with an explicit stack, not by recursion, and refused beyond
    ``bounds.MAX_DEPTH`` levels: whatever a sender nests, checking its HMAC costs time
    linear in its size and never a RecursionError."""
    body = {k: v for k, v in msg.items() if k != FIELD}
    root: list = [None]
    stack: list[tuple[object, object, object, int]] = [(body, root, 0, 0)]
    while stack:
        v, parent, slot, depth = stack.pop()
        if depth >= MAX_DEPTH:
            raise CanonicalError(f"nested deeper than {MAX_DEPTH} levels")
        if isinstance(v, dict):
            for k in v:
                if type(k) is not str:
                    raise CanonicalError(f"map key {k!r:.40} is not a string")
            out: dict | list = {}
            items = [(k, v[k]) for k in sorted(v)]
        else:
            out = [None] * len(v)
            items = enumerate(v)
        parent[slot] = out
        for k, x in items:
            t = type(x)
            if t in _SCALARS:
                out[k] = x
            elif t is dict or t is list or t is tuple:
                out[k] = None  # the key's place in a map's order, filled when popped
                stack.append((x, out, k, depth + 1))
            elif isinstance(x, bool | int | float | str | bytes):  # a subclass (numpy's float64)
                out[k] = x
            else:
                raise CanonicalError(f"no canonical msgpack for a {t.__name__}")
    return root[0]


def canonical_bytes(msg: dict) -> bytes:
    """The bytes the HMAC covers: the canonical msgpack of ``msg`` without ``"hmac"``
    (msgpack's C packer, on a value at most ``MAX_DEPTH`` deep)."""
    value = canonical_value(msg)
    try:
        return msgpack.packb(value, use_bin_type=True)
    except (OverflowError, ValueError) as e:  # an int beyond 64 bits, a lone surrogate
        raise CanonicalError(str(e)) from None


def signature(msg: dict, key: bytes) -> str:
    return hmac_mod.new(key, canonical_bytes(msg), hashlib.sha256).hexdigest()


def sign(msg: dict, key: bytes) -> dict:
    """A copy of ``msg`` carrying its ``"hmac"`` (replacing any it had)."""
    out = {k: v for k, v in msg.items() if k != FIELD}
    out[FIELD] = signature(out, key)
    return out


def verify(msg: dict, key: bytes) -> bool:
    """True when ``msg["hmac"]`` is the HMAC of the rest under ``key`` (constant time)."""
    tag = msg.get(FIELD)
    if not isinstance(tag, str) or not _HEX64.match(tag):
        return False
    try:
        expected = signature(msg, key)
    except CanonicalError:
        return False
    return hmac_mod.compare_digest(expected, tag)


# --------------------------------------------------------------------------- keys


def parse_key(text: str, where: str, vehicle: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except (ValueError, TypeError):
        raise InputError(where, f"key of {vehicle!r} is not hex") from None
    if len(key) < MIN_KEY_BYTES:
        raise InputError(where, f"key of {vehicle!r} is shorter than {MIN_KEY_BYTES} bytes")
    return key


def load_keys(path: str | Path) -> dict[str, bytes]:
    """vehicle_id -> key from a key file (module docstring)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such key file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
    doc = parse_toml(text, path)
    table = doc.get("keys", {})
    if not isinstance(table, dict):
        raise InputError(path, '[keys] must be a table of vehicle_id = "hex key"')
    keys = {}
    for vid, value in table.items():
        if not isinstance(value, str):
            raise InputError(path, f"key of {vid!r} must be a hex string")
        keys[str(vid)] = parse_key(value, str(path), vid)
    return keys


def keys_to_toml(keys: dict[str, bytes]) -> str:
    import json

    lines = [
        "# parkagent fusion keys: vehicle_id = hex HMAC-SHA256 key (at least 16 bytes)",
        "[keys]",
    ]
    lines += [f'{json.dumps(vid)} = "{key.hex()}"' for vid, key in sorted(keys.items())]
    return "\n".join(lines) + "\n"


def write_keys(path: str | Path, keys: dict[str, bytes]) -> None:
    """Atomically, readable by the owner only (these are secrets)."""
    path = Path(path)
    try:
        write_atomic(path, keys_to_toml(keys).encode("utf-8"), mode=0o600)
    except OSError as e:
        raise InputError(path, f"cannot write: {e.strerror}") from None


def add_key(path: str | Path, vehicle_id: str) -> bytes:
    """Adds a fresh random key for ``vehicle_id`` to the key file (created if missing)."""
    path = Path(path)
    keys = load_keys(path) if path.exists() else {}
    if vehicle_id in keys:
        raise InputError(path, f"{vehicle_id!r} has a key already")
    key = secrets.token_bytes(32)
    keys[vehicle_id] = key
    write_keys(path, keys)
    return key
