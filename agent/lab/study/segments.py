"""Per-segment error rates (the seed paper's Fig. 6 and 7) and their regression on the
driving speed (its Fig. 8).

The paper found no effect of speed within either setting but a strong one across the
pooled data (p = 2.65e-5), and could not tell whether speed or the setting (parking kind,
bandwidth, traffic) made the difference, because on-street driving was also the faster.
Here the pooled regression is fitted twice: on speed alone, as in the paper, and on speed
with an on-street indicator, which separates the two.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent.lab.study.data import OFF_STREET, ON_STREET, SETTINGS
from agent.lab.study.scoring import MIN_SEGMENT_STALLS, Ols, SegmentScore, ols


def usable(scores: list[SegmentScore]) -> list[SegmentScore]:
    return [s for s in scores if s.observed >= MIN_SEGMENT_STALLS and np.isfinite(s.speed_mph)]


@dataclass
class Regression:
    response: str  # "error" | "type1"
    within: dict[str, Ols | None] = field(default_factory=dict)  # per setting: y ~ speed
    pooled: Ols | None = None  # y ~ speed
    pooled_setting: Ols | None = None  # y ~ speed + on_street
    n: dict[str, int] = field(default_factory=dict)


def _response(s: SegmentScore, response: str) -> float | None:
    return s.error_rate if response == "error" else getattr(s.counts, response)


def regress(scores: list[SegmentScore], response: str = "error") -> Regression:
    reg = Regression(response)
    pts = [(s, _response(s, response)) for s in usable(scores)]
    pts = [(s, y) for s, y in pts if y is not None]
    for setting in SETTINGS:
        mine = [(s, y) for s, y in pts if s.setting == setting]
        reg.n[setting] = len(mine)
        reg.within[setting] = ols(
            np.array([y for _, y in mine]), {"speed_mph": np.array([s.speed_mph for s, _ in mine])}
        )
    y = np.array([y for _, y in pts])
    v = np.array([s.speed_mph for s, _ in pts])
    on = np.array([float(s.setting == ON_STREET) for s, _ in pts])
    reg.n["pooled"] = len(pts)
    reg.pooled = ols(y, {"speed_mph": v})
    if 0 < on.sum() < on.size:
        reg.pooled_setting = ols(y, {"speed_mph": v, "on_street": on})
    return reg


def rates(scores: list[SegmentScore], setting: str, which: str) -> np.ndarray:
    vals = []
    for s in usable(scores):
        if s.setting != setting:
            continue
        v = _response(s, which)
        if v is not None:
            vals.append(v)
    return np.asarray(vals, float)


__all__ = ["OFF_STREET", "ON_STREET", "Regression", "rates", "regress", "usable"]
