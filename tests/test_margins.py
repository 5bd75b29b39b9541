"""agent.car.detect.margins: the free length between two clusters of a row, by linear SVM."""

from __future__ import annotations

import numpy as np
import pytest

from agent.car.detect.margins import free_spaces, svm_gap


def face(rng, x_lo, x_hi, n, depth=0.5, noise=0.05):
    """Returns from a car's face spanning [x_lo, x_hi] along the row, a little depth."""
    return np.column_stack(
        [rng.uniform(x_lo, x_hi, n), 3.0 + rng.exponential(depth / 3, n)]
    ) + rng.normal(0, noise, (n, 2))


def turn(xy, angle_rad, origin=(300_000.0, 4_700_000.0)):
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return xy @ np.array([[c, s], [-s, c]]) + np.asarray(origin)


@pytest.mark.parametrize("gap, angle_deg", [(0.8, 0.0), (3.4, 30.0), (6.0, -75.0), (8.5, 140.0)])
@pytest.mark.parametrize("nu", [0.0, 0.02])
def test_known_gap_along_a_turned_row(gap, angle_deg, nu):
    rng = np.random.default_rng(int(gap * 10) + int(angle_deg) + 100)
    a = face(rng, -1.8, 0.0, 300)
    b = face(rng, gap, gap + 1.8, 300)
    ang = np.radians(angle_deg)
    u = np.array([np.cos(ang), np.sin(ang)])
    g = svm_gap(turn(a, ang), turn(b, ang), u, c=1.0, nu=nu)
    assert g.method == "svm"
    # the margins sit on the two faces: the gap is the face-to-face distance (noise and
    # the soft margin blur it by a few centimetres)
    assert abs(g.length_m - gap) < 0.15
    start = turn(np.array([[0.0, 3.0]]), ang)[0]
    end = turn(np.array([[gap, 3.0]]), ang)[0]
    assert np.hypot(*(g.start_xy - start)) < 0.3
    assert np.hypot(*(g.end_xy - end)) < 0.3
    assert abs(np.hypot(*(g.end_xy - g.start_xy)) - g.length_m) < 1e-6


def test_stray_points_do_not_close_the_gap():
    rng = np.random.default_rng(3)
    a = face(rng, -1.8, 0.0, 300)
    b = face(rng, 3.4, 5.2, 300)
    # two clutter returns in the free stall, labelled into the clusters by cluster_all
    a = np.concatenate([a, [[1.2, 3.2]]])
    b = np.concatenate([b, [[2.0, 3.4]]])
    u = np.array([1.0, 0.0])
    soft = svm_gap(a, b, u, nu=0.02)
    assert soft.length_m > 3.0  # the free stall stays free
    hard = svm_gap(a, b, u, c=1e4, nu=0.0)
    assert hard.length_m < 1.0  # a hard margin would squeeze it to the strays


def test_clusters_that_overlap_along_the_row_fall_back():
    rng = np.random.default_rng(4)
    a = face(rng, 0.0, 3.0, 200)
    b = face(rng, 2.0, 5.0, 200) + [0.0, 2.5]  # deeper and overlapping: not side by side
    g = svm_gap(a, b, np.array([1.0, 0.0]), nu=0.02)
    assert g.method == "extent"
    assert g.length_m == 0.0


def test_free_spaces():
    # perpendicular stalls 2.6 m, cars 1.8 m: neighbours 0.8 m apart, one empty stall 3.4
    assert free_spaces(0.8, 2.6) == 0
    assert free_spaces(3.4, 2.6) == 1
    assert free_spaces(6.0, 2.6) == 2
    # parallel stalls 6.5 m, cars 4.5 m
    assert free_spaces(2.0, 6.5) == 0
    assert free_spaces(8.5, 6.5) == 1
    assert free_spaces(15.0, 6.5) == 2
    assert free_spaces(-1.0, 2.6) == 0
    assert free_spaces(5.2, 2.6) == 2  # exactly two pitches


# -- the fast fit: the estimator's answer without its input validation ----------------------


def _random_problem(seed: int):
    rng = np.random.default_rng(seed)
    na, nb = rng.integers(5, 300, 2)
    gap = rng.uniform(-0.5, 2.0)  # overlapping clusters too: soft margins with bound SVs
    X = np.concatenate(
        [
            rng.normal([-1.0 - gap / 2, 0], rng.uniform(0.1, 0.8), (na, 2)),
            rng.normal([1.0 + gap / 2, 0], rng.uniform(0.1, 0.8), (nb, 2)),
        ]
    )
    if rng.random() < 0.3:
        X = np.round(X, 2)  # ties, as a quantized radar gives
    return X, np.concatenate([-np.ones(na), np.ones(nb)]), na, nb


# The fast path calls a private entry point of scikit-learn without the estimator: these
# many random problems (both SVM types, separable or not) are what holds it to fit().
@pytest.mark.parametrize("seed", range(40))
@pytest.mark.parametrize("nu", [0.0, 0.02, 0.3])
def test_fast_fit_is_the_estimators_fit(seed, nu):
    from agent.car.detect import margins

    X, y, na, nb = _random_problem(seed)
    nu_ok = min(nu, 0.95 * 2 * min(na, nb) / (na + nb)) if nu > 0 else 0.0
    c = 0.0 if nu > 0 else float(np.random.default_rng(seed).choice([0.1, 1.0, 10.0]))
    w, b = margins._libsvm_fit(X, y, c, nu_ok)
    w_ref, b_ref = margins._estimator_fit(X, y, c, nu_ok)
    assert np.array_equal(w, w_ref) and b == b_ref


def test_fast_fit_hands_libsvm_the_estimators_parameters():
    from sklearn.svm import SVC, NuSVC

    from agent.car.detect import margins

    for svm, kind in ((SVC(kernel="linear", C=2.0), 0), (NuSVC(kernel="linear", nu=0.1), 1)):
        assert ["c_svc", "nu_svc"][kind] == svm._impl
        assert (margins._SVC_TYPE, margins._NU_SVC_TYPE)[kind] == kind
        assert svm.tol == margins._TOL and svm.cache_size == margins._CACHE_MB
        assert svm.degree == margins._DEGREE and svm.coef0 == margins._COEF0
        assert svm.epsilon == margins._EPSILON and svm.max_iter == margins._MAX_ITER
        assert svm.shrinking == margins._SHRINKING
    assert NuSVC(kernel="linear").C == 0.0 and SVC(kernel="linear").nu == 0.0  # what we pass


def test_no_binding_falls_back_to_the_estimator(monkeypatch):
    from agent.car.detect import margins

    rng = np.random.default_rng(7)
    a, b = face(rng, -3.0, -0.5, 80), face(rng, 0.5, 3.0, 80)
    u = np.array([1.0, 0.0])
    fast = svm_gap(a, b, u, nu=0.02)
    monkeypatch.setattr(margins, "_binding", lambda: None)
    plain = svm_gap(a, b, u, nu=0.02)
    assert fast.method == plain.method == "svm"
    assert np.array_equal(plain.start_xy, fast.start_xy) and plain.length_m == fast.length_m


def test_percentile_of_sorted_is_numpys():
    from agent.car.detect.grouped import percentile_sorted

    rng = np.random.default_rng(11)
    for n in [1, 2, 3, 7, 50, 299, 300, 1000]:
        for _ in range(20):
            v = np.sort(rng.normal(0, rng.choice([1e-3, 1.0, 1e3]), n))
            if rng.random() < 0.3:
                v = np.sort(np.round(v, 1))  # ties
            for q in (0, 2, 10, 50, 90, 98, 100):
                assert percentile_sorted(v, q) == float(np.percentile(v, q))


def test_the_estimators_own_fit_when_asked():
    """fast_fit=False (the baseline's) goes through SVC.fit, input validation and all: the
    same margins, and no use of the fast path."""
    from unittest import mock

    from agent.car.detect import margins

    rng = np.random.default_rng(3)
    a = np.column_stack([rng.uniform(0, 2, 80), rng.normal(0, 0.2, 80)])
    b = np.column_stack([rng.uniform(4, 6, 80), rng.normal(0, 0.2, 80)])
    fast = margins.svm_gap(a, b, np.array([1.0, 0.0]), 1.0, 300, 0.0)
    with mock.patch.object(margins, "_libsvm_fit", side_effect=AssertionError("fast path")):
        plain = margins.svm_gap(a, b, np.array([1.0, 0.0]), 1.0, 300, 0.0, fast_fit=False)
    assert plain.method == fast.method == "svm"
    assert plain.length_m == pytest.approx(fast.length_m, abs=1e-9)


def test_the_fit_loads_libsvm_without_scikit_learn():
    # scikit-learn's __init__ (its estimators, scipy.stats, joblib...) was most of a
    # replay's start-up (issue 14): the fit loads only its libsvm binding, at the first fit
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "import agent.car.replay, agent.car.detect.occupancy\n"
        "from agent.car.detect import margins\n"
        "print('sklearn.svm._libsvm' in sys.modules)\n"
        "rng = np.random.default_rng(1)\n"
        "a, b = rng.normal([-2, 0], 0.3, (40, 2)), rng.normal([2, 0], 0.3, (40, 2))\n"
        "g = margins.svm_gap(a, b, np.array([1.0, 0.0]))\n"
        "print(g.method, 'sklearn.svm._libsvm' in sys.modules, 'sklearn' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "svm", "True", "False"]
