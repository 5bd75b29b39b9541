"""agent.car.detect.logmath: scipy.special's gammaln and logsumexp, the same floats."""

import math

import numpy as np
from scipy.special import gammaln as scipy_gammaln
from scipy.special import logsumexp as scipy_logsumexp

from agent.car.detect.logmath import gammaln, logsumexp


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(
        np.array_equal(a, b)
        or np.array_equal(np.isnan(a), np.isnan(b))
        and np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)])
    )


def test_gammaln_is_scipys_in_each_branch():
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [
            rng.uniform(0.0, 3.0, 20000),  # recurrence upwards
            rng.uniform(3.0, 13.0, 20000),  # recurrence downwards
            rng.uniform(13.0, 1000.0, 20000),  # Stirling's series
            rng.uniform(1000.0, 1e9, 5000),  # the short series, and none
            rng.uniform(-34.0, 0.0, 5000),  # negative, between the poles
            np.arange(-33.0, 60.0),  # integers: the poles and log(n - 1)!
            np.arange(0, 300) / 3.0 + 0.5,  # weighted counts + a shape, as judgement's
            [np.inf, -np.inf, np.nan, 1e300, 3e305, 2.0, 3.0, 13.0, 1e-300],
        ]
    )
    assert _same(gammaln(x), scipy_gammaln(x))
    assert gammaln(x.reshape(-1, 2)).shape == (x.size // 2, 2)


def test_logsumexp_is_scipys():
    rng = np.random.default_rng(1)
    for _ in range(3000):
        n = int(rng.integers(1, 60))
        a = rng.normal(0, rng.choice([1.0, 50.0, 1000.0]), n)
        if rng.random() < 0.3:
            a = np.round(a)  # tied maxima
        if rng.random() < 0.2:
            a[rng.random(n) < 0.3] = -np.inf
        if rng.random() < 0.03:
            a[:] = -np.inf
        if rng.random() < 0.02:
            a[0] = np.inf
        want = float(scipy_logsumexp(a))
        got = logsumexp(a)
        assert got == want or (math.isnan(got) and math.isnan(want))
    assert logsumexp([]) == -math.inf
    assert logsumexp([1.0, 2.0]) == float(scipy_logsumexp([1.0, 2.0]))
