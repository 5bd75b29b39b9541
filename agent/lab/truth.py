"""Ground truth (docs/formats.md §7 (truth)): reading truth.json."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from agent.model.errors import InputError, read_text_file


@dataclass(frozen=True)
class Truth:
    occupied: dict[str, bool]  # the stall's state for the whole trip
    intervals: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    passed: frozenset[str] | None = None  # extension: stalls that passed through a FOV

    def occupied_at(self, stall_id: str, t0: float, t1: float) -> bool | None:
        """The stall's state over [t0, t1]: for a stall that changes, occupied when it was
        occupied for most of the span (a message speaks for its whole segment)."""
        spans = self.intervals.get(stall_id)
        if spans is not None:
            if t1 <= t0:
                return any(a <= t0 <= b for a, b in spans)
            inside = sum(max(0.0, min(b, t1) - max(a, t0)) for a, b in spans)
            return inside >= 0.5 * (t1 - t0)
        return self.occupied.get(stall_id)


def parse_truth(text: str, where: str = "truth.json") -> Truth:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(where, f"not JSON: {e.msg}", line=e.lineno) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("stalls", []), list):
        raise InputError(where, "expected an object with a 'stalls' list")
    occupied: dict[str, bool] = {}
    for i, s in enumerate(doc.get("stalls", [])):
        if not isinstance(s, dict) or "id" not in s or not isinstance(s.get("occupied"), bool):
            raise InputError(where, f"stalls[{i}] needs an 'id' and a boolean 'occupied'")
        occupied[str(s["id"])] = s["occupied"]
    intervals: dict[str, list[tuple[float, float]]] = {}
    for i, item in enumerate(doc.get("intervals", []) or []):
        try:
            intervals[str(item["id"])] = [(float(a), float(b)) for a, b in item["occupied"]]
        except (KeyError, TypeError, ValueError):
            raise InputError(
                where, f"intervals[{i}] needs 'id' and 'occupied': [[t0, t1], ...]"
            ) from None
    passed = doc.get("passed")
    return Truth(
        occupied=occupied,
        intervals=intervals,
        passed=None if passed is None else frozenset(str(p) for p in passed),
    )


def load_truth(path: str | Path) -> Truth:
    path = Path(path)
    text = read_text_file(path)
    return parse_truth(text, str(path))
