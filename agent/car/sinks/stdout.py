"""JSON Lines on stdout, for a person watching (or the journal, under systemd)."""

from __future__ import annotations

import sys
from collections import Counter
from typing import TextIO

from agent.car.sinks import errno_name
from agent.model.messages import encode


class StdoutSink:
    """One compact JSON object per line, flushed at each line: a person running
    ``parkagent run`` (or ``journalctl -fu parkagent``) sees a message the moment it is
    made, whatever buffering the stream has. A closed pipe (``| head``) is counted and
    ends this sink's output; the agent goes on."""

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream if stream is not None else sys.stdout
        self.written = 0
        self.errors: Counter[str] = Counter()
        self._broken = False

    def write(self, msg: dict) -> None:
        if self._broken:
            self.errors["not written (stream closed)"] += 1
            return
        line = encode(msg, "jsonl").decode("utf-8")
        try:
            self.stream.write(line)
            self.stream.flush()
        except (BrokenPipeError, ValueError) as e:
            # ValueError: "I/O operation on closed file".
            self._broken = True
            self.errors["EPIPE" if isinstance(e, BrokenPipeError) else "closed"] += 1
            return
        except OSError as e:
            self.errors[errno_name(e)] += 1
            return
        self.written += 1

    def flush(self) -> None:
        if not self._broken:
            try:
                self.stream.flush()
            except (OSError, ValueError):
                self._broken = True

    def close(self) -> None:
        """Flushes; the stream belongs to the caller (normally sys.stdout) and stays open."""
        self.flush()

    def stats(self) -> dict:
        return {"written": self.written, "errors": dict(self.errors)}
