"""A message stream on a file the caller opened: the replay's sink (msgpack, what the car
sends, or JSON Lines)."""

from __future__ import annotations

from collections import Counter
from typing import BinaryIO

from agent.model.messages import FORMATS, encode


class FileSink:
    """Writes each message to a binary stream and flushes it, so that a reader never sees
    half a message. The stream belongs to the caller (an atomic output file, or stdout):
    ``close`` flushes it and leaves it open. A write error is raised, not counted: a
    replay's output is all it makes."""

    def __init__(self, stream: BinaryIO, fmt: str = "msgpack"):
        if fmt not in FORMATS:
            raise ValueError(f"unknown message format {fmt!r}")
        self.stream = stream
        self.fmt = fmt
        self.written = 0
        self.errors: Counter[str] = Counter()

    def write(self, msg: dict) -> None:
        self.stream.write(encode(msg, self.fmt))
        self.stream.flush()
        self.written += 1

    def flush(self) -> None:
        self.stream.flush()

    def close(self) -> None:
        self.flush()

    def stats(self) -> dict:
        return {"written": self.written, "errors": dict(self.errors)}
