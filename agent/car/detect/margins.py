"""Step d: the free space between two adjacent clusters of a row, by a linear soft-margin
SVM (the seed paper's second step).

Mean-shift alone merges two cars parked close together (their faces are ~0.8 m apart in
2.6 m perpendicular stalls, well inside a 2 m bandwidth) or splits one, so the number of
clusters says little about the number of cars. What it does give is points labelled into
groups in order along the row; between two neighbouring groups, the maximum-margin
separating line is placed at the middle of the free space, and its two margin lines
(``w.x + b = -1`` and ``+1``) run through the nearest points of either side. Where they
cross the row line they bound the free stretch of kerb: its length along the row
direction u is ``2 / |w.u|`` (the margin width ``2/|w|`` measured along the row rather than
along the separator's normal). A soft margin lets a few stray points (a mirror, a
multipath return, a clutter point that mean-shift's cluster_all labelled into a cluster)
sit inside the margin instead of collapsing it; libsvm scales the nu-SVM's solution so
that its margins are also at +-1.

The fit uses only the points of each cluster nearest its neighbour (the margin's support
lies there) to keep it fast on clusters of thousands of points.

Speed: on these problems (at most 2 x 150 points in 2-D) libsvm's solve takes ~0.1 ms, and
scikit-learn's ``fit`` spends ~1.5 ms around it validating its input (check_array,
type_of_target, parameter checks); importing scikit-learn takes over a second. So the fit
hands the already clean arrays to the very call ``fit`` makes (``sklearn.svm._libsvm.fit``,
loaded by agent.model.native without scikit-learn's __init__), with the parameters the
estimator passes and y encoded as ``fit`` encodes it, and builds ``coef_`` and
``intercept_`` as ``fit`` does: the same solver on the same input, so the same floats. That
entry point is private; tests/test_margins.py holds it to the estimator's own ``fit`` (the
answers, and the parameters below against the estimator's) on many random problems. Where
the binding cannot be loaded, or a problem is not clean two-class input, the estimator's
``fit`` is used.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from agent.car.detect.grouped import percentile_sorted
from agent.model import native

# What SVC(kernel="linear", C=c) and NuSVC(kernel="linear", nu=nu) hand libsvm (scikit-learn
# 1.9's defaults; the tests compare them with the estimators' own).
_SVC_TYPE, _NU_SVC_TYPE = 0, 1  # LIBSVM_IMPL: c_svc, nu_svc
_TOL = 1e-3
_CACHE_MB = 200.0
_DEGREE = 3
_COEF0 = 0.0
_EPSILON = 0.0
_MAX_ITER = -1
_SHRINKING = True


@functools.cache
def _binding() -> ModuleType | None:
    """scikit-learn's libsvm binding, loaded at the first fit (or by preload)."""
    return native.libsvm()


def preload() -> None:
    """Loads the libsvm binding now rather than at the first fit: for what times segments
    (the bench's children, before their clocks; a live agent's worker before its first
    close)."""
    _binding()


@dataclass(frozen=True)
class MarginGap:
    start_xy: np.ndarray  # (2,) where the first cluster's margin line crosses the row line
    end_xy: np.ndarray  # (2,) where the second's does
    length_m: float  # free length along the row, >= 0
    method: str  # "svm", or "extent" where the SVM could not separate along the row


def svm_gap(
    a_xy: np.ndarray,
    b_xy: np.ndarray,
    u: np.ndarray,
    c: float = 1.0,
    max_points: int = 150,
    nu: float = 0.0,
    fast_fit: bool = True,
) -> MarginGap:
    """The free stretch between cluster A and cluster B, B after A along the row
    direction ``u`` (unit, (2,)). Points are (n, 2) world coordinates. ``nu`` > 0 fits the
    nu-SVM (at most that fraction of points inside the margin), else C-SVC with ``c``.
    ``fast_fit`` False: the estimator's own fit, input validation and all."""
    u = np.asarray(u, float)
    u = u / np.hypot(u[0], u[1])
    nrm = np.array([-u[1], u[0]])
    origin = np.concatenate([a_xy, b_xy]).mean(axis=0)

    def local(p: np.ndarray) -> np.ndarray:
        d = p - origin
        return np.column_stack([d @ u, d @ nrm])

    za, zb = local(a_xy), local(b_xy)
    # the points of each cluster that face the other one
    za = za[np.argsort(-za[:, 0])[:max_points]]
    zb = zb[np.argsort(zb[:, 0])[:max_points]]
    # the row line: the two clusters' mean offset from the path's direction
    y_row = float(np.concatenate([za, zb])[:, 1].mean())

    def to_world(x: float) -> np.ndarray:
        return origin + x * u + y_row * nrm

    # za's x descending, zb's ascending (just sorted): their percentiles without a sort
    xa_up, xb_up = za[::-1, 0], zb[:, 0]
    extent_lo = percentile_sorted(xa_up, 98)
    extent_hi = percentile_sorted(xb_up, 2)
    fallback = MarginGap(
        to_world(extent_lo),
        to_world(max(extent_hi, extent_lo)),
        max(extent_hi - extent_lo, 0.0),
        "extent",
    )
    X = np.concatenate([za, zb])
    y = np.concatenate([-np.ones(len(za)), np.ones(len(zb))])
    if len(za) == 0 or len(zb) == 0:
        return fallback
    if nu > 0:
        # nu must leave both classes feasible: nu <= 2 min(n-, n+) / n
        nu_ok = min(nu, 0.95 * 2 * min(len(za), len(zb)) / len(X))
        w, b = _fit_linear(X, y, 0.0, nu_ok, fast_fit)
    else:
        w, b = _fit_linear(X, y, c, 0.0, fast_fit)
    wu = float(w[0])
    # A separator that does not cut across the row (its normal more than 60 degrees off
    # the row) says nothing about the free length along it.
    if wu <= 0 or wu < 0.5 * float(np.hypot(w[0], w[1])):
        return fallback
    x_a = (-1.0 - b - w[1] * y_row) / wu
    x_b = (1.0 - b - w[1] * y_row) / wu
    # With the clusters interleaved along the row the margins can lie beyond either
    # cluster's body; then the observed face-to-face extent is the better measure.
    if x_a < percentile_sorted(xa_up, 50) or x_b > percentile_sorted(xb_up, 50):
        return fallback
    return MarginGap(to_world(x_a), to_world(x_b), 2.0 / wu, "svm")


def _libsvm_fit(X: np.ndarray, y: np.ndarray, c: float, nu: float) -> tuple[np.ndarray, float]:
    """What ``svm.fit(X, y)`` computes for a two-class linear SVC (``nu`` 0, ``C=c``) or
    NuSVC (``nu`` > 0), without its input validation: (coef_[0], intercept_[0]).
    X: float64 (n, 2), y: -1/+1. A ValueError where fit() would raise its own error or
    libsvm does not converge."""
    _libsvm = _binding()
    if _libsvm is None:
        raise ValueError("no libsvm binding")
    X = np.ascontiguousarray(X, dtype=np.float64)
    if not np.isfinite(X).all() or np.unique(y).size != 2:
        raise ValueError("not a clean two-class problem")  # fit() raises its own error
    # fit: y -> indices into np.unique(y) (classes -1, +1 -> 0, 1), float64
    y_enc = (y > 0).astype(np.float64)  # what np.unique's inverse gives for {-1, +1}
    _libsvm.set_verbosity_wrap(0)  # as fit does (verbose=False): libsvm prints otherwise
    x_var = X.var()  # fit's gamma="scale" (unused by a linear kernel; passed all the same)
    gamma = 1.0 / (X.shape[1] * x_var) if x_var != 0 else 1.0
    support, sv, _, dual, intercept, _, _, status, _ = _libsvm.fit(
        X,
        y_enc,
        svm_type=_NU_SVC_TYPE if nu > 0 else _SVC_TYPE,
        sample_weight=np.empty(0),
        class_weight=np.ones(2),  # compute_class_weight(None, ...)
        kernel="linear",
        C=float(c),
        nu=float(nu),
        probability=False,
        degree=_DEGREE,
        shrinking=_SHRINKING,
        tol=_TOL,
        cache_size=_CACHE_MB,
        coef0=_COEF0,
        gamma=gamma,
        epsilon=_EPSILON,
        max_iter=_MAX_ITER,
        random_seed=0,  # used by libsvm only for probability estimates
    )
    if status != 0 or not (np.isfinite(dual).all() and np.isfinite(intercept).all()):
        raise ValueError("libsvm did not converge")  # the caller takes fit()'s path
    # fit negates libsvm's dual coefficients and intercept for two classes; coef_ is then
    # dual_coef_ @ support_vectors_
    return ((-dual) @ sv)[0], -float(intercept[0])


def _estimator_fit(X: np.ndarray, y: np.ndarray, c: float, nu: float) -> tuple[np.ndarray, float]:
    """(coef_[0], intercept_[0]) of scikit-learn's own estimator fitted to (X, y)."""
    # imported here: scikit-learn takes over a second and only this path needs it
    from sklearn.svm import SVC, NuSVC

    svm = NuSVC(kernel="linear", nu=nu) if nu > 0 else SVC(kernel="linear", C=c)
    svm.fit(X, y)
    return svm.coef_[0], float(svm.intercept_[0])


def _fit_linear(
    X: np.ndarray, y: np.ndarray, c: float, nu: float, fast: bool = True
) -> tuple[np.ndarray, float]:
    """(w, b) of the linear SVM fitted to (X, y) (NuSVC where ``nu`` > 0, else SVC with C
    ``c``): ``fit``'s answer, fast unless ``fast`` is False."""
    if fast:
        try:
            return _libsvm_fit(X, y, c, nu)
        except (TypeError, ValueError, AttributeError):
            pass  # this problem goes the estimator's way (which raises as it would)
    return _estimator_fit(X, y, c, nu)


def free_spaces(length_m: float, pitch_m: float) -> int:
    """How many stalls fit in a free length: a car needs a whole stall pitch (its width
    plus door room perpendicular, its length plus manoeuvring room parallel)."""
    if pitch_m <= 0:
        return 0
    return int(np.floor(max(length_m, 0.0) / pitch_m + 1e-9))
