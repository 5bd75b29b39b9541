"""Occupancy messages (docs/formats.md §6 (messages)): their schema, and reading and writing
them as a msgpack stream or JSON Lines. The car builds them (agent.car.message)."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import msgpack

from agent.model.errors import InputError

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


def iter_messages(data: bytes, where: str = "<messages>") -> Iterator[dict]:
    """Reads a msgpack stream or JSON Lines, telling them apart by the first byte."""
    head = data.lstrip()[:1]
    if not head:
        return
    if head == b"{":
        for i, line in enumerate(data.decode("utf-8", "replace").splitlines(), 1):
            if not line.strip():
                continue
            try:
                msg = json.loads(line)
            except json.JSONDecodeError as e:
                raise InputError(where, f"not JSON: {e.msg}", line=i) from None
            if not isinstance(msg, dict):
                raise InputError(where, "a message must be a JSON object", line=i)
            yield msg
        return
    unpacker = msgpack.Unpacker(io.BytesIO(data), raw=False, strict_map_key=False)
    n = 0
    try:
        for msg in unpacker:
            n += 1
            if not isinstance(msg, dict):
                raise InputError(where, f"message {n} is not a map")
            yield msg
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as e:
        raise InputError(where, f"broken msgpack after message {n}: {e}") from None


def read_messages(path: str | Path) -> list[dict]:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror}") from None
    return list(iter_messages(data, str(path)))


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


def read_occupancy_messages(path: str | Path) -> list[dict]:
    """``read_messages`` for a file a person named (``evaluate --messages``, ``plot``,
    ``parkagent messages``): a file that holds no message, or holds something other than
    occupancy messages (a stall map, a truth file), is an InputError that says what it
    holds, with the line (JSON Lines) or the message's number (msgpack)."""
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
    try:
        msgs = list(iter_messages(data, str(path)))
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
            where = {"line": lines[i]} if jsonl else {}
            n = "" if jsonl else f"message {i + 1}: "
            raise InputError(path, f"{n}{describe_document(msg)}, {want}", **where)
    return msgs
