"""``gammaln`` and ``logsumexp`` computed as scipy.special computes them, the same floats,
without importing scipy.special (its __init__ and array-API layer were ~0.3 s of a
replay's start-up, issue 14, for these two functions).

gammaln is Cephes' ``lgam`` (what scipy.special.gammaln runs for a real argument):
recurrence to [2, 3) and a rational function there below 13, Stirling's series above,
each operation in the same order; its logarithms are the C library's (``math.log``),
as scipy's are, since numpy's vectorized ``np.log`` differs from it in the last bit for
about one argument in a thousand. logsumexp is scipy 1.17's for a real 1-D array: the
maximum taken out and its ties counted apart from the sum. tests/test_logmath.py holds
both to scipy's on many arguments.
"""

from __future__ import annotations

import math

import numpy as np

# Cephes lgam's coefficients: Stirling's series (A), the rational function on [2, 3) (B / C,
# C's leading 1 implied).
_A = (
    8.11614167470508450300e-4,
    -5.95061904284301438324e-4,
    7.93650340457716943945e-4,
    -2.77777777730099687205e-3,
    8.33333333333331927722e-2,
)
_B = (
    -1.37825152569120859100e3,
    -3.88016315134637840924e4,
    -3.31612992738871184744e5,
    -1.16237097492762307383e6,
    -1.72173700820839662146e6,
    -8.53555664245765465627e5,
)
_C = (
    -3.51815701436523470549e2,
    -1.70642106651881159223e4,
    -2.20528590553854454839e5,
    -1.13933444367982507207e6,
    -2.53252307177582951285e6,
    -2.01889141433532773231e6,
)
_LS2PI = 0.91893853320467274178  # log(sqrt(2 pi))
_MAXLGM = 2.556348e305  # beyond it lgam overflows to inf
_RECURRENCE_BELOW = 13.0  # Cephes: recurrence below, Stirling's series from here
_SHORT_SERIES_FROM = 1000.0  # Cephes: a three-term series from here
_NO_SERIES_ABOVE = 1.0e8  # Cephes: the series' correction is below an ulp above this


def _log(a: np.ndarray) -> np.ndarray:
    """The C library's log of each (positive, finite) element, as Cephes takes it."""
    return np.fromiter(map(math.log, a.tolist()), dtype=np.float64, count=a.size)


def _polevl(x: np.ndarray, coef: tuple[float, ...]) -> np.ndarray:
    ans = np.full_like(x, coef[0])
    for c in coef[1:]:
        ans = ans * x + c
    return ans


def _p1evl(x: np.ndarray, coef: tuple[float, ...]) -> np.ndarray:
    ans = x + coef[0]
    for c in coef[1:]:
        ans = ans * x + c
    return ans


def _lgam_recurrence(x: np.ndarray) -> np.ndarray:
    """lgam for -34 <= x < 13: Gamma shifted into [2, 3) by its recurrence."""
    z = np.ones_like(x)
    p = np.zeros_like(x)
    u = x.copy()
    down = u >= 3.0
    while down.any():
        p[down] -= 1.0
        u[down] = x[down] + p[down]
        z[down] *= u[down]
        down = u >= 3.0
    pole = np.zeros(x.shape, dtype=bool)
    up = u < 2.0
    while up.any():
        pole |= up & (u == 0.0)
        up &= ~pole
        z[up] /= u[up]
        p[up] += 1.0
        u[up] = x[up] + p[up]
        up = (u < 2.0) & ~pole
    out = np.full_like(x, np.inf)  # a pole (x an integer <= 0)
    z = np.abs(z)
    exact = ~pole & (u == 2.0)
    out[exact] = _log(z[exact])
    rest = ~pole & ~exact
    xr = x[rest] + (p[rest] - 2.0)
    out[rest] = _log(z[rest]) + xr * _polevl(xr, _B) / _p1evl(xr, _C)
    return out


def _lgam_stirling(x: np.ndarray) -> np.ndarray:
    """lgam for 13 <= x (finite)."""
    out = np.full_like(x, np.inf)
    fin = x <= _MAXLGM
    xf = x[fin]
    q = (xf - 0.5) * _log(xf) - xf + _LS2PI
    with np.errstate(over="ignore", under="ignore"):  # x * x beyond a float: p is 0 there
        p = 1.0 / (xf * xf)
    mid = xf < _SHORT_SERIES_FROM
    res = q.copy()
    res[mid] = q[mid] + _polevl(p[mid], _A) / xf[mid]
    far = (xf >= _SHORT_SERIES_FROM) & (xf <= _NO_SERIES_ABOVE)
    pf = p[far]
    corr = (
        (7.9365079365079365079365e-4 * pf - 2.7777777777777777777778e-3) * pf
        + 0.0833333333333333333333
    ) / xf[far]
    res[far] = q[far] + corr
    out[fin] = res
    return out


def gammaln(x) -> np.ndarray:
    """log|Gamma(x)| elementwise, as ``scipy.special.gammaln`` (inf at the poles, x itself
    where x is not finite). Below -34, where Cephes reflects, Python's ``math.lgamma``."""
    x = np.asarray(x, dtype=np.float64)
    flat = x.ravel()
    out = flat.copy()  # not finite: x itself
    fin = np.isfinite(flat)
    rec = fin & (flat < _RECURRENCE_BELOW) & (flat >= -34.0)
    out[rec] = _lgam_recurrence(flat[rec])
    big = fin & (flat >= _RECURRENCE_BELOW)
    out[big] = _lgam_stirling(flat[big])
    for i in np.flatnonzero(fin & (flat < -34.0)):  # pragma: no cover - not a count's
        v = float(flat[i])
        out[i] = math.inf if v == math.floor(v) else math.lgamma(v)
    return out.reshape(x.shape)


def logsumexp(a) -> float:
    """log(sum(exp(a))) over all of ``a`` (real), as ``scipy.special.logsumexp(a)``: the
    largest element (each of its ties) taken out of the sum, which is then log1p'd."""
    a = np.asarray(a, dtype=np.float64).ravel()
    if a.size == 0:
        return -math.inf
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        out_inf = np.log(np.sum(np.exp(a), keepdims=True))  # where the shifted sum fails
        a_max = np.max(a, keepdims=True)
        top = a == a_max
        m = np.sum(top.astype(np.float64), keepdims=True)
        s = np.sum(np.exp(np.where(top, -np.inf, a) - a_max), keepdims=True)
        s = np.where(s == 0, s, s / m)
        out = np.log1p(s) + np.log(m) + a_max
    return float(out[0] if np.isfinite(out[0]) else out_inf[0])
