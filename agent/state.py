"""The persistent seq counter: "seq counts up per vehicle and never repeats across
restarts" (docs/formats.md §6 (messages)).

Write-ahead reservation. The state file ``<state_dir>/seq/<vehicle>.seq`` holds one
number R: every seq below R may already have been handed out, none at or above it has.
Before handing out R (the first seq of a new block), the counter durably records
R + block: it writes a temporary file, fsyncs it, renames it over the state file and
fsyncs the directory. rename() is atomic, so after a crash at any instant the file holds
either the old R or the new one, never a mix, and every seq ever handed out is below
whichever it holds: the old R covers the old block, and no seq of the new block is handed
out until the new R is on the medium. A restart continues at the recorded R. So a crash
or power loss never reuses a seq; it may skip up to ``block`` of them (the unused rest
of the block), which a consumer sees as a gap, a thing it must tolerate anyway since UDP
loses messages. One fsync'ed reservation per ``block`` messages instead of per message
matters little at one message per segment, but keeps the flash-wear and latency cost of
the counter negligible next to the spool's.

Two agents on one state directory would hand out the same numbers, so the counter holds
an exclusive flock on ``<vehicle>.lock`` while open. A state file that cannot be parsed
is refused (InputError) rather than guessed around: the atomic rename means it was not a
crash that damaged it, and any guess could repeat a seq.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from urllib.parse import quote

from agent.errors import InputError
from agent.io.atomic import fsync_dir, write_atomic

DEFAULT_BLOCK = 32
MAGIC = "parkagent-seq/1"


def default_state_dir() -> Path:
    """systemd's StateDirectory= ($STATE_DIRECTORY, its first entry), else the FHS place."""
    env = os.environ.get("STATE_DIRECTORY")
    if env:
        return Path(env.split(":")[0])
    return Path("/var/lib/parkagent")


def _safe_name(vehicle_id: str) -> str:
    # Any vehicle id maps to one file name and back; "/" or ".." cannot escape the dir.
    name = quote(vehicle_id, safe="-_.")
    return "%2E" + name[1:] if name.startswith(".") else name


class SeqCounter:
    """``next()`` returns 1, 2, 3, ... for ``vehicle_id``, continuing across restarts.

    ``floor`` is the least seq it may return: the daemon passes one more than the highest
    seq in its spool, so that even a lost state file does not restart the count below
    what was already sent (defence in depth; the state file is the authority).
    """

    def __init__(
        self,
        state_dir: str | Path,
        vehicle_id: str,
        block: int = DEFAULT_BLOCK,
        floor: int = 1,
        fsync: bool = True,
    ):
        if not vehicle_id:
            raise ValueError("a vehicle id is required")
        if block < 1:
            raise ValueError("block must be at least 1")
        self.vehicle_id = vehicle_id
        self.block = block
        self.fsync = fsync
        self.dir = Path(state_dir) / "seq"
        self.path = self.dir / f"{_safe_name(vehicle_id)}.seq"
        self.reservations = 0  # fsync'ed reservations made by this process
        self._lock_fd: int | None = None
        try:
            self._open(floor)
        except OSError as e:
            self.close()
            raise InputError(self.dir, f"cannot use the seq state: {e.strerror}") from None
        except BaseException:
            self.close()  # never keep the lock of a half-opened state
            raise

    def _open(self, floor: int) -> None:
        if not self.dir.is_dir():
            self.dir.mkdir(mode=0o700, parents=True, exist_ok=True)
            if self.fsync:
                fsync_dir(self.dir.parent)
        lock = self.dir / f"{_safe_name(self.vehicle_id)}.lock"
        self._lock_fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock_fd)
            self._lock_fd = None
            raise InputError(
                self.path, "in use by another agent (two would repeat seq numbers)"
            ) from None
        recorded = self._read()
        # Nothing at or above `recorded` was handed out; nothing below `floor` may be.
        self._next = max(recorded if recorded is not None else 1, floor, 1)
        self._reserved = self._next  # exclusive bound of what we may hand out
        self.recorded_at_start = recorded

    def _read(self) -> int | None:
        try:
            text = self.path.read_text(encoding="ascii")
        except FileNotFoundError:
            return None
        except UnicodeDecodeError:
            text = ""
        parts = text.split()
        if len(parts) == 3 and parts[0] == MAGIC and parts[2].isdigit():
            return int(parts[2])
        raise InputError(
            self.path,
            "damaged seq state; the next seq is unknown, so the agent will not guess one "
            "(set it by hand to above the last seq sent)",
        )

    def _reserve(self, upto: int) -> None:
        data = f"{MAGIC} {quote(self.vehicle_id, safe='')} {upto}\n".encode()
        write_atomic(self.path, data, mode=0o600, fsync=self.fsync)
        self._reserved = upto
        self.reservations += 1

    def next(self) -> int:
        """The next seq: durably reserved before it is returned."""
        if self._lock_fd is None:
            raise ValueError("the seq counter is closed")
        if self._next >= self._reserved:
            try:
                self._reserve(self._next + self.block)
            except OSError as e:
                raise InputError(self.path, f"cannot record the seq: {e.strerror}") from None
        seq = self._next
        self._next += 1
        return seq

    __call__ = next

    def peek(self) -> int:
        """What next() would return, without taking it."""
        return self._next

    @property
    def reserved_until(self) -> int:
        return self._reserved

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> SeqCounter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
