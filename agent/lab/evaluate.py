"""Error rates against ground truth (docs/formats.md §8 (error rates), the seed paper's Table I).

The null hypothesis is the stall's true state. Type I: occupied, judged available.
Type II: free, judged not available. Coverage: stalls reported / stalls that passed
through a sensor's field of view. Pure: messages and truth in, counts out.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from agent.car.detect.observed import dense_poses, seen_mask
from agent.lab.truth import Truth


@dataclass
class Counts:
    occupied_observed: int = 0
    occupied_judged_free: int = 0  # Type I
    free_observed: int = 0
    free_judged_occupied: int = 0  # Type II
    unknown_stalls: int = 0  # reported stalls that the truth does not know

    def add(self, other: Counts) -> None:
        for k, v in asdict(other).items():
            setattr(self, k, getattr(self, k) + v)

    def count(self, truth_occupied: bool, judged_occupied: bool) -> None:
        """One stall's judgement against its truth."""
        if truth_occupied:
            self.occupied_observed += 1
            self.occupied_judged_free += not judged_occupied
        else:
            self.free_observed += 1
            self.free_judged_occupied += judged_occupied

    @property
    def observed(self) -> int:
        return self.occupied_observed + self.free_observed

    @property
    def errors(self) -> int:
        return self.occupied_judged_free + self.free_judged_occupied

    @property
    def type1(self) -> float | None:
        n = self.occupied_observed
        return self.occupied_judged_free / n if n else None

    @property
    def type2(self) -> float | None:
        n = self.free_observed
        return self.free_judged_occupied / n if n else None


@dataclass
class SegmentEval:
    seq: int
    segment_id: str
    t_start: float
    t_end: float
    counts: Counts
    by_kind: dict[str, Counts] = field(default_factory=dict)


@dataclass
class TripEval:
    segments: list[SegmentEval]
    total: Counts
    by_kind: dict[str, Counts]
    reported: int  # distinct stalls reported over the trip
    passed: int | None  # distinct stalls that passed through a FOV (None: unknown)
    missed: list[str]  # passed but never reported

    @property
    def coverage(self) -> float | None:
        if not self.passed:
            return None
        return (self.passed - len(self.missed)) / self.passed


def evaluate_messages(
    messages: list[dict],
    truth: Truth,
    kinds: dict[str, str] | None = None,
    passed: frozenset[str] | None = None,
) -> TripEval:
    """``kinds`` maps a stall id to its kind (perpendicular, parallel, angled), from the map;
    ``passed`` the stalls that passed through a field of view, where truth.json does not
    list them (see passed_stalls)."""
    kinds = kinds or {}
    segments = []
    total = Counts()
    by_kind: dict[str, Counts] = {}
    reported: set[str] = set()
    for msg in messages:
        seg = msg.get("segment", {})
        t0, t1 = float(seg.get("t_start", 0.0)), float(seg.get("t_end", 0.0))
        c = Counts()
        seg_kind: dict[str, Counts] = {}
        for s in msg.get("stalls", []):
            sid = str(s["id"])
            reported.add(sid)
            occ = truth.occupied_at(sid, t0, t1)
            k = seg_kind.setdefault(kinds.get(sid, "unknown"), Counts())
            for target in (c, k):
                if occ is None:
                    target.unknown_stalls += 1
                elif occ:
                    target.occupied_observed += 1
                    target.occupied_judged_free += not s["occupied"]
                else:
                    target.free_observed += 1
                    target.free_judged_occupied += bool(s["occupied"])
        total.add(c)
        for name, kc in seg_kind.items():
            by_kind.setdefault(name, Counts()).add(kc)
        segments.append(
            SegmentEval(
                seq=int(msg.get("seq", 0)),
                segment_id=str(seg.get("id", "")),
                t_start=t0,
                t_end=t1,
                counts=c,
                by_kind=seg_kind,
            )
        )
    passed = truth.passed if truth.passed is not None else passed
    missed = sorted(passed - reported) if passed is not None else []
    return TripEval(
        segments=segments,
        total=total,
        by_kind=by_kind,
        reported=len(reported),
        passed=None if passed is None else len(passed),
        missed=missed,
    )


def pct(x: float | None) -> str:
    """A rate as a fixed-width percentage for the tables (``    -`` where there is none)."""
    return "    -" if x is None else f"{100 * x:5.1f}%"


def _rate(x: float | None) -> str:
    return "   -  " if x is None else f"{100 * x:5.1f}%"


def format_table(name: str, ev: TripEval) -> str:
    lines = [f"trip {name}"]
    lines.append(f"  {'segment':<18} {'occ':>4} {'TypeI':>7} {'free':>5} {'TypeII':>7}")
    for s in ev.segments:
        c = s.counts
        lines.append(
            f"  {s.segment_id:<18} {c.occupied_observed:>4} {_rate(c.type1):>7} "
            f"{c.free_observed:>5} {_rate(c.type2):>7}"
        )
    for kind, c in sorted(ev.by_kind.items()):
        lines.append(
            f"  {'all ' + kind:<18} {c.occupied_observed:>4} {_rate(c.type1):>7} "
            f"{c.free_observed:>5} {_rate(c.type2):>7}"
        )
    c = ev.total
    lines.append(
        f"  {'all':<18} {c.occupied_observed:>4} {_rate(c.type1):>7} "
        f"{c.free_observed:>5} {_rate(c.type2):>7}"
    )
    cov = ev.coverage
    if cov is not None:
        lines.append(
            f"  coverage {100 * cov:.1f}% ({ev.passed - len(ev.missed)} of {ev.passed} stalls "
            f"passed)" + (f"; never reported: {', '.join(ev.missed[:10])}" if ev.missed else "")
        )
    return "\n".join(lines)


def to_json(ev: TripEval) -> dict:
    def cdict(c: Counts) -> dict:
        d = asdict(c)
        d["type1"] = c.type1
        d["type2"] = c.type2
        return d

    return {
        "segments": [
            {
                "seq": s.seq,
                "id": s.segment_id,
                "t_start": s.t_start,
                "t_end": s.t_end,
                **cdict(s.counts),
                "by_kind": {k: cdict(v) for k, v in s.by_kind.items()},
            }
            for s in ev.segments
        ],
        "total": cdict(ev.total),
        "by_kind": {k: cdict(v) for k, v in ev.by_kind.items()},
        "reported": ev.reported,
        "passed": ev.passed,
        "coverage": ev.coverage,
        "missed": ev.missed,
    }


def passed_stalls(poses, vehicle, stall_map_utm) -> frozenset[str]:
    """The stalls that passed through a sensor's field of view (docs/formats.md §8 (error rates)'s
    denominator of coverage), from the trip's own poses, for truth files that do not list
    them: a stall counts when its centre or a corner lay inside some sensor's field of
    view and range at some pose. Pure geometry: no occlusion, no detections."""
    if stall_map_utm is None or not len(stall_map_utm.ids) or len(poses) < 2:
        return frozenset()
    dense = dense_poses(poses)
    ids = []
    for sid, centre, poly in zip(
        stall_map_utm.ids, stall_map_utm.centers_m, stall_map_utm.polygons_m, strict=True
    ):
        pts = np.vstack([np.asarray(centre, float)[None, :], np.asarray(poly, float)])
        if seen_mask(pts, dense, vehicle).any():
            ids.append(sid)
    return frozenset(ids)


# -- pooled over trips, the last report of each stall ------------------------------------

# The kinds of a pool: off-street lots (perpendicular and angled stalls) and on-street
# (parallel), as the seed paper's Table I groups them.
POOL_OF_KIND = {"perpendicular": "off-street", "angled": "off-street", "parallel": "on-street"}

# The reliability table's bins of p_occupied.
RELIABILITY_BINS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 1.0000001)


@dataclass
class TripReports:
    """What one trip contributes to a pool: each stall's last report (message order) as
    (occupied, p_occupied, the time the probe passed it), its kind, its truth, and the
    stalls that should have been reported (observable)."""

    last: dict[str, tuple[bool, float, float]]
    kinds: dict[str, str]
    truth: Truth
    observable: frozenset[str] | None


@dataclass
class PoolEval:
    counts: dict[str, Counts]  # by pool
    observable: dict[str, int]
    reported: dict[str, int]  # observable stalls reported
    # (pool, p_occupied, truly occupied) of every scored stall: the reliability table's rows
    judged: list[tuple[str, float, bool]] = field(default_factory=list)

    def coverage(self, pool: str) -> float | None:
        n = self.observable.get(pool, 0)
        return self.reported.get(pool, 0) / n if n else None


def last_reports(messages: list[dict], pass_time) -> dict[str, tuple[bool, float, float]]:
    """Each stall's last report over ``messages`` (in order), with the time the probe
    passed it: ``pass_time(stall_id, t_start, t_end)`` (the closest approach within the
    reporting segment's span)."""
    out: dict[str, tuple[bool, float, float]] = {}
    for msg in messages:
        seg = msg.get("segment", {})
        t0, t1 = float(seg.get("t_start", 0.0)), float(seg.get("t_end", 0.0))
        for s in msg.get("stalls", []):
            sid = str(s["id"])
            p = float(s.get("p_occupied", 1.0 if s["occupied"] else 0.0))
            out[sid] = (bool(s["occupied"]), p, pass_time(sid, t0, t1))
    return out


def pool_evaluate(trips: list[TripReports]) -> PoolEval:
    """Type I / II over each pool's last reports, the truth taken when the probe passed
    each stall; coverage against the observable stalls."""
    ev = PoolEval({}, {}, {})
    for tr in trips:
        for sid, (occupied, p, t_pass) in tr.last.items():
            pool = POOL_OF_KIND.get(tr.kinds.get(sid, ""), "unknown")
            truth = tr.truth.occupied_at(sid, t_pass, t_pass)
            if truth is None:
                continue
            ev.counts.setdefault(pool, Counts()).count(truth, occupied)
            ev.judged.append((pool, p, truth))
        if tr.observable is not None:
            for sid in tr.observable:
                pool = POOL_OF_KIND.get(tr.kinds.get(sid, ""), "unknown")
                ev.observable[pool] = ev.observable.get(pool, 0) + 1
                ev.reported[pool] = ev.reported.get(pool, 0) + (sid in tr.last)
    return ev


def reliability(judged: list[tuple[str, float, bool]], bins=RELIABILITY_BINS) -> list[tuple]:
    """Rows (lo, hi, stalls, share truly occupied, share right) of p_occupied bins: where
    p means what it says, the share occupied lies inside its bin."""
    rows = []
    p = np.array([j[1] for j in judged], float)
    occ = np.array([j[2] for j in judged], bool)
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        m = (p >= lo) & (p < hi)
        n = int(m.sum())
        right = (p[m] >= 0.5) == occ[m]
        rows.append(
            (
                lo,
                min(hi, 1.0),
                n,
                float(occ[m].mean()) if n else None,
                float(right.mean()) if n else None,
            )
        )
    return rows


def format_pool(ev: PoolEval) -> str:
    lines = [f"  {'pool':<11} {'occ':>4} {'TypeI':>7} {'free':>5} {'TypeII':>7} {'coverage':>9}"]
    for pool in sorted(ev.counts):
        c = ev.counts[pool]
        cov = ev.coverage(pool)
        lines.append(
            f"  {pool:<11} {c.occupied_observed:>4} {_rate(c.type1):>7} {c.free_observed:>5} "
            f"{_rate(c.type2):>7} {_rate(cov):>9}"
        )
    lines.append("  reliability of p_occupied (all pools):")
    lines.append(f"    {'p':<11} {'stalls':>6} {'occupied':>9} {'right':>7}")
    for lo, hi, n, share, right in reliability(ev.judged):
        lines.append(f"    {f'{lo:.1f}-{hi:.1f}':<11} {n:>6} {_rate(share):>9} {_rate(right):>7}")
    return "\n".join(lines)


def pass_time_from_track(t: np.ndarray, xy: np.ndarray, centres: dict[str, np.ndarray]):
    """``pass_time`` for last_reports: when the probe (its track ``t``, ``xy``) came
    closest to a stall's centre within a segment's span (the span's middle where the
    stall or the track there is unknown)."""

    def at(sid: str, t0: float, t1: float) -> float:
        c = centres.get(sid)
        m = (t >= t0) & (t <= t1)
        if c is None or not m.any():
            return 0.5 * (t0 + t1)
        d = np.hypot(xy[m, 0] - c[0], xy[m, 1] - c[1])
        return float(t[m][int(np.argmin(d))])

    return at
