"""Error rates of detector results against truth, and re-running the detector on kept
segments with other parameters. Pure: no files, no figures."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from agent.car.detect.occupancy import SegmentResult, StallJudgement
from agent.car.detect.pathframe import PathFrame
from agent.lab.evaluate import Counts, evaluate_messages
from agent.lab.study.data import ON_STREET, SegmentRecord, StudyTrip, segment_message

# A segment that observed fewer stalls than this says little about a rate (the lot's
# U-turn, a stretch past the row's end); the per-segment analyses leave it out.
MIN_SEGMENT_STALLS = 4


@dataclass
class SegmentScore:
    key: str
    trip: str
    setting: str
    role: str
    speed_mph: float
    counts: Counts
    # (p_occupied, truly occupied) of every stall judged that the truth knows: the
    # reliability table's rows
    judged: list[tuple[float, bool]] = dataclasses.field(default_factory=list)

    @property
    def observed(self) -> int:
        return self.counts.occupied_observed + self.counts.free_observed

    @property
    def error_rate(self) -> float | None:
        """Both kinds of error over every stall judged: the paper's "detection error"."""
        n = self.observed
        c = self.counts
        return (c.occupied_judged_free + c.free_judged_occupied) / n if n else None


def score_segment(trip: StudyTrip, rec: SegmentRecord, result: SegmentResult) -> SegmentScore:
    judged = []
    if trip.truth is None:
        counts = Counts()
    else:
        ev = evaluate_messages([segment_message(rec, result)], trip.truth, trip.kinds)
        counts = ev.total
        t0, t1 = rec.segment.t_start, rec.segment.t_end
        for st in result.stalls:
            occ = trip.truth.occupied_at(st.id, t0, t1)
            if occ is not None:
                judged.append((float(st.p_occupied), bool(occ)))
    return SegmentScore(rec.key, trip.name, rec.setting, rec.role, rec.speed_mph, counts, judged)


def pooled(scores: Iterable[SegmentScore]) -> Counts:
    c = Counts()
    for s in scores:
        c.add(s.counts)
    return c


def mean_rate(scores: Iterable[SegmentScore], which: str) -> float | None:
    """The mean over segments of a per-segment rate ("type1", "type2", "error")."""
    vals = []
    for s in scores:
        v = s.error_rate if which == "error" else getattr(s.counts, which)
        if v is not None:
            vals.append(v)
    return float(np.mean(vals)) if vals else None


def segment_tasks(pool, trips: list[StudyTrip], params) -> list[tuple[int, int, object]]:
    """(trip index in the pool, segment index, params) for every kept segment of ``trips``."""
    index = {id(t): i for i, t in enumerate(pool.trips)}
    return [(index[id(t)], si, params) for t in trips for si in range(len(t.segments))]


def score_tasks(
    pool,
    tasks: list[tuple[int, int, object]],
    results: list[SegmentResult],
    judge: Callable[[StudyTrip, SegmentRecord, SegmentResult], SegmentResult] | None = None,
) -> list[SegmentScore]:
    out = []
    for (ti, si, _), res in zip(tasks, results, strict=True):
        trip = pool.trips[ti]
        rec = trip.segments[si]
        out.append(score_segment(trip, rec, judge(trip, rec, res) if judge else res))
    return out


def rerun(
    pool,
    trips: list[StudyTrip],
    params,
    judge: Callable[[StudyTrip, SegmentRecord, SegmentResult], SegmentResult] | None = None,
    on_segment: Callable[[], None] | None = None,
) -> list[SegmentScore]:
    """The detector with ``params`` on every kept segment of ``trips``, and the scores;
    ``judge`` may replace the detector's stall judgements (one step)."""
    tasks = segment_tasks(pool, trips, params)
    return score_tasks(pool, tasks, pool.detect(tasks, on_segment), judge)


def without_void_split(params):
    """The paper's step one: plain mean-shift clusters (this detector's split of a
    cluster where its row has an empty stretch switched off)."""
    return dataclasses.replace(
        params, clustering=dataclasses.replace(params.clustering, min_void_m=1e9)
    )


def with_bandwidth(params, setting: str, bandwidth_m: float):
    if setting == ON_STREET:
        cp = dataclasses.replace(params.clustering, bandwidth_parallel_m=bandwidth_m)
    else:
        cp = dataclasses.replace(
            params.clustering, bandwidth_perpendicular_m=bandwidth_m, bandwidth_angled_m=bandwidth_m
        )
    return dataclasses.replace(params, clustering=cp)


def one_step_judgement(trip: StudyTrip, rec: SegmentRecord, res: SegmentResult) -> SegmentResult:
    """The paper's one-step inference: the clusters are assigned to the stalls of the
    map and every stall without a cluster is taken as free. A stall is occupied when a
    cluster's centre lies within its extent along the row, on its side of the path and
    within 3 m of its footprint across the row. The stalls judged are the ones the
    detector observed (the same set as the two-step judgement)."""
    smap = trip.stall_map
    if smap is None or not res.stalls:
        return res
    frame = PathFrame.from_poses(rec.segment.poses)
    index = {sid: i for i, sid in enumerate(smap.ids)}
    if res.clusters:
        cen = np.array([c.center_xy for c in res.clusters], float)
        cs, cl = frame.project(cen[:, 0], cen[:, 1])
    else:
        cs = cl = np.empty(0)
    out = []
    for j in res.stalls:
        i = index.get(j.id)
        occ = False
        if i is not None and cs.size:
            poly = np.asarray(smap.polygons_m[i], float)
            ps, pl = frame.project(poly[:, 0], poly[:, 1])
            side = np.sign(pl.mean())
            near = (cl * side >= np.abs(pl).min() - 3.0) & (cl * side <= np.abs(pl).max() + 3.0)
            occ = bool(np.any((cs >= ps.min()) & (cs <= ps.max()) & near))
        out.append(StallJudgement(j.id, occ, 1.0 if occ else 0.0))
    return dataclasses.replace(res, stalls=out)


# ------------------------------------------------------------------ regression


@dataclass
class Ols:
    """y = b0 + b1 x1 + ...: estimates, standard errors, two-sided p-values."""

    names: list[str]
    coef: np.ndarray
    se: np.ndarray
    p: np.ndarray
    r2: float
    n: int

    def p_of(self, name: str) -> float:
        return float(self.p[self.names.index(name)])

    def coef_of(self, name: str) -> float:
        return float(self.coef[self.names.index(name)])


def ols(y: np.ndarray, columns: dict[str, np.ndarray]) -> Ols | None:
    """Ordinary least squares with an intercept; None when there are too few points for
    a residual degree of freedom, or the design is singular."""
    from scipy import stats

    y = np.asarray(y, float)
    names = ["intercept", *columns]
    X = np.column_stack([np.ones_like(y), *[np.asarray(c, float) for c in columns.values()]])
    n, k = X.shape
    if n <= k or np.linalg.matrix_rank(X) < k:
        return None
    beta, *_ = np.linalg.lstsq(X, y, rcond=None)
    resid = y - X @ beta
    dof = n - k
    rss = float(resid @ resid)
    sigma2 = rss / dof
    cov = sigma2 * np.linalg.inv(X.T @ X)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(se > 0, beta / se, np.where(beta == 0, 0.0, np.inf))
    p = 2 * stats.t.sf(np.abs(t), dof)
    tss = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - rss / tss if tss > 0 else 0.0
    return Ols(names, beta, se, p, r2, n)
