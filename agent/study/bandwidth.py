"""The bandwidth sweep (the seed paper's Fig. 4a): Type I and Type II against the flat
kernel's bandwidth, for off-street (perpendicular) and on-street (parallel) parking, and
the bandwidth chosen.

The trips are replayed once; each bandwidth re-runs only the detector on the kept
segments. Two detectors are swept: the paper's two steps (plain mean-shift, then SVM
margins) and this project's (mean-shift with its clusters split at empty stretches of the
row, then the margins and the stall support), so the picture shows how much the choice
of bandwidth matters to each.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent.study.data import ON_STREET, StudyTrip
from agent.study.scoring import (
    SegmentScore,
    pooled,
    score_tasks,
    segment_tasks,
    with_bandwidth,
    without_void_split,
)

VARIANTS = ("paper", "ours")
VARIANT_LABEL = {
    "paper": "two steps, plain mean-shift (paper)",
    "ours": "two steps, mean-shift + void split (ours)",
}
GRID = {
    "off-street": (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.5),
    "on-street": (1.5, 2.0, 3.0, 4.0, 4.5, 5.5, 7.0),
}
QUICK_GRID = {"off-street": (1.5, 2.0, 3.0), "on-street": (3.0, 4.5, 6.0)}
PAPER_OPTIMUM_M = {"off-street": 2.0, "on-street": 4.5}
# The paper tunes the bandwidth "in a range of no less than the average width of one
# passenger vehicle, and no greater than the maximum length": ~1.8 m to ~5.5 m. The sweep
# reaches beyond it on both sides, to show the whole curve; the choice stays inside it.
PAPER_RANGE_M = (1.8, 5.5)


@dataclass
class SweepPoint:
    setting: str
    variant: str
    bandwidth_m: float
    scores: list[SegmentScore]

    @property
    def type1(self) -> float | None:
        return pooled(self.scores).type1

    @property
    def type2(self) -> float | None:
        return pooled(self.scores).type2


@dataclass
class Sweep:
    setting: str
    trips: list[str]
    points: list[SweepPoint] = field(default_factory=list)

    def curve(self, variant: str) -> list[SweepPoint]:
        return sorted((p for p in self.points if p.variant == variant), key=lambda p: p.bandwidth_m)

    def optimum(
        self,
        variant: str,
        within: tuple[float, float] | None = PAPER_RANGE_M,
        default: float | None = None,
    ) -> float | None:
        """The bandwidth of least Type I + Type II (inside ``within``). Among equals the
        ``default`` if it is one of them (no reason to move), else the middle one (a flat
        optimum is best taken from its centre)."""
        pts = [p for p in self.curve(variant) if p.type1 is not None or p.type2 is not None]
        if within is not None:
            pts = [p for p in pts if within[0] <= p.bandwidth_m <= within[1]]
        if not pts:
            return None
        cost = np.array([(p.type1 or 0.0) + (p.type2 or 0.0) for p in pts])
        best = np.flatnonzero(cost <= cost.min() + 1e-9)
        values = [pts[int(i)].bandwidth_m for i in best]
        if default is not None and any(abs(v - default) < 1e-9 for v in values):
            return float(default)
        return float(values[len(values) // 2])


def run_sweep(
    pool,
    trips: list[StudyTrip],
    setting: str,
    base_params,
    grid: tuple[float, ...],
    on_segment=None,
) -> Sweep:
    """Every (detector, bandwidth) on every segment of ``setting``, in one batch so that
    the workers stay busy."""
    mine = [t for t in trips if t.setting == setting]
    sw = Sweep(setting, [t.name for t in mine])
    cells, tasks = [], []
    for variant in VARIANTS:
        params = base_params if variant == "ours" else without_void_split(base_params)
        for bw in grid:
            t = segment_tasks(pool, mine, with_bandwidth(params, setting, bw))
            cells.append((variant, bw, len(tasks), len(tasks) + len(t)))
            tasks += t
    results = pool.detect(tasks, on_segment)
    for variant, bw, a, b in cells:
        scores = score_tasks(pool, tasks[a:b], results[a:b])
        sw.points.append(SweepPoint(setting, variant, bw, scores))
    return sw


def sweep_cost(trips: list[StudyTrip], setting: str, grid: tuple[float, ...]) -> int:
    """Detector runs the sweep will make (for progress)."""
    n = sum(len(t.segments) for t in trips if t.setting == setting)
    return n * len(grid) * len(VARIANTS)


def default_bandwidth(params, setting: str) -> float:
    cp = params.clustering
    return cp.bandwidth_parallel_m if setting == ON_STREET else cp.bandwidth_perpendicular_m
