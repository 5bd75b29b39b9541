"""The GPS side of the harness: a pseudo-terminal standing in for the USB receiver, and the
player that writes a trip's NMEA into it at the recorded pace."""

from __future__ import annotations

import contextlib
import fcntl
import os
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path


class PtyGps:
    """A pseudo-terminal standing in for a USB GPS receiver: the daemon opens ``link``
    (a symlink to the slave, as udev's /dev/serial/by-id/... is); ``unplug()`` closes it
    (the daemon's read fails) and removes the link, ``replug()`` makes a new pty behind
    the same link."""

    def __init__(self, link: str | Path):
        self.link = Path(link)
        self.master: int | None = None
        self.slave: int | None = None
        self.blocked_writes = 0
        self.replug()

    def replug(self) -> None:
        self.unplug()
        master, slave = os.openpty()
        # Raw from the start: before the daemon opens (and configures) the port, the line
        # discipline must not echo or turn \r into \n.
        tty.setraw(slave)
        fl = fcntl.fcntl(master, fcntl.F_GETFL)
        fcntl.fcntl(master, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        tmp = self.link.with_name(self.link.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.link)
        self.master, self.slave = master, slave

    def unplug(self) -> None:
        for fd in (self.master, self.slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self.slave = None
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def write_line(self, text: str) -> bool:
        """Writes one sentence with CR LF; False if unplugged or the reader is stuck."""
        if self.master is None:
            return False
        data = (text + "\r\n").encode("ascii", "replace")
        deadline = time.monotonic() + 1.0
        while data:
            try:
                n = os.write(self.master, data)
            except BlockingIOError:
                if time.monotonic() > deadline:
                    self.blocked_writes += 1
                    return False
                time.sleep(0.005)
                continue
            except OSError:
                return False
            data = data[n:]
        return True

    def close(self) -> None:
        self.unplug()


class GpsPlayer(threading.Thread):
    """Writes the schedule's sentences into the pty at t0 + offset (t0 from ``start``,
    a callable returning the playback's start time on the wall clock). ``played`` keeps
    (wall-clock time the write completed, sentence) of every line written: the times the
    daemon's reader saw them at, however late a loaded machine made them."""

    def __init__(self, pty: PtyGps, schedule: list[tuple[float, str]], start: Callable[[], float]):
        super().__init__(name="gps-player", daemon=True)
        self.pty = pty
        self.schedule = schedule
        self.start_time = start
        self.written = 0
        self.failed = 0
        self.lateness: list[float] = []
        self.played: list[tuple[float, str]] = []
        self._halt = threading.Event()

    def run(self) -> None:
        t0 = self.start_time()
        for off, text in self.schedule:
            if self._halt.is_set():
                return
            due = t0 + off
            while True:
                left = due - time.time()
                if left <= 0:
                    break
                if self._halt.wait(min(left, 0.05)):
                    return
            self.lateness.append(time.time() - due)
            if self.pty.write_line(text):
                self.played.append((time.time(), text))
                self.written += 1
            else:
                self.failed += 1

    def stop(self) -> None:
        self._halt.set()
