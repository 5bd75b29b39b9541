"""The measurement model's numbers: Type I / II rates per parking kind, in a file.

``parkagent calibrate TRIP_DIR ... --out calibration.json`` evaluates trips against their
truth (the same counting as ``parkagent evaluate``) or reads ``parkagent evaluate --json``
output, and writes the counts per kind. The fusion service and the fleet simulation load
the file; nothing in the code holds an error rate.

The file, JSON (or TOML with the same keys, chosen by the ``.toml`` suffix)::

    {"schema": "parkagent.calibration/1",
     "created_utc": "2024-05-14T14:00:00Z",
     "sources": ["lot-1", "street-1"],
     "kinds": {
       "perpendicular": {"occupied_observed": 63, "occupied_judged_free": 2,
                         "free_observed": 31, "free_judged_occupied": 0,
                         "type1": 0.0317, "type2": 0.0,
                         "prior_occupancy": 0.67, "turnover_per_h": 0.5},
       "parallel": {...}},
     "all": {...the same, pooled over the kinds...}}

``type1`` / ``type2`` are the measured rates as ``evaluate`` prints them (for people). The
model uses the counts, smoothed (Jeffreys: (errors + 1/2) / (observed + 1)), so that a kind
with no error in 31 observations is not taken to be infallible: a rate of exactly 0 would
make one judgement final forever. A kind with no observations of a state borrows the
pooled rate. A hand-written entry may give ``type1`` and ``type2`` without counts; they
are then used as they are. ``prior_occupancy`` (the stationary share of occupied stalls;
default: the observed share, smoothed) and ``turnover_per_h`` (arrivals plus departures
per stall and hour; a deployment's setting, ``calibrate --turnover``) make the Markov
model toward which a belief decays.

With per-segment judgements (trip directories, or ``evaluate --json`` output, whose
segments carry counts by kind), calibration also fits a two-component mixture per kind
(``fit_segments``, EM): well-registered segments, whose judgements follow the rates, and
misregistered ones, whose judgements belong to other stalls. The kind's entry then also
holds ``segments``, ``misaligned_segments`` (the expected number of misregistered ones;
the model's prior share is (misaligned_segments + 1/2) / (segments + 1)),
``aligned_occupied_observed`` ... (expected counts over the well-registered segments: the
model's rates) and, when the judgements carried p_occupied, ``confidence_edges`` (bins of
|2 p_occupied - 1|) with ``confidence_occupied`` / ``confidence_free``: per bin, the
expected counts of [judged occupied, judged free] of occupied / free stalls (Jeffreys-
smoothed into the model's cell probabilities). ``misaligned_share`` is written for people.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from agent.model.atomic import write_atomic
from agent.model.belief import Markov, Measurement, StallModel
from agent.model.bounds import parse_json, parse_toml
from agent.model.errors import InputError

SCHEMA = "parkagent.calibration/1"
COUNT_KEYS = ("occupied_observed", "occupied_judged_free", "free_observed", "free_judged_occupied")
# Rates are kept inside this range: a measured 0 % would make one judgement final, and a
# rate of 50 % or more says the judgement carries no information.
RATE_MIN, RATE_MAX = 0.001, 0.45
DEFAULT_TURNOVER_PER_H = 0.5
# Confidence bins (on |2 p_occupied - 1|) the error rates are counted in: resolution, not
# rates; each bin's rates are measured.
DEFAULT_CONFIDENCE_EDGES = (0.6, 0.9)


@dataclass
class KindCalibration:
    occupied_observed: int = 0
    occupied_judged_free: int = 0
    free_observed: int = 0
    free_judged_occupied: int = 0
    turnover_per_h: float = DEFAULT_TURNOVER_PER_H
    prior_occupancy: float | None = None
    # Hand-set rates (a file without counts); None: from the counts.
    type1_given: float | None = None
    type2_given: float | None = None
    # The split into well-registered and misregistered segments (None: not measured,
    # the plain rates are used and no message is thought misregistered).
    fit: SegmentFit | None = None

    def add_counts(self, counts: Mapping) -> None:
        for k in COUNT_KEYS:
            setattr(self, k, getattr(self, k) + int(counts.get(k, 0)))

    @property
    def type1(self) -> float | None:
        """The measured Type I rate (occupied stalls judged free), as evaluate reports it."""
        if self.type1_given is not None:
            return self.type1_given
        n = self.occupied_observed
        return self.occupied_judged_free / n if n else None

    @property
    def type2(self) -> float | None:
        if self.type2_given is not None:
            return self.type2_given
        n = self.free_observed
        return self.free_judged_occupied / n if n else None

    def smoothed(self) -> tuple[float | None, float | None]:
        """(Type I, Type II) for the model: Jeffreys-smoothed counts, or the given rates."""

        def rate(given, errors, n):
            if given is not None:
                return float(given)
            if n <= 0:
                return None
            return (errors + 0.5) / (n + 1.0)

        return (
            rate(self.type1_given, self.occupied_judged_free, self.occupied_observed),
            rate(self.type2_given, self.free_judged_occupied, self.free_observed),
        )

    def prior(self) -> float | None:
        if self.prior_occupancy is not None:
            return float(self.prior_occupancy)
        n = self.occupied_observed + self.free_observed
        if n == 0:
            return None
        return (self.occupied_observed + 1.0) / (n + 2.0)

    def to_dict(self) -> dict:
        d: dict = {k: getattr(self, k) for k in COUNT_KEYS}
        for name in ("type1", "type2"):
            v = getattr(self, name)
            if v is not None:
                d[name] = round(v, 6)
        p = self.prior()
        if p is not None:
            d["prior_occupancy"] = p  # unrounded: the model read back is the same
        d["turnover_per_h"] = self.turnover_per_h
        if self.fit is not None:
            d.update(self.fit.to_dict())
            d["misaligned_share"] = round(self.misaligned_share(), 6)
        return d

    def misaligned_share(self) -> float:
        """The model's prior probability that a message is misregistered, smoothed like a
        rate (one misregistered segment in 30 is not 1/30 exactly, none is not never)."""
        if self.fit is None or self.fit.segments == 0:
            return 0.0
        return (self.fit.misaligned_segments + 0.5) / (self.fit.segments + 1.0)

    def aligned_rates(self) -> tuple[float | None, float | None]:
        """(Type I, Type II) of the well-registered segments, smoothed; None: no fit."""
        if self.fit is None:
            return None, None
        a = self.fit.aligned
        n1, n2 = a["occupied_observed"], a["free_observed"]
        return (
            (a["occupied_judged_free"] + 0.5) / (n1 + 1.0) if n1 > 0 else None,
            (a["free_judged_occupied"] + 0.5) / (n2 + 1.0) if n2 > 0 else None,
        )


@dataclass
class Calibration:
    kinds: dict[str, KindCalibration]
    pooled: KindCalibration
    sources: list[str] = field(default_factory=list)
    created_utc: str = ""

    def model_for_kind(self, kind: str | None) -> StallModel:
        """The kind's measurement and Markov model; rates it lacks come from the pool."""
        k = self.kinds.get(kind or "", self.pooled)
        t1, t2 = k.smoothed()
        a1, a2 = k.aligned_rates()
        if a1 is not None and a2 is not None:
            # The misregistered segments' errors are the mixture's share, not the rates'.
            t1, t2 = a1, a2
        p1, p2 = self._pooled_rates()
        t1 = t1 if t1 is not None else p1
        t2 = t2 if t2 is not None else p2
        if t1 is None or t2 is None:
            raise ValueError("the calibration has no observed occupied or no free stalls")
        prior = k.prior()
        if prior is None:
            prior = self.pooled.prior()
        if prior is None:
            prior = 0.5
        clip = lambda r: min(max(r, RATE_MIN), RATE_MAX)  # noqa: E731
        edges: tuple = ()
        occ_cells: tuple = ()
        free_cells: tuple = ()
        fit = k.fit
        if fit is not None and fit.cells_occupied and sum(map(sum, fit.cells_occupied)) > 0:
            edges = tuple(float(e) for e in fit.edges)
            po, pf = _never_contrary(_cell_probs(fit.cells_occupied), _cell_probs(fit.cells_free))
            occ_cells = tuple(map(tuple, po.tolist()))
            free_cells = tuple(map(tuple, pf.tolist()))
        return StallModel(
            Measurement(
                clip(t1),
                clip(t2),
                edges,
                occ_cells,
                free_cells,
                min(k.misaligned_share(), RATE_MAX),
            ),
            Markov.from_turnover(min(max(prior, 0.02), 0.98), k.turnover_per_h),
        )

    def _pooled_rates(self) -> tuple[float | None, float | None]:
        """The pool's rates; for a file of hand-set rates without counts, the worst of the
        kinds' (a stall of unknown kind is not trusted more than any known one)."""
        p1, p2 = self.pooled.smoothed()
        rates = [kc.smoothed() for kc in self.kinds.values()]
        if p1 is None:
            p1 = max((r[0] for r in rates if r[0] is not None), default=None)
        if p2 is None:
            p2 = max((r[1] for r in rates if r[1] is not None), default=None)
        return p1, p2

    def models(self) -> dict[str, StallModel]:
        """Every kind's model, and "" for the pool (stalls of an unknown kind)."""
        out = {kind: self.model_for_kind(kind) for kind in self.kinds}
        out[""] = self.model_for_kind(None)
        return out

    def model_lookup(self, kinds: Mapping[str, str] | None = None):
        """stall_id -> its kind's model (``kinds``: stall_id -> kind, as a stall map's
        ``kind_by_id()``); the pooled model for stalls of no known kind."""
        models = self.models()
        kinds = dict(kinds or {})
        pooled = models[""]

        def model_for(stall_id: str) -> StallModel:
            return models.get(kinds.get(stall_id, ""), pooled)

        return model_for

    def to_dict(self) -> dict:
        return {
            "schema": SCHEMA,
            "created_utc": self.created_utc,
            "sources": list(self.sources),
            "kinds": {k: v.to_dict() for k, v in sorted(self.kinds.items())},
            "all": self.pooled.to_dict(),
        }


def calibration_from_counts(
    by_kind: Mapping[str, Mapping],
    sources: Iterable[str] = (),
    turnover_per_h: float | Mapping[str, float] = DEFAULT_TURNOVER_PER_H,
    prior_occupancy: Mapping[str, float] | None = None,
    segments: Mapping[str, list] | None = None,
    edges: tuple[float, ...] = DEFAULT_CONFIDENCE_EDGES,
) -> Calibration:
    """``by_kind``: kind -> counts (agent.lab.evaluate.Counts as a dict, or the Counts itself).
    Stalls of kind "unknown" (not in the trip's map) are left out. ``segments``: kind ->
    the evaluated segments' judgements (``segment_judgements``), to measure the share of
    misregistered segments and the rates per confidence bin (``fit_segments``)."""
    kinds: dict[str, KindCalibration] = {}
    pooled = KindCalibration()
    prior_occupancy = prior_occupancy or {}

    def turnover(kind: str) -> float:
        if isinstance(turnover_per_h, Mapping):
            return float(turnover_per_h.get(kind, turnover_per_h.get("", DEFAULT_TURNOVER_PER_H)))
        return float(turnover_per_h)

    for kind, counts in by_kind.items():
        if kind == "unknown":
            continue
        if not isinstance(counts, Mapping):
            counts = {k: getattr(counts, k) for k in COUNT_KEYS}
        kc = kinds.setdefault(
            kind,
            KindCalibration(
                turnover_per_h=turnover(kind), prior_occupancy=prior_occupancy.get(kind)
            ),
        )
        kc.add_counts(counts)
        pooled.add_counts(counts)
    pooled.turnover_per_h = turnover("")
    pooled.prior_occupancy = prior_occupancy.get("")
    if segments:
        every = []
        for kind, segs in segments.items():
            if kind == "unknown" or kind not in kinds or not segs:
                continue
            every += list(segs)
            kc = kinds[kind]
            kc.fit = fit_segments(list(segs), kc.prior() or 0.5, edges)
        if every:
            pooled.fit = fit_segments(every, pooled.prior() or 0.5, edges)
    return Calibration(
        kinds,
        pooled,
        sorted(set(sources)),
        datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    )


def merge_counts(into: dict[str, dict], by_kind: Mapping[str, Mapping]) -> None:
    for kind, counts in by_kind.items():
        if not isinstance(counts, Mapping):
            counts = {k: getattr(counts, k) for k in COUNT_KEYS}
        slot = into.setdefault(kind, dict.fromkeys(COUNT_KEYS, 0))
        for k in COUNT_KEYS:
            slot[k] += int(counts.get(k, 0))


def counts_from_evaluate_json(doc, where: str) -> tuple[dict[str, dict], list[str]]:
    """Counts per kind summed over the trips of a ``parkagent evaluate --json`` document."""
    if not isinstance(doc, dict):
        raise InputError(where, "not an evaluate --json document (expected an object)")
    out: dict[str, dict] = {}
    for trip, ev in doc.items():
        if not isinstance(ev, dict) or not isinstance(ev.get("by_kind"), dict):
            raise InputError(where, f"trip {trip!r}: no 'by_kind' counts")
        try:
            merge_counts(out, ev["by_kind"])
        except (TypeError, ValueError, AttributeError):
            raise InputError(where, f"trip {trip!r}: counts must be integers") from None
    return out, list(doc)


# ------------------------------------------------------------- misregistered segments

EM_ITERATIONS = 200
# Fewer evaluated segments than this say too little to tell misregistered ones from the
# rest (one segment would give a prior share of 25 %): the plain rates are used instead.
MIN_FIT_SEGMENTS = 5
# A confidence bin needs judgements from at least this many segments: within a segment
# the unsure judgements are wrong or right together (one registration, one pitch alias),
# so a bin filled by two or three segments measures those segments, not the detector. A
# thinner bin is merged into the next surer one (with too few, into none: no bins).
MIN_BIN_SEGMENTS = 10


def confidence(p_occupied) -> float:
    """The detector's confidence in its judgement, c = |2 p_occupied - 1| (nan: none)."""
    if p_occupied is None or isinstance(p_occupied, bool):
        return math.nan
    try:
        p = float(p_occupied)
    except (TypeError, ValueError):
        return math.nan
    return abs(2.0 * p - 1.0) if 0.0 <= p <= 1.0 else math.nan


def segment_judgements(messages: Iterable[dict], truth, kinds: Mapping[str, str]) -> dict:
    """kind -> one array (n, 3) per message of (truly occupied, judged occupied,
    confidence) for the stalls the truth knows (as ``agent.lab.evaluate`` counts them: the
    state over the segment); stalls of no known kind are left out."""
    out: dict[str, list] = {}
    for msg in messages:
        seg = msg.get("segment", {})
        t0, t1 = float(seg.get("t_start", 0.0)), float(seg.get("t_end", 0.0))
        rows: dict[str, list] = {}
        for s in msg.get("stalls", []):
            kind = kinds.get(str(s["id"]))
            occ = truth.occupied_at(str(s["id"]), t0, t1)
            if kind is None or kind == "unknown" or occ is None:
                continue
            rows.setdefault(kind, []).append(
                (float(bool(occ)), float(bool(s["occupied"])), confidence(s.get("p_occupied")))
            )
        for kind, r in rows.items():
            out.setdefault(kind, []).append(np.array(r, float))
    return out


def segments_from_evaluate_json(doc) -> dict:
    """The same from ``parkagent evaluate --json`` output (per-segment counts by kind; no
    confidences). Documents without segments give nothing."""
    out: dict[str, list] = {}
    if not isinstance(doc, dict):
        return out
    for ev in doc.values():
        segs = ev.get("segments") if isinstance(ev, dict) else None
        if not isinstance(segs, list):
            continue
        for seg in segs:
            by_kind = seg.get("by_kind") if isinstance(seg, dict) else None
            if not isinstance(by_kind, dict):
                continue
            for kind, c in by_kind.items():
                if kind == "unknown" or not isinstance(c, dict):
                    continue
                try:
                    n1, e1 = int(c["occupied_observed"]), int(c["occupied_judged_free"])
                    n2, e2 = int(c["free_observed"]), int(c["free_judged_occupied"])
                except (KeyError, TypeError, ValueError):
                    continue
                if min(n1, e1, n2, e2) < 0 or e1 > n1 or e2 > n2 or n1 + n2 == 0:
                    continue
                rows = (
                    [(1.0, 0.0)] * e1
                    + [(1.0, 1.0)] * (n1 - e1)
                    + [(0.0, 1.0)] * e2
                    + [(0.0, 0.0)] * (n2 - e2)
                )
                a = np.full((len(rows), 3), math.nan)
                a[:, :2] = rows
                out.setdefault(str(kind), []).append(a)
    return out


@dataclass
class SegmentFit:
    """The two-component fit of evaluated segments (``fit_segments``)."""

    segments: int
    misaligned_segments: float  # the expected number of misregistered segments
    aligned: dict  # COUNT_KEYS -> expected counts over the well-registered segments
    edges: tuple[float, ...]
    cells_occupied: list  # per bin [judged occupied, judged free] of occupied stalls
    cells_free: list

    def to_dict(self) -> dict:
        # Unrounded (expected counts are fractional): the model read back is the same.
        # Flat keys: the TOML form has one table per kind.
        d: dict = {"segments": self.segments, "misaligned_segments": self.misaligned_segments}
        d |= {f"aligned_{k}": v for k, v in self.aligned.items()}
        if self.cells_occupied:
            d["confidence_edges"] = list(self.edges)
            d["confidence_occupied"] = [list(c) for c in self.cells_occupied]
            d["confidence_free"] = [list(c) for c in self.cells_free]
        return d


def _cell_probs(counts: np.ndarray) -> np.ndarray:
    """Jeffreys-smoothed cell probabilities of (bins, 2) counts of one state."""
    c = np.asarray(counts, float) + 0.5
    return c / c.sum()


def _never_contrary(po: np.ndarray, pf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cell probabilities given occupied / free, such that no judgement is evidence of the
    contrary of what it says: where the counts say so (an unsure bin whose judgements a few
    calibration segments got wrong together, all on the same wrong pitch alias), the cell
    says nothing (both states get the cells' mean). A bin's errors are correlated within
    a segment, so a handful of segments cannot establish that a detector is reliably
    wrong; taken at face value they would make the fusion reject the next good message."""
    po, pf = np.array(po, float), np.array(pf, float)
    for b in range(po.shape[0]):
        if po[b, 0] < pf[b, 0]:  # "occupied" more likely when free
            po[b, 0] = pf[b, 0] = 0.5 * (po[b, 0] + pf[b, 0])
        if pf[b, 1] < po[b, 1]:  # "free" more likely when occupied
            po[b, 1] = pf[b, 1] = 0.5 * (po[b, 1] + pf[b, 1])
    return po / po.sum(), pf / pf.sum()


def _supported_edges(edges: tuple, conf: np.ndarray, seg_of: np.ndarray) -> tuple:
    """The edges whose bins each hold judgements of ``MIN_BIN_SEGMENTS`` segments."""
    edges = list(edges)
    while edges:
        b = np.searchsorted(np.asarray(edges, float), conf, side="right")
        support = [len(set(seg_of[b == i].tolist())) for i in range(len(edges) + 1)]
        thin = [i for i, n in enumerate(support) if n < MIN_BIN_SEGMENTS]
        if not thin:
            break
        # Merge the least sure thin bin with its surer neighbour (the top bin, with its
        # lower one).
        i = thin[0]
        del edges[min(i, len(edges) - 1)]
    return tuple(edges)


def fit_segments(
    segments: list[np.ndarray],
    prior: float,
    edges: tuple[float, ...] = DEFAULT_CONFIDENCE_EDGES,
) -> SegmentFit | None:
    """Splits evaluated segments into well-registered and misregistered ones (EM on a
    two-component mixture, per segment): a well-registered segment's judgements follow
    the measurement model (rates per confidence bin where the judgements carry a
    confidence), a misregistered one's are reports of other stalls, judged occupied with
    the same probability whatever the stall holds (the fusion's ``mixture_likelihood``
    with the stationary occupancy ``prior``). Errors that come a whole segment at a time
    are then counted once, as the misregistered share, and not spread as a higher error
    rate over every judgement. None with fewer than ``MIN_FIT_SEGMENTS`` segments that
    judged anything."""
    segs = [s for s in segments if len(s)]
    if len(segs) < MIN_FIT_SEGMENTS:
        return None
    X = np.vstack(segs)
    seg_of = np.repeat(np.arange(len(segs)), [len(s) for s in segs])
    truth, judged, conf = X[:, 0] > 0.5, X[:, 1] > 0.5, X[:, 2]
    has_conf = np.isfinite(conf)
    edges = _supported_edges(tuple(edges), conf[has_conf], seg_of[has_conf])
    use_cells = bool(has_conf.any()) and bool(edges)
    b = np.searchsorted(np.asarray(edges, float), np.where(has_conf, conf, 0.0), side="right")
    col = np.where(judged, 0, 1)
    nb = len(edges) + 1
    resp = np.zeros(len(segs))
    eps = 0.05
    for _ in range(EM_ITERATIONS):
        w = 1.0 - resp[seg_of]
        # The plain rates (judgements of unknown confidence) and the cells, weighted.
        n1, e1 = w[truth].sum(), w[truth & ~judged].sum()
        n2, e2 = w[~truth].sum(), w[~truth & judged].sum()
        t1, t2 = (e1 + 0.5) / (n1 + 1.0), (e2 + 0.5) / (n2 + 1.0)
        lo = np.where(judged, 1.0 - t1, t1)
        lf = np.where(judged, t2, 1.0 - t2)
        if use_cells:
            co = np.zeros((nb, 2))
            cf = np.zeros((nb, 2))
            m = has_conf
            np.add.at(co, (b[m & truth], col[m & truth]), w[m & truth])
            np.add.at(cf, (b[m & ~truth], col[m & ~truth]), w[m & ~truth])
            po, pf = _never_contrary(_cell_probs(co), _cell_probs(cf))
            lo = np.where(m, po[b, col], lo)
            lf = np.where(m, pf[b, col], lf)
        good = np.where(truth, lo, lf)
        bad = prior * lo + (1.0 - prior) * lf
        log_ratio = np.bincount(seg_of, np.log(bad) - np.log(good), minlength=len(segs))
        x = np.clip(math.log(eps / (1.0 - eps)) + log_ratio, -700.0, 700.0)
        new = 1.0 / (1.0 + np.exp(-x))
        eps = min(max((new.sum() + 0.5) / (len(segs) + 1.0), 1e-6), 0.5)
        if np.max(np.abs(new - resp)) < 1e-9:
            resp = new
            break
        resp = new
    w = 1.0 - resp[seg_of]
    aligned = {
        "occupied_observed": float(w[truth].sum()),
        "occupied_judged_free": float(w[truth & ~judged].sum()),
        "free_observed": float(w[~truth].sum()),
        "free_judged_occupied": float(w[~truth & judged].sum()),
    }
    cells_o, cells_f = [], []
    if use_cells:
        co = np.zeros((nb, 2))
        cf = np.zeros((nb, 2))
        m = has_conf
        np.add.at(co, (b[m & truth], col[m & truth]), w[m & truth])
        np.add.at(cf, (b[m & ~truth], col[m & ~truth]), w[m & ~truth])
        cells_o, cells_f = co.tolist(), cf.tolist()
    return SegmentFit(
        len(segs), float(resp.sum()), aligned, tuple(edges) if use_cells else (), cells_o, cells_f
    )


# -------------------------------------------------------------------------- files


def _num(v, key: str, where: str, integer: bool = False):
    ok = isinstance(v, int) if integer else isinstance(v, int | float)
    if not ok or isinstance(v, bool) or (not integer and not math.isfinite(v)) or v < 0:
        kind = "a non-negative integer" if integer else "a non-negative number"
        raise InputError(where, f"{key} must be {kind}")
    return v


def _kind_from_dict(d, key: str, where: str) -> KindCalibration:
    if not isinstance(d, dict):
        raise InputError(where, f"{key} must be a table / object")
    kc = KindCalibration()
    has_counts = any(k in d for k in COUNT_KEYS)
    for k in COUNT_KEYS:
        setattr(kc, k, _num(d.get(k, 0), f"{key}.{k}", where, integer=True))
    if not has_counts:
        for name in ("type1", "type2"):
            if name not in d:
                raise InputError(
                    where, f"{key}: give the counts ({', '.join(COUNT_KEYS)}) or {name}"
                )
            v = _num(d[name], f"{key}.{name}", where)
            if not 0.0 < v < 0.5:
                raise InputError(where, f"{key}.{name} must be a rate in (0, 0.5)")
            setattr(kc, f"{name}_given", float(v))
    if kc.occupied_judged_free > kc.occupied_observed or kc.free_judged_occupied > kc.free_observed:
        raise InputError(where, f"{key}: more errors than observations")
    if "segments" in d:
        kc.fit = _fit_from_dict(d, key, where)
    if "turnover_per_h" in d:
        kc.turnover_per_h = float(_num(d["turnover_per_h"], f"{key}.turnover_per_h", where))
    if "prior_occupancy" in d:
        p = _num(d["prior_occupancy"], f"{key}.prior_occupancy", where)
        if not 0.0 < p < 1.0:
            raise InputError(where, f"{key}.prior_occupancy must be in (0, 1)")
        kc.prior_occupancy = float(p)
    return kc


def _fit_from_dict(d: dict, key: str, where: str) -> SegmentFit:
    n = _num(d["segments"], f"{key}.segments", where, integer=True)
    bad = _num(d.get("misaligned_segments", 0.0), f"{key}.misaligned_segments", where)
    if bad > n:
        raise InputError(where, f"{key}: more misaligned segments than segments")
    aligned = {
        k: float(_num(d.get(f"aligned_{k}", 0.0), f"{key}.aligned_{k}", where)) for k in COUNT_KEYS
    }
    edges: tuple = ()
    cells_o: list = []
    cells_f: list = []
    if "confidence_edges" in d:
        e = d["confidence_edges"]
        if not isinstance(e, list) or not all(
            isinstance(x, int | float) and not isinstance(x, bool) and 0.0 < x < 1.0 for x in e
        ):
            raise InputError(where, f"{key}.confidence_edges: numbers in (0, 1)")
        if list(e) != sorted(e):
            raise InputError(where, f"{key}.confidence_edges must ascend")
        edges = tuple(float(x) for x in e)
        for name, out in (("confidence_occupied", cells_o), ("confidence_free", cells_f)):
            cells = d.get(name)
            if not isinstance(cells, list) or len(cells) != len(edges) + 1:
                raise InputError(where, f"{key}.{name}: {len(edges) + 1} pairs of counts")
            for c in cells:
                if not isinstance(c, list) or len(c) != 2:
                    raise InputError(where, f"{key}.{name}: pairs of counts")
                out.append([float(_num(x, f"{key}.{name}", where)) for x in c])
    return SegmentFit(int(n), float(bad), aligned, edges, cells_o, cells_f)


def parse_calibration(doc, where: str = "calibration") -> Calibration:
    if not isinstance(doc, dict):
        raise InputError(where, "a calibration file holds one object / table")
    if doc.get("schema", SCHEMA) != SCHEMA:
        raise InputError(where, f"unknown schema {doc.get('schema')!r} (expected {SCHEMA})")
    kinds_doc = doc.get("kinds", {})
    if not isinstance(kinds_doc, dict):
        raise InputError(where, "'kinds' must be a table / object")
    kinds = {str(k): _kind_from_dict(v, f"kinds.{k}", where) for k, v in kinds_doc.items()}
    if "all" in doc:
        pooled = _kind_from_dict(doc["all"], "all", where)
    else:
        pooled = KindCalibration()
        for kc in kinds.values():
            pooled.add_counts({k: getattr(kc, k) for k in COUNT_KEYS})
    sources = doc.get("sources", [])
    cal = Calibration(
        kinds,
        pooled,
        [str(s) for s in sources] if isinstance(sources, list) else [],
        str(doc.get("created_utc", "")),
    )
    try:
        cal.models()
    except ValueError as e:
        raise InputError(where, str(e)) from None
    return cal


def load_calibration(path: str | Path) -> Calibration:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such calibration file") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(path, "not UTF-8 text") from None
    if text.lstrip().startswith("{"):
        doc = parse_json(text, path)
    else:
        doc = parse_toml(text, path)
    return parse_calibration(doc, str(path))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def to_toml(doc: dict) -> str:
    lines = ["# parkagent calibration: measured detector error rates per parking kind"]
    tables = []
    for k, v in doc.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for name, table in tables:
        sub = [(k, v) for k, v in table.items() if isinstance(v, dict)]
        flat = [(k, v) for k, v in table.items() if not isinstance(v, dict)]
        if flat or not sub:
            lines += ["", f"[{name}]"] + [f"{k} = {_toml_value(v)}" for k, v in flat]
        for k, v in sub:
            lines += ["", f"[{name}.{json.dumps(k)}]"]
            lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def write_calibration(path: str | Path, cal: Calibration) -> None:
    """JSON, or TOML when the name ends in .toml; atomically (a reader never sees half)."""
    path = Path(path)
    doc = cal.to_dict()
    text = to_toml(doc) if path.suffix == ".toml" else json.dumps(doc, indent=1) + "\n"
    try:
        write_atomic(path, text.encode("utf-8"))
    except OSError as e:
        raise InputError(path, f"cannot write: {e.strerror}") from None
