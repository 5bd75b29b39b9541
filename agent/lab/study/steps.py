"""One step against two (the seed paper's section IV): what the SVM margins add.

One step: the clusters of step one are put on the map, a stall holding a cluster centre
is occupied and every other stall free. The paper's point is that this is bound to give
a high Type I error: two cars parked close together make one cluster, and the stall of
the car whose centre it is not is called free. Two steps: the free gaps between adjacent
clusters from linear soft-margin SVMs, and the stalls judged from the gaps.

Four detectors, each on the same kept segments:
- one step, plain mean-shift (the paper's one step);
- one step, this project's clusters (split at empty stretches of the row);
- two steps, plain mean-shift + SVM margins (the paper's method);
- two steps, this project's detector (the split clusters, the margins, and the points
  each stall holds).
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.lab.study.data import StudyTrip
from agent.lab.study.scoring import (
    SegmentScore,
    one_step_judgement,
    score_tasks,
    segment_tasks,
    without_void_split,
)

VARIANTS = ("one_paper", "one_ours", "two_paper", "two_ours")
VARIANT_LABEL = {
    "one_paper": "one step: mean-shift (paper)",
    "one_ours": "one step: mean-shift + void split",
    "two_paper": "two steps: mean-shift + SVM (paper)",
    "two_ours": "two steps: ours (void split + SVM + stall support)",
}


@dataclass
class StepsResult:
    role: str
    setting: str
    scores: dict[str, list[SegmentScore]]


def run_steps(
    pool,
    trips: list[StudyTrip],
    setting: str,
    role: str,
    params_paper,
    params_ours,
    on_segment=None,
) -> StepsResult:
    """Two detector runs per segment, the paper's (plain mean-shift: ``params_paper`` with
    the void split switched off) and ours; each is judged in one step and in two."""
    mine = [t for t in trips if t.setting == setting]
    scores: dict[str, list[SegmentScore]] = {}
    runs = (
        (without_void_split(params_paper), "one_paper", "two_paper"),
        (params_ours, "one_ours", "two_ours"),
    )
    batches = [segment_tasks(pool, mine, p) for p, _, _ in runs]
    flat = [t for b in batches for t in b]
    results = pool.detect(flat, on_segment)
    at = 0
    for (_, one, two), tasks in zip(runs, batches, strict=True):
        res = results[at : at + len(tasks)]
        at += len(tasks)
        scores[two] = score_tasks(pool, tasks, res)
        scores[one] = score_tasks(pool, tasks, res, one_step_judgement)
    return StepsResult(role, setting, {v: scores[v] for v in VARIANTS})


def steps_cost(trips: list[StudyTrip], setting: str) -> int:
    return 2 * sum(len(t.segments) for t in trips if t.setting == setting)
