"""Occupancy messages (docs/formats.md §6 (messages)): their schema, and reading and writing
them as a msgpack stream or JSON Lines. The car builds them (agent.car.message)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import msgpack

from agent.model.bounds import check_tree, frame_records, starts_map, unpack_record
from agent.model.errors import InputError, SkipCounter

SCHEMA = "parkagent.occupancy/1"
FORMATS = ("msgpack", "jsonl")


def encode(msg: dict, fmt: str = "msgpack") -> bytes:
    if fmt == "msgpack":
        return msgpack.packb(msg, use_bin_type=True)
    if fmt == "jsonl":
        return (json.dumps(msg, separators=(",", ":")) + "\n").encode()
    raise ValueError(f"unknown message format {fmt!r}")


class MessageWriter:
    """Writes messages to a binary stream, flushed after each so a reader sees it whole."""

    def __init__(self, stream: BinaryIO, fmt: str = "msgpack"):
        if fmt not in FORMATS:
            raise ValueError(f"unknown message format {fmt!r}")
        self.stream = stream
        self.fmt = fmt
        self.count = 0

    def write(self, msg: dict) -> None:
        self.stream.write(encode(msg, self.fmt))
        self.stream.flush()
        self.count += 1


R_DAMAGED = "messages: damaged record"
R_TORN = "messages: torn tail"


def iter_messages(
    data: bytes, where: str = "<messages>", skips: SkipCounter | None = None
) -> Iterator[dict]:
    """Reads a msgpack stream or JSON Lines, telling them apart by the first byte.

    Every record is decoded with ``agent.model.bounds``' limits (size, depth, string keys,
    finite numbers). A damaged record (one that is not such a map, or a line that is not
    such a JSON object) is counted in ``skips`` and left out, and so is a torn tail (bytes
    that do not frame as msgpack); without ``skips`` either is an InputError naming the
    file. Whether a map is an occupancy message is the reader's to check
    (``validate_message``)."""
    head = data.lstrip()[:1]
    if not head:
        return
    if head == b"{":
        yield from _iter_jsonl(data, where, skips)
        return
    n = 0
    good = 0  # where the usable part ends
    for start, end in frame_records(data)[0]:
        if not starts_map(data, start):
            break  # not a record of ours (the zeros a power loss leaves): a torn tail
        n += 1
        good = end
        msg, why = unpack_record(data[start:end])
        if why is not None:
            if skips is None:
                raise InputError(where, f"message {n} (byte {start}) is damaged: {why}")
            skips.skip(R_DAMAGED, f"{where}: record {n} at byte {start} ({why})")
            continue
        yield msg
    if good < len(data):
        if skips is None:
            raise InputError(where, f"broken msgpack after message {n} (byte {good})")
        skips.skip(R_TORN, f"{where}: byte {good} ({len(data) - good} bytes)")


def _iter_jsonl(data: bytes, where: str, skips: SkipCounter | None) -> Iterator[dict]:
    for i, line in enumerate(data.decode("utf-8", "replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            msg = json.loads(line)
            why = check_tree(msg, wire=True)
        except json.JSONDecodeError as e:
            why = f"not JSON: {e.msg}"
        except (RecursionError, ValueError) as e:  # too deep; an integer of 4300+ digits
            why = f"not usable: {type(e).__name__}"
        if why is None and not isinstance(msg, dict):
            why = "a message must be a JSON object"
        if why is not None:
            if skips is None:
                raise InputError(where, why, line=i)
            skips.skip(R_DAMAGED, f"{where}:{i} ({why})")
            continue
        yield msg


def read_messages(path: str | Path, skips: SkipCounter | None = None) -> list[dict]:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror}") from None
    return list(iter_messages(data, str(path), skips))


# ------------------------------------------------------------------------- validation

MAX_ID_LEN = 64
MAX_STALLS = 10000  # a city block's worth; the fusion ingest refuses more
MAX_SEGMENT_S = 86400.0


def _is_num(v) -> bool:
    if not isinstance(v, int | float) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer too large for a float
        return False


def _is_id(v) -> bool:
    return isinstance(v, str) and 0 < len(v) <= MAX_ID_LEN and v.isprintable() and v.strip() == v


def validate_message(msg, tree_checked: bool = False) -> str | None:
    """None for a well-formed occupancy message (docs/formats.md §6), else why not (a
    counter reason). What every reader of messages from outside checks before use: the
    fusion ingest, the car's own map rebuilt from its spool, the evaluation.
    ``tree_checked``: the value came from ``agent.model.bounds.unpack_record`` (or
    ``iter_messages``), which checked its nesting, key types and numbers already."""
    if not isinstance(msg, dict):
        return "not a map"
    if msg.get("schema") != SCHEMA:
        return "wrong or missing schema"
    if not _is_id(msg.get("vehicle_id")):
        return "bad vehicle_id"
    seq = msg.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq < 2**63:
        return "bad seq"
    seg = msg.get("segment")
    if not isinstance(seg, dict):
        return "no segment"
    t0, t1 = seg.get("t_start"), seg.get("t_end")
    if not (_is_num(t0) and _is_num(t1)) or t0 <= 0:
        return "bad segment times"
    if not 0.0 <= t1 - t0 <= MAX_SEGMENT_S:
        return "bad segment times"
    stalls = msg.get("stalls")
    if not isinstance(stalls, list) or len(stalls) > MAX_STALLS:
        return "bad stalls"
    seen = set()
    for s in stalls:
        if not isinstance(s, dict) or not _is_id(s.get("id")):
            return "bad stall"
        if not isinstance(s.get("occupied"), bool):
            return "bad stall"
        p = s.get("p_occupied")
        if p is not None and not (_is_num(p) and 0.0 <= p <= 1.0):
            return "bad stall"
        if s["id"] in seen:
            return "duplicate stall"
        seen.add(s["id"])
    for key in ("gaps", "clusters"):
        if key in msg and not isinstance(msg[key], list):
            return f"bad {key}"
    # NaN anywhere (an unchecked field too) is malformed: a reader that trusts one number
    # of a message would trust the others.
    return None if tree_checked else check_tree(msg, wire=True)


def describe_document(doc) -> str:
    """What a JSON document that is not an occupancy message most likely is, for an error
    message ("a GeoJSON FeatureCollection (a stall map?)") rather than "not JSON"."""
    if not isinstance(doc, dict):
        return f"a JSON {type(doc).__name__}"
    schema = doc.get("schema")
    if doc.get("type") == "FeatureCollection":
        if schema == "parkagent.fusedmap/1":
            return "a fused map (GeoJSON from parkagent fuse)"
        return "a GeoJSON FeatureCollection (a stall map?)"
    if schema == "parkagent.calibration/1":
        return "a calibration file (parkagent calibrate)"
    if schema is None and isinstance(doc.get("stalls"), list):
        return "ground truth (a truth.json)"
    if isinstance(schema, str):
        return f"a document of schema {schema!r}"
    return "a JSON object without a 'schema'"


def read_occupancy_messages(path: str | Path, skips: SkipCounter | None = None) -> list[dict]:
    """``read_messages`` for a file a person named (``evaluate --messages``, ``plot``,
    ``parkagent messages``): a file that holds no message, or holds something other than
    occupancy messages (a stall map, a truth file), is an InputError that says what it
    holds, with the line (JSON Lines) or the message's number (msgpack). With ``skips``,
    damaged records and messages that do not validate are counted there and left out (a
    damaged spool record must not stop an evaluation); without, damage is an InputError."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, not a messages file") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror}") from None
    want = f"not occupancy messages (JSON Lines or msgpack of schema {SCHEMA!r})"
    if data.lstrip()[:1] in (b"{", b"["):
        # One JSON document (a stall map, a truth file) that is not a message: said so,
        # before its lines are read (and skipped, with ``skips``) as messages.
        try:
            doc = json.loads(data)
        except (ValueError, RecursionError):  # JSON Lines (or not JSON): read below
            doc = None
        if doc is not None and not (isinstance(doc, dict) and doc.get("schema") == SCHEMA):
            raise InputError(path, f"{describe_document(doc)}, {want}")
    skipped_before = skips.total() if skips is not None else 0
    try:
        msgs = list(iter_messages(data, str(path), skips))
    except InputError:
        try:
            doc = json.loads(data)
        except (ValueError, UnicodeDecodeError):
            raise  # neither JSON Lines nor one JSON document: the line-level error says where
        raise InputError(path, f"{describe_document(doc)}, {want}") from None
    if not msgs:
        what = "empty" if not data.strip() else "holds no message"
        raise InputError(path, f"{what}: no occupancy message to read")
    jsonl = data.lstrip()[:1] == b"{"
    lines = [i for i, ln in enumerate(data.splitlines(), 1) if ln.strip()] if jsonl else []
    for i, msg in enumerate(msgs):
        if msg.get("schema") != SCHEMA:
            # (Line numbers only while no damaged line was left out before it.)
            exact = skips is None or skips.total() == skipped_before
            where = {"line": lines[i]} if jsonl and exact else {}
            n = "" if jsonl else f"message {i + 1}: "
            raise InputError(path, f"{n}{describe_document(msg)}, {want}", **where)
    if skips is None:
        return msgs
    out = []
    for i, msg in enumerate(msgs, 1):
        why = validate_message(msg, tree_checked=True)
        if why is None:
            out.append(msg)
        else:
            skips.skip("messages: not a valid occupancy message", f"{path}: message {i} ({why})")
    return out
