"""The per-stall recursive Bayesian update (the seed paper's section III-D), pure.

The seed paper updates the shared map trip by trip: p(m | s, z) is proportional to
p(z | s, m) p(m | s), where the prior p(m | s) is the map after the earlier trips. Here
each stall's state m is occupied or free, and z is one judgement of a probe car's
detector (``occupied`` in an occupancy message), so:

- **Measurement.** p(z | m) comes from the detector's measured error rates (docs/formats.md
  §8 (error rates), the paper's Table I), kept per parking kind in a calibration file
  (``agent.model.calibration``), never constants here:
  P(judged free | occupied) = Type I rate (``type1``),
  P(judged occupied | free) = Type II rate (``type2``). The update is
  p' = p L_occ / (p L_occ + (1 - p) L_free) with (L_occ, L_free) = (1 - type1, type2)
  for an "occupied" judgement and (type1, 1 - type2) for a "free" one.
  Where the calibration counted the errors per bin of the detector's confidence
  |2 p_occupied - 1| and the message carries p_occupied, the bin's rates are used: an
  unsure judgement (the detector's registration split between pitch aliases) weighs
  little, a sure one much.
- **Misregistered messages.** A pass whose along-row registration took the wrong pitch
  alias reports every stall one stall off: its errors are correlated, and a model of
  independent judgements over-trusts it. So each message is, with the prior probability
  ``misaligned`` (calibration: the share of misregistered segments), a report of other
  stalls, p(z | m) = (1 - eps) p_good(z | m) + eps p_bad(z), jointly over its stalls.
  Whether a message is well registered shows only against the others, so the recent
  messages (a window as long as the stalls stay correlated) are labelled together by the
  exact joint likelihood of whole labellings, the stalls being independent hidden Markov
  chains given the labels (``agent.model.alignment``: a few candidate labellings, those
  that flip a consistent group of messages at once among them, then single flips). Each
  judgement then enters with the mixture likelihood (``mixture_likelihood``) at its
  weight: P(its message is well registered) given the other messages' labels, its own
  stall's factor left out, so a stall that truly changed does not discredit its own
  report. A misregistered first report, which nothing could contradict when it came, is
  recognised once well-registered ones outnumber it; three agreeing misregistered
  messages after one good one do not outvote a row's history, which would need every
  stall of the row to have changed within minutes.
- **Prediction.** Parked cars come and go, so between observations the belief relaxes
  toward the prior. A two-state continuous-time Markov chain per stall, arrivals (free to
  occupied) at rate a and departures at rate d, has the stationary occupancy
  pi = a / (a + d) and the exact transition p(t + dt) = pi + (p(t) - pi) exp(-(a + d) dt):
  an old observation fades with the time since it was made, and a stall unseen for long
  is back at the prior.

Observations may arrive out of time order (one car's spool is uploaded hours after
another car's live datagrams). ``BeliefMap`` keeps each stall's recent observations (with
the likelihoods they were fused with) and,
when one arrives older than the stall's belief, recomputes the stall from them in time
order, so that the belief does not depend on the order of arrival. Observations older
than the Markov model's horizon (when an observation's weight has fallen below 1e-4) are
forgotten: the chain has mixed, they no longer matter.

No I/O here: the service (``agent.backend.service``) persists what this computes, and the
in-vehicle daemon can keep a ``BeliefMap`` of its own passes in memory.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

import numpy as np

from agent.model import alignment

# No belief is ever certain: after many agreeing passes p would round to exactly 0 or 1 in
# floating point, and then no contrary observation could ever move it again.
P_MIN = 1e-6
P_MAX = 1.0 - P_MIN
# An observation whose weight in the belief has decayed below this is forgotten.
FORGET_TOLERANCE = 1e-4
# Per stall, at most this many observations are kept for out-of-order recomputation
# (bounds memory when the Markov model has no decay).
MAX_HISTORY = 256
# Recent messages are weighed again while the Markov weight between their time and the new
# message's, exp(-rate dt), is at least this (further apart, the stalls have had time to
# change and say little about each other); at most this many are kept. Bounds on the
# work, not model numbers.
REVISIT_CORRELATION = 0.25
MAX_MESSAGES = 512
# Of those, the newest this many are labelled jointly (agent.model.alignment: its
# candidates cost messages^2 x observations); older ones keep the weights they have and
# enter as fixed likelihoods. A lot passed every ten minutes has ~14 messages in its window.
MAX_JOINT_MESSAGES = 24


def _clip_p(p: float) -> float:
    return min(max(p, P_MIN), P_MAX)


@dataclass(frozen=True)
class Measurement:
    """p(z | m) of one detector judgement, from the measured error rates.

    ``type1`` / ``type2`` are the rates of a judgement whose confidence is unknown. With
    ``edges`` (confidence bin edges on c = |2 p_occupied - 1|, ascending, inside (0, 1)),
    ``occ_cells[b]`` = (P(judged occupied, bin b | occupied), P(judged free, bin b |
    occupied)) and ``free_cells[b]`` the same given free: a judgement the detector was
    sure of weighs more than one it was not (measured, not assumed: calibration counts
    the errors per bin). ``misaligned``: the prior probability that a message is a
    misregistered report (its judgements belong to other stalls), see ``message_weights``.
    """

    type1: float  # P(judged free | occupied): the paper's Type I error rate
    type2: float  # P(judged occupied | free): Type II
    edges: tuple[float, ...] = ()
    occ_cells: tuple[tuple[float, float], ...] = ()
    free_cells: tuple[tuple[float, float], ...] = ()
    misaligned: float = 0.0

    def __post_init__(self) -> None:
        for name in ("type1", "type2"):
            v = getattr(self, name)
            if not (isinstance(v, float | int) and 0.0 < v < 1.0):
                raise ValueError(f"{name} must be a rate in (0, 1), got {v!r}")
        if self.type1 + self.type2 >= 1.0:
            # A detector this bad says nothing (or the opposite of what it means).
            raise ValueError(
                f"type1 + type2 = {self.type1 + self.type2:.3f} >= 1: the judgements carry "
                "no information"
            )
        if not 0.0 <= self.misaligned < 1.0:
            raise ValueError(f"misaligned must be in [0, 1), got {self.misaligned!r}")
        if self.edges or self.occ_cells or self.free_cells:
            nb = len(self.edges) + 1
            if len(self.occ_cells) != nb or len(self.free_cells) != nb:
                raise ValueError(f"{len(self.edges)} confidence edges need {nb} cells per state")
            if list(self.edges) != sorted(self.edges) or not all(0.0 < e < 1.0 for e in self.edges):
                raise ValueError("confidence edges must ascend inside (0, 1)")
            for cells in (self.occ_cells, self.free_cells):
                flat = [v for c in cells for v in c]
                if not all(0.0 < v < 1.0 for v in flat) or abs(sum(flat) - 1.0) > 1e-6:
                    raise ValueError("confidence cells must be probabilities summing to 1")

    def likelihood(
        self, judged_occupied: bool, p_reported: float | None = None
    ) -> tuple[float, float]:
        """(p(z | occupied), p(z | free)) of the judgement z (with the detector's own
        p_occupied, when the message carries one and the calibration has bins)."""
        if self.occ_cells and p_reported is not None and math.isfinite(p_reported):
            b = bisect.bisect_right(self.edges, abs(2.0 * float(p_reported) - 1.0))
            i = 0 if judged_occupied else 1
            return self.occ_cells[b][i], self.free_cells[b][i]
        if judged_occupied:
            return 1.0 - self.type1, self.type2
        return self.type1, 1.0 - self.type2


@dataclass(frozen=True)
class Markov:
    """Arrivals and departures of one stall: stationary occupancy ``prior`` and the
    relaxation rate ``rate_per_s`` = arrival rate + departure rate (0: nothing changes)."""

    prior: float
    rate_per_s: float

    def __post_init__(self) -> None:
        if not 0.0 < self.prior < 1.0:
            raise ValueError(f"prior occupancy must be in (0, 1), got {self.prior!r}")
        if not (self.rate_per_s >= 0.0 and math.isfinite(self.rate_per_s)):
            raise ValueError(f"rate must be finite and >= 0, got {self.rate_per_s!r}")

    @classmethod
    def from_turnover(cls, prior: float, turnover_per_h: float) -> Markov:
        """From the stationary occupancy and the turnover (arrivals + departures per stall
        and hour). A stall alternates occupied (mean To) and free (mean Tf) with
        pi = To / (To + Tf) and two changes per cycle, so To + Tf = 2 / turnover, the
        departure rate is 1 / To and the arrival rate 1 / Tf; their sum is
        turnover / (2 pi (1 - pi))."""
        if not 0.0 < prior < 1.0:
            raise ValueError(f"prior occupancy must be in (0, 1), got {prior!r}")
        if not turnover_per_h >= 0.0:
            raise ValueError(f"turnover must be >= 0, got {turnover_per_h!r}")
        return cls(prior, turnover_per_h / 3600.0 / (2.0 * prior * (1.0 - prior)))

    @property
    def arrival_per_s(self) -> float:
        return self.rate_per_s * self.prior

    @property
    def departure_per_s(self) -> float:
        return self.rate_per_s * (1.0 - self.prior)

    @property
    def turnover_per_h(self) -> float:
        return self.rate_per_s * 3600.0 * 2.0 * self.prior * (1.0 - self.prior)

    def predict(self, p: float, dt_s: float) -> float:
        """P(occupied) ``dt_s`` seconds after it was ``p``."""
        if dt_s <= 0.0 or self.rate_per_s == 0.0:
            return p
        return self.prior + (p - self.prior) * math.exp(-self.rate_per_s * dt_s)

    def horizon_s(self, tolerance: float = FORGET_TOLERANCE) -> float:
        """After this long an observation's weight exp(-rate dt) is below ``tolerance``."""
        if self.rate_per_s == 0.0:
            return math.inf
        return math.log(1.0 / tolerance) / self.rate_per_s


@dataclass(frozen=True)
class StallModel:
    measurement: Measurement
    markov: Markov


def update(p: float, judged_occupied: bool, measurement: Measurement) -> float:
    """Bayes' rule for one judgement: the posterior P(occupied) from the prior ``p``."""
    return update_likelihood(p, *measurement.likelihood(judged_occupied))


def update_likelihood(p: float, l_occ: float, l_free: float) -> float:
    """Bayes' rule with the likelihoods (p(z | occupied), p(z | free)) of an observation."""
    num = p * l_occ
    return _clip_p(num / (num + (1.0 - p) * l_free))


def predict_array(
    p: np.ndarray, dt_s: np.ndarray, prior: np.ndarray, rate_per_s: np.ndarray
) -> np.ndarray:
    """``Markov.predict`` over arrays (the whole map at one time)."""
    dt = np.maximum(np.asarray(dt_s, float), 0.0)
    prior = np.asarray(prior, float)
    return prior + (np.asarray(p, float) - prior) * np.exp(-np.asarray(rate_per_s) * dt)


def mixture_likelihood(
    l_occ: float, l_free: float, weight: float, prior: float
) -> tuple[float, float]:
    """The likelihoods of a judgement whose message is well registered with probability
    ``weight``: (1 - w) of the time it reports some other stall, at the stationary
    occupancy ``prior`` whatever this stall holds, p_bad(z) = prior l_occ + (1 - prior)
    l_free, the same for both states."""
    if weight >= 1.0:
        return l_occ, l_free
    bad = prior * l_occ + (1.0 - prior) * l_free
    return weight * l_occ + (1.0 - weight) * bad, weight * l_free + (1.0 - weight) * bad


@dataclass(frozen=True)
class Belief:
    """A stall's P(occupied) just after its latest observation, at time ``t``."""

    p_occupied: float
    t: float | None  # None: never observed (p_occupied is the prior)
    observations: int = 0
    last_judged: bool | None = None

    @property
    def last_seen(self) -> float | None:
        return self.t


def prior_belief(model: StallModel) -> Belief:
    return Belief(model.markov.prior, None)


def p_at(belief: Belief, t: float, model: StallModel) -> float:
    """The belief predicted to time ``t`` (never earlier than the belief itself)."""
    if belief.t is None:
        return model.markov.prior
    return model.markov.predict(belief.p_occupied, t - belief.t)


def observe(
    belief: Belief,
    t: float,
    judged_occupied: bool,
    model: StallModel,
    likelihood: tuple[float, float] | None = None,
) -> Belief:
    """Predict to ``t``, then update with the judgement: one recursive step.
    ``likelihood``: the observation's (p(z | occupied), p(z | free)); default the plain
    measurement model's."""
    p = p_at(belief, t, model)
    t_new = t if belief.t is None else max(t, belief.t)
    lik = likelihood or model.measurement.likelihood(judged_occupied)
    return Belief(
        update_likelihood(p, *lik),
        t_new,
        belief.observations + 1,
        bool(judged_occupied),
    )


Obs = tuple  # (t, judged_occupied) or (t, judged_occupied, l_occ, l_free)


def _lik(obs: Obs, model: StallModel) -> tuple[float, float] | None:
    return (float(obs[2]), float(obs[3])) if len(obs) >= 4 else None


def replay(observations: Iterable[Obs], model: StallModel, start: Belief | None = None) -> Belief:
    """The belief after ``observations`` (time, judged_occupied[, l_occ, l_free]) in the
    order given."""
    b = start or prior_belief(model)
    for obs in observations:
        b = observe(b, obs[0], obs[1], model, _lik(obs, model))
    return b


@dataclass(frozen=True)
class Fused:
    """One judgement of a message as fused: the stall's new belief, the likelihoods the
    judgement entered with (kept, so that a recomputation or a restart gives the same
    belief) and the message's weight (P(well registered)) for this stall."""

    stall_id: str
    belief: Belief
    l_occ: float
    l_free: float
    weight: float


@dataclass
class MessageRecord:
    """What the map keeps of a recent message to weigh it again when later ones come."""

    t: float
    stalls: list[str]
    judged: list[bool]
    good: list[tuple[float, float]]  # the measurement model's likelihoods, unmixed
    priors: list[float]
    misaligned: float
    weights: list[float]


@dataclass(frozen=True)
class Revision:
    """An earlier observation whose message was weighed again: its new likelihoods."""

    key: tuple
    stall_id: str
    t: float
    l_occ: float
    l_free: float
    weight: float


class BeliefMap:
    """The beliefs of many stalls, fed observation by observation in any order.

    ``model_for(stall_id)`` gives the stall's model (its kind's calibration). Each stall
    keeps its observations within the Markov horizon, each with the likelihoods it was
    fused with; ``observations`` in a Belief counts every observation ever made of the
    stall. Given those likelihoods the belief does not depend on the order of arrival.

    Each message (``fuse_message``) is weighed with the recent ones whose stalls are still
    correlated with its own (the Markov weight exp(-rate dt) at least
    ``REVISIT_CORRELATION``): their labels, well registered or not, by the joint
    likelihood of the window (``agent.model.alignment``), each stall's older observations
    entering with the likelihoods they were fused with.
    With ``keep_revisions`` the changed likelihoods of earlier observations are left in
    ``revisions`` for the caller to store (``take_revisions``); a map kept only in memory
    (the daemon's) does not need them.
    """

    def __init__(self, model_for: Callable[[str], StallModel], keep_revisions: bool = False):
        self.model_for = model_for
        self.keep_revisions = keep_revisions
        self.beliefs: dict[str, Belief] = {}
        self.history: dict[str, list[tuple[float, bool]]] = {}  # (t, judged) in time order
        self.likelihoods: dict[str, list[tuple[float, float]]] = {}  # (l_occ, l_free) of each
        self.keys: dict[str, list[tuple | None]] = {}  # the message of each observation
        self.messages: dict[tuple, MessageRecord] = {}
        self.revisions: list[Revision] = []
        self.recomputed = 0  # out-of-order arrivals that made a stall be recomputed
        self._anonymous = 0

    def __len__(self) -> int:
        return len(self.beliefs)

    def retains(self, stall_id: str, t: float) -> bool:
        """Whether an observation of the stall at ``t`` can still be fused exactly: the
        stall keeps every observation it ever had (then a late one is put in its place
        and the belief replayed from the prior), or ``t`` is not before the oldest one it
        keeps. Before that, the observations it has forgotten would be missing from the
        replay: the belief would be rebuilt from less than it knows."""
        b = self.beliefs.get(stall_id)
        hist = self.history.get(stall_id)
        if b is None or not hist or b.observations <= len(hist):
            return True
        return t >= hist[0][0]

    def clear(self) -> None:
        """Forgets everything (before the state is put back from storage)."""
        for d in (self.beliefs, self.history, self.likelihoods, self.keys, self.messages):
            d.clear()
        self.revisions.clear()

    def belief(self, stall_id: str) -> Belief:
        b = self.beliefs.get(stall_id)
        return b if b is not None else prior_belief(self.model_for(stall_id))

    def p_at(self, stall_id: str, t: float) -> float:
        return p_at(self.belief(stall_id), t, self.model_for(stall_id))

    def retained(self, stall_id: str) -> list[tuple[float, bool, float, float]]:
        """The stall's retained observations in time order: (t, judged, l_occ, l_free)."""
        return [
            (t, j, lo, lf)
            for (t, j), (lo, lf) in zip(
                self.history.get(stall_id, []), self.likelihoods.get(stall_id, []), strict=True
            )
        ]

    def _full(self, stall_id: str, obs: Obs) -> tuple[float, bool, float, float]:
        lik = _lik(obs, None) or self.model_for(stall_id).measurement.likelihood(bool(obs[1]))
        return (float(obs[0]), bool(obs[1]), float(lik[0]), float(lik[1]))

    def restore(self, stall_id: str, belief: Belief, history: Iterable[Obs] = ()) -> None:
        """Puts back a stall's state (from the service's database after a restart):
        ``history`` of (t, judged), (t, judged, l_occ, l_free) or (t, judged, l_occ,
        l_free, key)."""
        self.beliefs[stall_id] = belief
        full = sorted(
            (*self._full(stall_id, o), tuple(o[4]) if len(o) > 4 and o[4] is not None else None)
            for o in history
        )
        self.history[stall_id] = [(o[0], o[1]) for o in full]
        self.likelihoods[stall_id] = [(o[2], o[3]) for o in full]
        self.keys[stall_id] = [o[4] for o in full]

    def restore_message(self, key: tuple, t: float, stalls: list[tuple[str, bool, object, float]]):
        """Puts back a recent message (after a restart): its (stall_id, judged,
        p_reported, weight) as stored, so that it can be weighed again."""
        models = [self.model_for(sid) for sid, _, _, _ in stalls]
        self.messages[tuple(key)] = MessageRecord(
            float(t),
            [sid for sid, _, _, _ in stalls],
            [bool(z) for _, z, _, _ in stalls],
            [
                m.measurement.likelihood(bool(z), None if p is None else float(p))
                for m, (_, z, p, _) in zip(models, stalls, strict=True)
            ],
            [m.markov.prior for m in models],
            max((m.measurement.misaligned for m in models), default=0.0),
            [1.0 if w is None else float(w) for _, _, _, w in stalls],
        )

    def observe(
        self,
        stall_id: str,
        t: float,
        judged_occupied: bool,
        likelihood: tuple[float, float] | None = None,
        key: tuple | None = None,
    ) -> Belief:
        """One judgement; ``likelihood``: its (p(z | occupied), p(z | free)), by default
        the stall's plain measurement model's; ``key``: its message's."""
        model = self.model_for(stall_id)
        old = self.belief(stall_id)
        hist = self.history.setdefault(stall_id, [])
        liks = self.likelihoods.setdefault(stall_id, [])
        keys = self.keys.setdefault(stall_id, [])
        t, judged, l_occ, l_free = self._full(stall_id, (t, judged_occupied, *(likelihood or ())))
        if old.t is None or t >= old.t:
            hist.append((t, judged))
            liks.append((l_occ, l_free))
            keys.append(key)
            new = observe(old, t, judged, model, (l_occ, l_free))
        else:
            # Late: re-run the stall's retained observations in time order from the prior.
            k = bisect.bisect_right(hist, (t, judged))
            hist.insert(k, (t, judged))
            liks.insert(k, (l_occ, l_free))
            keys.insert(k, key)
            new = replace(
                replay(self.retained(stall_id), model),
                observations=old.observations + 1,
            )
            self.recomputed += 1
        horizon = model.markov.horizon_s()
        cut = 0
        if math.isfinite(horizon):
            cut = bisect.bisect_left(hist, (hist[-1][0] - horizon, False))
        cut = max(cut, len(hist) - MAX_HISTORY)
        if cut > 0:
            del hist[:cut]
            del liks[:cut]
            del keys[:cut]
        self.beliefs[stall_id] = new
        return new

    def _recompute(self, stall_id: str) -> Belief:
        old = self.belief(stall_id)
        new = replace(
            replay(self.retained(stall_id), self.model_for(stall_id)),
            observations=old.observations,
        )
        self.beliefs[stall_id] = new
        return new

    def _set_weights(self, key: tuple, rec: MessageRecord, weights: list[float]) -> set[str]:
        """Gives a kept message's observations the likelihoods of these weights."""
        changed = set()
        for i, (sid, w) in enumerate(zip(rec.stalls, weights, strict=True)):
            if w == rec.weights[i]:
                continue
            rec.weights[i] = w
            eff = mixture_likelihood(*rec.good[i], w, rec.priors[i])
            keys = self.keys.get(sid, [])
            for j in range(len(keys)):
                if keys[j] == key:
                    self.likelihoods[sid][j] = eff
                    changed.add(sid)
        return changed

    def fuse_message(self, msg: dict) -> list[Fused]:
        """Every stall judgement of one (validated) occupancy message, observed at the end
        of its segment (when the probe car last saw the stalls it reports); then the
        recent messages, this one among them, are weighed again jointly (class
        docstring, ``agent.model.alignment``). The detector's
        ``p_occupied``, where the message carries it, picks the judgement's confidence bin
        (``Measurement.likelihood``). The message is known by (vehicle_id, seq)."""
        t = float(msg["segment"]["t_end"])
        if "vehicle_id" in msg and "seq" in msg:
            key = (str(msg["vehicle_id"]), int(msg["seq"]))
        else:
            self._anonymous += 1
            key = ("", -self._anonymous)
        stalls = [(str(s["id"]), bool(s["occupied"]), s.get("p_occupied")) for s in msg["stalls"]]
        models = [self.model_for(sid) for sid, _, _ in stalls]
        good = [
            m.measurement.likelihood(z, None if p is None else float(p))
            for m, (_, z, p) in zip(models, stalls, strict=True)
        ]
        priors = [m.markov.prior for m in models]
        eps = max((m.measurement.misaligned for m in models), default=0.0)
        # The prior trust first; the window's weighing (_revisit) sets the weights.
        weights = [1.0 - eps] * len(stalls)
        for (sid, z, _), lik, w, pi in zip(stalls, good, weights, priors, strict=True):
            self.observe(sid, t, z, mixture_likelihood(*lik, w, pi), key)
        if eps > 0.0 and stalls:
            rec = MessageRecord(
                t,
                [s for s, _, _ in stalls],
                [z for _, z, _ in stalls],
                good,
                priors,
                eps,
                list(weights),
            )
            self.messages[key] = rec
            self._revisit(key, rec, models)
        out = []
        for i, (sid, _, _) in enumerate(stalls):
            rec_w = self.messages[key].weights[i] if key in self.messages else weights[i]
            j = self.keys[sid].index(key) if key in self.keys.get(sid, []) else None
            lo, lf = self.likelihoods[sid][j] if j is not None else good[i]
            out.append(Fused(sid, self.belief(sid), lo, lf, rec_w))
        # The message's own observations are stored by the caller: not revisions.
        self.revisions = [r for r in self.revisions if r.key != key]
        return out

    def _revisit(self, key: tuple, rec: MessageRecord, models: list[StallModel]) -> None:
        rates = [m.markov.rate_per_s for m in models]
        window = math.inf if min(rates) == 0.0 else math.log(1 / REVISIT_CORRELATION) / min(rates)
        # Forget kept messages that no new one can reach any more.
        newest = max(r.t for r in self.messages.values())
        for k in [k for k, r in self.messages.items() if r.t < newest - window]:
            del self.messages[k]
        if len(self.messages) > MAX_MESSAGES:
            for k in sorted(self.messages, key=lambda k: self.messages[k].t)[:-MAX_MESSAGES]:
                del self.messages[k]
        mine = set(rec.stalls)
        near = sorted(
            (
                k
                for k, r in self.messages.items()
                if abs(r.t - rec.t) <= window and not mine.isdisjoint(r.stalls)
            ),
            key=lambda k: self.messages[k].t,
        )
        near = near[-MAX_JOINT_MESSAGES:]
        before = {k: list(self.messages[k].weights) for k in near}
        msgs = [self._window_message(k) for k in near]
        index = {k: i for i, k in enumerate(near)}
        chains = {}
        for sid in {sid for k in near for sid in self.messages[k].stalls}:
            model = self.model_for(sid)
            entries = []
            for (t, _), lik, k in zip(
                self.history.get(sid, []),
                self.likelihoods.get(sid, []),
                self.keys.get(sid, []),
                strict=True,
            ):
                if k in index:
                    entries.append((t, None, (index[k], self.messages[k].stalls.index(sid))))
                else:
                    entries.append((t, lik, None))
            chains[sid] = alignment.StallChain(
                tuple(entries), model.markov.prior, model.markov.rate_per_s
            )
        previous = [
            sum(self.messages[k].weights) >= 0.5 * len(self.messages[k].weights) for k in near
        ]
        _, weights = alignment.window_weights(msgs, chains, previous)
        dirty: set[str] = set()
        for k, w in zip(near, weights, strict=True):
            dirty |= self._set_weights(k, self.messages[k], w)
        for k in near if self.keep_revisions else ():
            r = self.messages[k]
            for i, (sid, w) in enumerate(zip(r.stalls, r.weights, strict=True)):
                if abs(w - before[k][i]) > 0.0:
                    j = self.keys[sid].index(k) if k in self.keys.get(sid, []) else None
                    if j is not None:
                        lo, lf = self.likelihoods[sid][j]
                        self.revisions.append(Revision(k, sid, r.t, lo, lf, w))
        for sid in dirty:
            self._recompute(sid)

    def _window_message(self, key: tuple) -> alignment.WindowMessage:
        r = self.messages[key]
        return alignment.WindowMessage(
            tuple(r.stalls), tuple(r.judged), tuple(r.good), tuple(r.priors), r.misaligned
        )

    def take_revisions(self) -> list[Revision]:
        """The earlier observations weighed again since the last call (to be stored)."""
        out, self.revisions = self.revisions, []
        return out

    def observe_message(self, msg: dict) -> list[tuple[str, Belief]]:
        """``fuse_message`` as (stall_id, belief) pairs."""
        return [(f.stall_id, f.belief) for f in self.fuse_message(msg)]
