"""The durable spool: every message, as msgpack, in size-rotated segment files.

Layout: ``<dir>/spool-000000000123.msgpack``, named by the seq of its first message
(zero-padded so that name order is seq order), each a plain msgpack stream of maps, so
``agent.model.messages.read_messages`` reads a whole segment file too.

Durability. Each message is one ``os.write`` of its msgpack bytes followed by
``os.fsync``; a new segment file is followed by an fsync of the directory, so its name
survives a power loss too. ``write`` returns only after both: a message the agent has
counted as written is on the medium. Power loss during a write can leave at most the last
record of the newest file incomplete (or, on file systems that extend the size before the
data, followed by zeros). ``scan_spool`` stops a file at its first record that is not a
complete map and counts the rest as torn bytes; it never raises for them. A whole map
record that cannot be read (a damaged disk block; nesting or a key type beyond
``agent.model.bounds``' limits) is skipped and counted, and the records after it are read. A
writer never appends to an existing file: each SpoolSink starts a fresh segment, so good
records never follow garbage, and the torn tail stays where it is, counted, until the size
bound deletes its file.

Size bound. Files are deleted oldest first (lowest seq) until the total is within
``max_total_bytes``: occupancy is perishable, so the newest messages are the valuable
ones, and deleting from the front keeps what remains one contiguous run of seq numbers,
so a consumer catching up sees a single gap at the start instead of holes. The file being
written is never deleted; a single message larger than a segment gets a file of its own.
Deletions are not fsync'ed: one that a power loss undoes only brings a file back, and the
bound is enforced again when the next writer opens.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from agent.model.atomic import fsync_dir
from agent.model.bounds import frame_records, starts_map, unpack_record
from agent.model.errors import InputError, SkipCounter
from agent.model.messages import encode

DEFAULT_FILE_BYTES = 1 << 20  # 1 MiB: a few hundred messages, cheap to delete
DEFAULT_MAX_BYTES = 64 << 20  # 64 MiB: days of driving at one message per segment
_NAME = re.compile(r"^spool-(\d{12,})(?:-(\d+))?\.msgpack$")
LOCK_NAME = ".lock"


def _sort_key(path: Path) -> tuple[int, int]:
    m = _NAME.match(path.name)
    assert m is not None
    return int(m.group(1)), int(m.group(2) or 0)


def spool_files(directory: str | Path) -> list[Path]:
    """The segment files, oldest (lowest first seq) first."""
    directory = Path(directory)
    return sorted((p for p in directory.iterdir() if _NAME.match(p.name)), key=_sort_key)


class SpoolSink:
    """Appends messages to the spool under ``directory`` (created if missing).

    One writer per directory: a second one gets an InputError (two writers would each
    think they own the newest file). ``fsync=False`` is for replays and tests only.
    """

    def __init__(
        self,
        directory: str | Path,
        max_file_bytes: int = DEFAULT_FILE_BYTES,
        max_total_bytes: int = DEFAULT_MAX_BYTES,
        fsync: bool = True,
    ):
        if max_file_bytes <= 0 or max_total_bytes < max_file_bytes:
            raise ValueError(
                "spool sizes: need 0 < spool_file_bytes <= spool_max_bytes, got "
                f"{max_file_bytes} and {max_total_bytes}"
            )
        self.directory = Path(directory)
        self.max_file_bytes = max_file_bytes
        self.max_total_bytes = max_total_bytes
        self.fsync = fsync
        self.written = 0
        self.deleted_files = 0
        self._fd: int | None = None
        self._path: Path | None = None
        self._size = 0
        self._last_seq: int | None = None
        self._lock_fd: int | None = None
        try:
            self._open_dir()
        except OSError as e:
            self.close()
            raise InputError(self.directory, f"cannot use the spool: {e.strerror}") from None
        except BaseException:
            self.close()  # never keep the lock of a half-opened state
            raise

    def _open_dir(self) -> None:
        if not self.directory.is_dir():
            self.directory.mkdir(mode=0o700, parents=True, exist_ok=True)
            if self.fsync:
                fsync_dir(self.directory.parent)
        self._lock_fd = os.open(self.directory / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock_fd)
            self._lock_fd = None
            raise InputError(self.directory, "the spool is in use by another writer") from None
        self._sizes: dict[Path, int] = {}
        for p in spool_files(self.directory):
            size = p.stat().st_size
            if size == 0:
                # Created, then the power went: nothing in it to keep.
                p.unlink()
                continue
            self._sizes[p] = size
            self._last_seq = _sort_key(p)[0]
        self._enforce_bound()

    @property
    def total_bytes(self) -> int:
        return sum(self._sizes.values())

    @property
    def current_file(self) -> Path | None:
        return self._path

    def write(self, msg: dict) -> None:
        data = encode(msg, "msgpack")
        seq = msg.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
            seq = None
        if self._fd is None or (self._size and self._size + len(data) > self.max_file_bytes):
            self._new_file(seq)
        try:
            view = memoryview(data)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            if self.fsync:
                os.fsync(self._fd)
        except OSError:
            # A partial record must not be followed by good ones: cut it off if we can,
            # and start the next message in a fresh file either way.
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._size)
            self._close_current()
            raise
        self._size += len(data)
        self._sizes[self._path] = self._size
        if seq is not None:
            self._last_seq = seq
        self.written += 1
        self._enforce_bound()

    def _new_file(self, seq: int | None) -> None:
        self._close_current()
        if seq is None:
            seq = 0 if self._last_seq is None else self._last_seq + 1
        n = 0
        while True:
            suffix = f"-{n}" if n else ""
            path = self.directory / f"spool-{seq:012d}{suffix}.msgpack"
            try:
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o600)
                break
            except FileExistsError:
                n += 1  # same first seq as an older file (replays, tests): keep both
        if self.fsync:
            fsync_dir(self.directory)
        self._fd, self._path, self._size = fd, path, 0
        self._sizes[path] = 0

    def _enforce_bound(self) -> None:
        total = self.total_bytes
        for p in sorted(self._sizes, key=_sort_key):
            if total <= self.max_total_bytes:
                break
            if p == self._path:
                continue
            p.unlink(missing_ok=True)
            total -= self._sizes.pop(p)
            self.deleted_files += 1

    def _close_current(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            if self._path is not None and self._sizes.get(self._path) == 0:
                self._sizes.pop(self._path)
                self._path.unlink(missing_ok=True)
        self._fd, self._path, self._size = None, None, 0

    def flush(self) -> None:
        """Nothing to do: every write is already on the medium."""

    def close(self) -> None:
        self._close_current()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def stats(self) -> dict:
        return {
            "written": self.written,
            "files": len(self._sizes),
            "bytes": self.total_bytes,
            "deleted_files": self.deleted_files,
        }

    def __enter__(self) -> SpoolSink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class TornTail:
    path: Path
    offset: int  # where the first incomplete or broken record starts
    nbytes: int  # from there to the end of the file


@dataclass
class DamagedRecord:
    path: Path
    offset: int
    reason: str


@dataclass
class SpoolScan:
    messages: list[dict] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    torn: list[TornTail] = field(default_factory=list)
    damaged: list[DamagedRecord] = field(default_factory=list)

    @property
    def torn_bytes(self) -> int:
        return sum(t.nbytes for t in self.torn)


def _scan_file(data: bytes) -> tuple[list[dict], int, list[tuple[int, str]]]:
    """The map records at the start of ``data``, the offset just after the last of them,
    and the (offset, reason) of those among them that could not be read (a map whose key
    is a map, nesting beyond ``agent.model.bounds``' limits, a NaN...): skipped, the records
    after them are whole. The first record that is not a map ends the file's usable part
    (e.g. the zeros a power loss leaves: each 0x00 reads as int 0)."""
    out: list[dict] = []
    damaged: list[tuple[int, str]] = []
    good = 0
    for start, end in frame_records(data)[0]:
        if not starts_map(data, start):
            break
        msg, why = unpack_record(data[start:end])
        if why is None:
            out.append(msg)
        else:
            damaged.append((start, why))
        good = end
    return out, good, damaged


def scan_spool(directory: str | Path) -> SpoolScan:
    """Every complete message in the spool, oldest first, and what was torn or damaged."""
    directory = Path(directory)
    try:
        files = spool_files(directory)
    except FileNotFoundError:
        raise InputError(directory, "no such spool directory") from None
    except OSError as e:
        raise InputError(directory, f"cannot read the spool: {e.strerror}") from None
    scan = SpoolScan()
    for path in files:
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            continue  # deleted by the writer's size bound while we listed
        except OSError as e:
            raise InputError(path, f"cannot read: {e.strerror}") from None
        msgs, good, damaged = _scan_file(data)
        scan.messages.extend(msgs)
        scan.files.append(path)
        scan.damaged.extend(DamagedRecord(path, off, why) for off, why in damaged)
        if good < len(data):
            scan.torn.append(TornTail(path, good, len(data) - good))
    return scan


def read_spool(directory: str | Path, skips: SkipCounter | None = None) -> list[dict]:
    """The spool's messages, oldest first. A torn tail is not an error: it is counted in
    ``skips`` (reason "spool torn tail", where "file:offset"; and "spool torn bytes" by
    the byte) and left out; so is a damaged record ("spool damaged record")."""
    scan = scan_spool(directory)
    if skips is not None:
        for t in scan.torn:
            skips.skip("spool torn tail", f"{t.path}:{t.offset}")
            skips.skip("spool torn bytes", n=t.nbytes)
        for d in scan.damaged:
            skips.skip("spool damaged record", f"{d.path}:{d.offset} ({d.reason})")
    return scan.messages


def last_spooled_seq(directory: str | Path, skips: SkipCounter | None = None) -> int | None:
    """The highest seq in the spool, reading only the newest file(s) that hold any: what
    the daemon passes (plus one) as SeqCounter's floor. None for an empty or absent spool.
    Damaged records in the files read are counted in ``skips`` (as ``read_spool`` does)."""
    try:
        files = spool_files(directory)
    except FileNotFoundError:
        return None
    for path in reversed(files):
        try:
            msgs, _, damaged = _scan_file(path.read_bytes())
        except FileNotFoundError:
            continue
        for off, why in damaged if skips is not None else ():
            skips.skip("spool damaged record", f"{path}:{off} ({why})")
        seqs = [
            m["seq"]
            for m in msgs
            if isinstance(m.get("seq"), int) and not isinstance(m["seq"], bool)
        ]
        if seqs:
            return max(seqs)
    return None
