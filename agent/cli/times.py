"""A time on the command line: epoch seconds, or ISO 8601 (UTC unless it says otherwise)."""

from __future__ import annotations

from datetime import UTC, datetime


def parse_utc(text: str) -> float | None:
    """Epoch seconds from ``1715695200``, ``2024-05-14T14:00:00Z`` or ``2024-05-14 14:00``
    (no offset: UTC); None when it is neither."""
    try:
        return float(text)
    except ValueError:
        pass
    try:
        t = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        return None
    if t.tzinfo is None:
        t = t.replace(tzinfo=UTC)
    return t.timestamp()
