"""Which recent messages were well registered: the joint posterior over a window, pure.

A pass whose along-row registration took the wrong pitch alias reports every stall one
stall over (``agent.model.belief``: the mixture p(z | m) = (1 - eps) p_good(z | m) + eps
p_bad(z)). Whether a message is such a report shows only against the others, and the
question is joint: a lot seen by one good pass and then by three misregistered ones (two
cars, the same wrong alias: the row shifted by a pitch is the one consistent alternative)
is read either as "three bad messages" or as "one bad message, and fifteen cars that
all came or went within the same two minutes". Weighing one message at a time against
the others' current weights (a sweep of local updates) can settle on the second reading:
from there no single message's flip raises the likelihood, the three have to be flipped
together. So the labels (good or misregistered) of the messages in a window are chosen by
the exact joint likelihood of a few whole configurations:

    log p(z, g) = sum_k log p(g_k) + sum_stalls log p(z_stall | g),

where, given the labels, the stalls are independent two-state hidden Markov chains
(``Markov``: arrivals and departures) observed through the good likelihoods of the
good-labelled messages, the uninformative p_bad(z) of the bad-labelled ones and the fixed
likelihoods of everything older; each term is one forward pass over the stall's
observations. The candidates: every message good; the labels the window had; and, for
each message, "the messages that agree with this one are good, the others bad" (a message
agrees with another when they judged nearly all of their common stalls alike), the moves
that flip a consistent group at once. The best one is then improved by single flips
until none helps (iterated conditional modes).

Each judgement's weight, P(its message is well registered), is then the exact
conditional given the other messages' labels, its own stall's factor left out (the
factor-graph message from the message to that stall): a stall that truly changed since
the last pass does not discredit its own report, and a misregistered message moves none
of its stalls much.

Messages of one car's pass share its GPS bias and the detector's registration memory, so
their errors are correlated; here they are independent draws, which makes a pair of
agreeing bad segments look less likely than it is. The stalls' history usually outweighs
that (fifteen simultaneous changes cost far more than a second bad label).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# Two messages agree when they judged at most this share of their common stalls
# differently (a pitch alias flips ~2 pi (1 - pi) of a row: 40 % at pi = 0.7; real
# changes between passes ten minutes apart, a few per cent).
AGREE_MAX_DIFFERENT = 0.2
MAX_FLIP_SWEEPS = 8


@dataclass(frozen=True)
class WindowMessage:
    """A message of the window: its judgements' good likelihoods (l_occ, l_free), their
    stalls' stationary occupancy, its judgements and its prior misregistration share."""

    stalls: tuple[str, ...]
    judged: tuple[bool, ...]
    good: tuple[tuple[float, float], ...]
    priors: tuple[float, ...]
    misaligned: float


# One observation of a stall in time order: (t, fixed likelihoods or None, (message index,
# judgement index) when it belongs to a window message, else None).
Entry = tuple


@dataclass(frozen=True)
class StallChain:
    """A stall's observations and its Markov model (stationary occupancy, rate 1/s).

    ``start``: the forward state (P(occupied), time, log-likelihood) after the stall's
    observations older than ``entries``, which do not depend on the labels (``folded``
    makes it); None: the chain starts at its stationary occupancy."""

    entries: tuple[Entry, ...]
    prior: float
    rate_per_s: float
    start: tuple[float, float, float] | None = None


def _step(p: float, t_prev: float | None, t: float, pi: float, rate: float) -> float:
    if t_prev is not None and rate > 0.0 and t > t_prev:
        return pi + (p - pi) * math.exp(-rate * (t - t_prev))
    return p


def folded(chain: StallChain) -> StallChain:
    """The same chain with its leading fixed observations (those before the first of a
    window message) folded into ``start``: a long history is walked once, not once per
    labelling tried."""
    k = next((i for i, e in enumerate(chain.entries) if e[1] is None), len(chain.entries))
    if k == 0:
        return chain
    pi, rate = chain.prior, chain.rate_per_s
    p, t_prev, ll = (pi, None, 0.0) if chain.start is None else chain.start
    for t, (lo, lf), _ in chain.entries[:k]:
        p = _step(p, t_prev, t, pi, rate)
        t_prev = t
        a = p * lo
        s = a + (1.0 - p) * lf
        ll += math.log(s)
        p = a / s
    return StallChain(chain.entries[k:], pi, rate, (p, t_prev, ll))


def chain_loglik(chain: StallChain, labels: list[bool], msgs: list[WindowMessage]) -> float:
    """log p(the stall's observations | the labels): a forward pass of the two-state chain,
    from its ``start`` (or its stationary occupancy)."""
    pi, rate = chain.prior, chain.rate_per_s
    p, t_prev, ll = (pi, None, 0.0) if chain.start is None else chain.start
    log, exp = math.log, math.exp
    for t, fixed, ref in chain.entries:  # _step inlined: this loop is the whole cost
        if t_prev is not None and rate > 0.0 and t > t_prev:
            p = pi + (p - pi) * exp(-rate * (t - t_prev))
        t_prev = t
        if fixed is None:
            k, i = ref
            m = msgs[k]
            lo, lf = m.good[i]
            if not labels[k]:  # a report of some other stall: the same for both states
                q = m.priors[i]
                ll += log(q * lo + (1.0 - q) * lf)
                continue
        else:
            lo, lf = fixed
        a = p * lo
        s = a + (1.0 - p) * lf
        ll += log(s)
        p = a / s
    return ll


def _agree(a: WindowMessage, b: WindowMessage) -> bool:
    mine = dict(zip(a.stalls, a.judged, strict=True))
    common = [(mine[s], z) for s, z in zip(b.stalls, b.judged, strict=True) if s in mine]
    if not common:
        return True  # they say nothing about each other
    differ = sum(x != y for x, y in common)
    return differ <= AGREE_MAX_DIFFERENT * len(common)


def _label_prior(m: WindowMessage, good: bool) -> float:
    return math.log(1.0 - m.misaligned) if good else math.log(m.misaligned)


def window_weights(
    msgs: list[WindowMessage],
    chains: dict[str, StallChain],
    previous: list[bool] | None = None,
) -> tuple[list[bool], list[list[float]]]:
    """The window's labels (True: well registered) and each judgement's weight (see the
    module docstring). ``chains`` holds every stall the messages report; ``previous``:
    the labels the window's messages had (a starting candidate)."""
    n = len(msgs)
    if n == 0:
        return [], []
    if all(m.misaligned <= 0.0 for m in msgs):
        return [True] * n, [[1.0] * len(m.stalls) for m in msgs]
    stalls_of = [sorted(set(m.stalls)) for m in msgs]
    chains = {sid: folded(c) for sid, c in chains.items()}

    def total(labels: list[bool]) -> float:
        return math.fsum(
            [_label_prior(m, g) for m, g in zip(msgs, labels, strict=True)]
            + [chain_loglik(c, labels, msgs) for c in chains.values()]
        )

    cands = [[True] * n]
    if previous is not None and len(previous) == n:
        cands.append(list(previous))
    for k in range(n):
        cands.append([j == k or _agree(msgs[k], msgs[j]) for j in range(n)])
    uniq = {tuple(c) for c in cands}
    # Labels with a zero prior share cannot be bad.
    fixed_good = [m.misaligned <= 0.0 for m in msgs]
    allowed = [c for c in uniq if not any(f and not g for f, g in zip(fixed_good, c, strict=True))]
    # the likeliest; among equals, the one with the fewest bad labels, then a fixed order
    best = min(allowed, key=lambda c: (-total(list(c)), sum(not g for g in c), c))
    labels = list(best)
    ll = {sid: chain_loglik(c, labels, msgs) for sid, c in chains.items()}

    def flip_gain(k: int) -> tuple[float, dict[str, float]]:
        trial = labels.copy()
        trial[k] = not trial[k]
        new = {sid: chain_loglik(chains[sid], trial, msgs) for sid in stalls_of[k]}
        gain = (
            _label_prior(msgs[k], trial[k])
            - _label_prior(msgs[k], labels[k])
            + math.fsum(new[s] - ll[s] for s in stalls_of[k])
        )
        return gain, new

    for _ in range(MAX_FLIP_SWEEPS):
        improved = False
        for k in range(n):
            if fixed_good[k]:
                continue
            gain, new = flip_gain(k)
            if gain > 1e-9:
                labels[k] = not labels[k]
                ll.update(new)
                improved = True
        if not improved:
            break

    weights = []
    for k, m in enumerate(msgs):
        if m.misaligned <= 0.0:
            weights.append([1.0] * len(m.stalls))
            continue
        _, flipped = flip_gain(k)  # the chains with this message's label the other way
        sign = 1.0 if labels[k] else -1.0  # ll holds the chains under the labels as they are
        delta = {sid: sign * (ll[sid] - flipped[sid]) for sid in stalls_of[k]}
        x_all = math.log((1.0 - m.misaligned) / m.misaligned) + math.fsum(delta.values())
        out = []
        for sid in m.stalls:
            x = x_all - delta[sid]
            out.append(1.0 / (1.0 + math.exp(-x)) if x > -700 else 0.0)
        weights.append(out)
    return labels, weights
