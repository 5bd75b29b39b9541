"""A source thread that keeps its device open: open, read until it fails, close, back off,
open again, until stopped. The GPS readers (serial, gpsd) share it; each says only how its
device is opened, read and closed, and which errors mean "the device went away".

What a device that disappears (a USB receiver unplugged, gpsd restarted) must not do is end
the thread or lose the count of what happened: every failed open, failed read and reconnect
is counted in ``counts`` and the last error kept for the status file.
"""

from __future__ import annotations

import contextlib
import threading
from collections import Counter
from typing import Any


class ReconnectingReader(threading.Thread):
    """Subclasses set ``open_errors`` / ``read_errors`` and implement ``_open``, ``_read``
    (returns when the thread is stopping, raises one of ``read_errors`` when the device
    failed) and ``_close``."""

    open_errors: tuple[type[BaseException], ...] = (OSError,)
    read_errors: tuple[type[BaseException], ...] = (OSError,)

    def __init__(self, name: str, reopen_s: float):
        super().__init__(name=name, daemon=True)
        self.reopen_s = reopen_s
        self.counts: Counter = Counter()
        self.connected = threading.Event()
        self.last_error: str | None = None
        self._halt = threading.Event()

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                dev = self._open()
            except self.open_errors as e:
                self.counts["open_failed"] += 1
                self.last_error = f"{type(e).__name__}: {e}"
                self._halt.wait(self.reopen_s)
                continue
            self.counts["opened"] += 1
            self.connected.set()
            try:
                self._read(dev)
            except self.read_errors as e:
                self.counts["read_failed"] += 1
                self.last_error = f"{type(e).__name__}: {e}"
            finally:
                self.connected.clear()
                with contextlib.suppress(Exception):
                    self._close(dev)
            if not self._halt.is_set():
                self.counts["reconnects"] += 1
                self._halt.wait(self.reopen_s)

    def _open(self) -> Any:
        raise NotImplementedError

    def _read(self, dev: Any) -> None:
        raise NotImplementedError

    def _close(self, dev: Any) -> None:
        dev.close()
