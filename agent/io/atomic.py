"""Files written whole or not at all, and durable once written.

A reader (a web server serving the fused map, the daemon reading its seq state after a
power loss) must never see half a file: the bytes go to a temporary name beside the target,
are fsync'ed, and the temporary is renamed over the target (rename is atomic within a
directory). The directory is fsync'ed after the rename, so that the new name itself
survives a power loss, not only the data behind it.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


def fsync_dir(path: str | Path) -> None:
    """Makes the directory's entries (a new file, a rename) durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | Path, data: bytes, mode: int = 0o644, fsync: bool = True) -> None:
    """Replaces ``path`` with ``data`` atomically. ``mode`` applies to a new file (0o600 for
    secrets: the temporary is created with it, so the data is never readable by others).
    ``fsync=False`` is for replays and tests only. Raises OSError."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            if fsync:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)  # a full disk must not also be left with half a file
        raise
    if fsync:
        fsync_dir(path.parent)


@contextlib.contextmanager
def atomic_output(path: str | Path, fsync: bool = False) -> Iterator[BinaryIO]:
    """A binary stream whose bytes replace ``path`` only when the ``with`` block ends
    without an exception: a run that fails half-way (bad input, a full disk, Ctrl-C)
    leaves the old file as it was instead of a truncated one. The temporary file sits
    beside the target under a unique hidden name and is removed on failure. Raises
    OSError."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        # mkstemp makes the file 0600; an output file gets the usual umask-based mode.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    if fsync:
        fsync_dir(path.parent)
