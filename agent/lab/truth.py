"""Ground truth (docs/formats.md §7 (truth)): reading truth.json."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from agent.model.bounds import parse_json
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


def _num(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        f = float(v)
    except OverflowError:  # an integer of hundreds of digits
        return None
    return f if math.isfinite(f) else None


def _stall_id(v) -> str | None:
    """A stall id as the map and the messages write it: a string, or a bare number."""
    if isinstance(v, str) and v:
        return v
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    return None


def parse_truth(text: str, where: str = "truth.json") -> Truth:
    doc = parse_json(text, where)
    if not isinstance(doc, dict) or not isinstance(doc.get("stalls", []), list):
        raise InputError(where, "expected an object with a 'stalls' list")
    occupied: dict[str, bool] = {}
    for i, s in enumerate(doc.get("stalls", [])):
        sid = _stall_id(s.get("id")) if isinstance(s, dict) else None
        if sid is None or not isinstance(s.get("occupied"), bool):
            raise InputError(where, f"stalls[{i}] needs an 'id' and a boolean 'occupied'")
        occupied[sid] = s["occupied"]
    intervals: dict[str, list[tuple[float, float]]] = {}
    raw = doc.get("intervals", [])
    if raw is not None and not isinstance(raw, list):
        raise InputError(where, "'intervals' must be a list of {'id', 'occupied': [[t0, t1]]}")
    for i, item in enumerate(raw or []):
        spans = item.get("occupied") if isinstance(item, dict) else None
        sid = _stall_id(item.get("id")) if isinstance(item, dict) else None
        pairs = []
        for pair in spans if isinstance(spans, list) else [None]:
            t = [_num(x) for x in pair] if isinstance(pair, list) and len(pair) == 2 else []
            if len(t) != 2 or None in t:
                pairs = None
                break
            pairs.append((t[0], t[1]))
        if sid is None or pairs is None:
            raise InputError(
                where, f"intervals[{i}] needs 'id' and 'occupied': [[t0, t1], ...] (numbers)"
            )
        intervals[sid] = pairs
    passed = doc.get("passed")
    if passed is not None:
        ids = [_stall_id(p) for p in passed] if isinstance(passed, list) else [None]
        if None in ids:
            raise InputError(where, "'passed' must be a list of stall ids")
        passed = frozenset(ids)
    return Truth(occupied=occupied, intervals=intervals, passed=passed)


def load_truth(path: str | Path) -> Truth:
    path = Path(path)
    text = read_text_file(path)
    return parse_truth(text, str(path))
