"""Reading an NMEA log file (``gps.nmea``, docs/formats.md §2 (NMEA)).

The file is read as bytes and decoded line by line: a receiver that prints a byte of
line noise (or a log cut mid-write) must cost one line, not the trip. A line that is not
valid UTF-8 is decoded with replacement characters (which then fail the sentence's
checksum unless they sit in a comment) and counted. ``.gz`` logs are read transparently.
"""

from __future__ import annotations

import gzip
from collections.abc import Iterator
from pathlib import Path

from agent.errors import InputError, SkipCounter
from agent.gps.fixes import Fixes
from agent.gps.nmea import NmeaParser

R_ENCODING = "nmea: line not valid UTF-8"
CHUNK_LINES = 8192


def _open(path: Path):
    try:
        if path.suffix == ".gz":
            f = gzip.open(path, "rb")  # noqa: SIM115 (handed to the line generator, which closes it)
            try:
                f.peek(1)  # a file that is not gzip fails here, as an InputError below
            except BaseException:
                f.close()
                raise
            return f
        return path.open("rb")  # noqa: SIM115 (likewise)
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, not an NMEA log") from None
    except (OSError, EOFError) as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None


def iter_nmea_lines(path: str | Path, skips: SkipCounter | None = None) -> Iterator[str]:
    """Every line of the file, decoded, without its line ending; one item per line of the
    file, so that the n-th item is line n (for ``path:line`` in skip reports).

    Raises InputError if the file cannot be opened at all; a read error part way through
    (a truncated .gz) ends the iteration and is counted.
    """
    path = Path(path)
    return _lines(_open(path), path, skips)  # opened now: a missing file fails at the call


def _lines(f, path: Path, skips: SkipCounter | None) -> Iterator[str]:
    n = 0
    with f:
        try:
            for raw in f:
                n += 1
                raw = raw.rstrip(b"\r\n")
                try:
                    yield raw.decode("utf-8")
                except UnicodeDecodeError:
                    if skips is not None:
                        skips.skip(R_ENCODING, f"{path}:{n}")
                    yield raw.decode("utf-8", errors="replace")
        except (OSError, EOFError) as e:
            if skips is not None:
                skips.skip(f"nmea: read error ({e})", f"{path}:{n + 1}")


def read_nmea_log(path: str | Path, skips: SkipCounter, parser: NmeaParser | None = None) -> Fixes:
    """All valid fixes of a log. Damaged lines are counted in ``skips`` with path:line."""
    path = Path(path)
    parser = parser if parser is not None else NmeaParser(skips=skips)
    where = str(path)
    parts: list[Fixes] = []
    chunk: list[str] = []
    first = 1
    for line in iter_nmea_lines(path, skips):
        chunk.append(line)
        if len(chunk) >= CHUNK_LINES:
            parts.append(parser.feed(chunk, where_prefix=where, first_line=first))
            first += len(chunk)
            chunk = []
    if chunk:
        parts.append(parser.feed(chunk, where_prefix=where, first_line=first))
    parts.append(parser.flush())
    if parser.skips is not skips:
        skips.merge(parser.skips)
    return Fixes.concat(parts)
