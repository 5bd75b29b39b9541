"""Errors for bad input, and counters for what was skipped.

A user who hands the agent a bad file wants the file name and the line, not a traceback:
``InputError`` carries both, and the CLI turns it into one line and exit status 2.
Lines that are merely damaged (a truncated frame, a bad checksum) are not errors: they are
counted in a ``SkipCounter`` and reported in the summary, and the rest of the trip goes on.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path


class InputError(Exception):
    """Input that cannot be read at all (missing file, unreadable map): exit status 2."""

    def __init__(self, path: str | Path | None, message: str, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        self.message = message
        super().__init__(str(self))

    def __reduce__(self):
        # Whole across a process boundary (a trip replayed in a worker): the default would
        # call InputError(str(self)) and lose the path and line.
        return (type(self), (self.path, self.message, self.line))

    def __str__(self) -> str:
        if self.path is None and self.line is None:
            return self.message  # a usage error: no file to name
        where = self.path or "<input>"
        if self.line is not None:
            where = f"{where}:{self.line}"
        return f"{where}: {self.message}"


@dataclass
class SkipCounter:
    """Counts skipped input by reason, and keeps the first few examples with their location."""

    counts: Counter = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)
    max_examples: int = 3

    def skip(self, reason: str, where: str | None = None, n: int = 1) -> None:
        self.counts[reason] += n
        if where is not None:
            ex = self.examples.setdefault(reason, [])
            if len(ex) < self.max_examples:
                ex.append(where)

    def merge(self, other: SkipCounter) -> None:
        self.counts.update(other.counts)
        for reason, ex in other.examples.items():
            mine = self.examples.setdefault(reason, [])
            mine.extend(ex[: max(0, self.max_examples - len(mine))])

    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))

    def summary(self) -> str:
        if not self.counts:
            return "nothing skipped"
        parts = []
        for reason, n in sorted(self.counts.items()):
            ex = self.examples.get(reason)
            parts.append(f"{reason}: {n}" + (f" (e.g. {ex[0]})" if ex else ""))
        return "; ".join(parts)


def read_text_file(path: str | Path) -> str:
    """A whole text file, or an InputError naming it (the one way input files are opened)."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
