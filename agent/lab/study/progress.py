"""Progress lines on stderr for the long study: what runs now, how far, how long so far."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    def __init__(self, stream: TextIO | None = None, quiet: bool = False):
        self.stream = stream if stream is not None else sys.stderr
        self.quiet = quiet
        self.t0 = time.monotonic()
        self.stage_t0 = self.t0
        self.timings: dict[str, float] = {}
        self._stage: str | None = None

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.t0

    def stage(self, name: str) -> None:
        """Starts a named stage (its time goes to ``timings``)."""
        self._close_stage()
        self._stage = name
        self.stage_t0 = time.monotonic()
        self.say(name)

    def _close_stage(self) -> None:
        if self._stage is not None:
            self.timings[self._stage] = time.monotonic() - self.stage_t0
            self._stage = None

    def step(self, i: int, n: int, what: str) -> None:
        self.say(f"  [{i}/{n}] {what}")

    def say(self, text: str) -> None:
        if self.quiet:
            return
        m, s = divmod(int(self.elapsed_s), 60)
        print(f"study {m:02d}:{s:02d} {text}", file=self.stream, flush=True)

    def done(self) -> None:
        self._close_stage()
