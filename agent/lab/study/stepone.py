"""Step one compared as in the seed paper (its Fig. 3 and model selection).

Four clustering models on the same points, each returning the number of clusters and a
label per point:

- ``msc``: flat-kernel mean-shift with the row kind's bandwidth (the paper's choice);
- ``gmm``: a Gaussian mixture (full covariances), the number of components chosen by AIC;
- ``gmm_along``: the same mixture on the along-row coordinate only, the perpendicular
  direction collapsed (the paper's fix for the mixture's sensitivity to outliers across
  the row);
- ``kmeans``: K-means with the number of clusters chosen by the Bayesian information
  criterion of Pelleg and Moore (X-means: identical spherical Gaussians), the K-means
  analogue of the mixture's AIC;

and, beside them, this project's own step one (``ours``): mean-shift, each cluster split
where a stretch of the row has no return at all, clusters too small for a car dropped
(agent.car.detect.clustering.cluster_side).

The points are the ones the detector clusters (its filters and persistence test, per
side of the path), in the path frame (s along the row, l across it), moved into the true
frame: by the simulator's known GPS error where the trip is simulated, else by the
detector's own registration against the map. The criterion is the paper's: the right
number of clusters and the centroid positions against the known parked cars. Clusters
and cars are paired one to one along the row (Hungarian assignment on |ds|); a pair
counts when its centres are within half a stall pitch.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from agent.car.detect import clustering
from agent.car.detect.filters import point_filters, row_filter
from agent.car.detect.meanshift import mean_shift
from agent.car.detect.pathframe import PathFrame

METHODS = ("msc", "gmm", "gmm_along", "kmeans", "ours")
METHOD_LABEL = {
    "msc": "Mean-shift, flat kernel",
    "gmm": "GMM, AIC",
    "gmm_along": "GMM along the row only, AIC",
    "kmeans": "K-means, BIC",
    "ours": "Ours: mean-shift + void split + clutter drop",
}
PAPER_METHODS = METHODS[:4]
_MAX_COMPONENTS = 40
_SELECT_POINTS = 1000  # the model search runs on at most this many points (subsampled)


# ------------------------------------------------------------------ the models (pure)


def cap_components(n_stalls: int) -> int:
    """The largest number of clusters a criterion may choose: a car in every stall the row
    observed, and two more for the poles and signs at its ends. AIC and BIC on these
    points keep falling with every added component (thousands of returns of the same few
    faces are far from independent draws of a mixture), so the cap is where they stop;
    the report says how often they ran into it."""
    return int(np.clip(n_stalls + 2, 1, _MAX_COMPONENTS))


def _subsample(z: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    if z.shape[0] <= n:
        return z
    idx = np.random.default_rng(seed).choice(z.shape[0], n, replace=False)
    return z[np.sort(idx)]


def _centres(z: np.ndarray, labels: np.ndarray) -> np.ndarray:
    ks = np.unique(labels[labels >= 0])
    return np.array([z[labels == k].mean(axis=0) for k in ks]).reshape(-1, z.shape[1])


def _relabel(labels: np.ndarray) -> np.ndarray:
    """Labels 0..k-1 in the order of first appearance, -1 kept."""
    out = np.full(labels.shape, -1)
    ks = np.unique(labels[labels >= 0])
    for i, k in enumerate(ks):
        out[labels == k] = i
    return out


def cluster_msc(z: np.ndarray, bandwidth_m: float) -> np.ndarray:
    if z.shape[0] == 0:
        return np.empty(0, int)
    labels, _ = mean_shift(z - z.mean(axis=0), bandwidth_m)
    return _relabel(np.asarray(labels))


def cluster_gmm_aic(z: np.ndarray, k_max: int, seed: int = 0) -> tuple[np.ndarray, dict]:
    """Gaussian mixture with k = 1..k_max components; the k of least AIC."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    if z.shape[0] < 2:
        return np.zeros(z.shape[0], int), {"k": int(z.shape[0] > 0), "aic": []}
    fit_on = _subsample(z, _SELECT_POINTS, seed)
    k_max = max(1, min(k_max, fit_on.shape[0] // 3))
    best, best_aic, aics = None, np.inf, []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for k in range(1, k_max + 1):
            g = GaussianMixture(
                n_components=k, covariance_type="full", reg_covar=1e-4, random_state=seed
            ).fit(fit_on)
            a = float(g.aic(fit_on))
            aics.append(a)
            if a < best_aic:
                best, best_aic = g, a
    labels = best.predict(z)
    return _relabel(labels), {"k": int(best.n_components), "aic": aics}


def kmeans_bic(z: np.ndarray, labels: np.ndarray, centres: np.ndarray) -> float:
    """Pelleg and Moore's BIC of a K-means partition (larger is better): the points as
    identical spherical Gaussians around the centres, with the pooled variance."""
    r, d = z.shape
    k = centres.shape[0]
    if r <= k:
        return -np.inf
    sse = float(((z - centres[labels]) ** 2).sum())
    var = max(sse / (d * (r - k)), 1e-12)
    counts = np.bincount(labels, minlength=k).astype(float)
    counts = counts[counts > 0]
    loglik = float(
        np.sum(counts * np.log(counts))
        - r * np.log(r)
        - 0.5 * r * d * np.log(2 * np.pi * var)
        - 0.5 * d * (r - k)
    )
    n_params = (k - 1) + d * k + 1
    return loglik - 0.5 * n_params * np.log(r)


def cluster_kmeans_bic(z: np.ndarray, k_max: int, seed: int = 0) -> tuple[np.ndarray, dict]:
    from sklearn.cluster import KMeans

    if z.shape[0] < 2:
        return np.zeros(z.shape[0], int), {"k": int(z.shape[0] > 0), "bic": []}
    fit_on = _subsample(z, _SELECT_POINTS, seed)
    k_max = max(1, min(k_max, fit_on.shape[0] - 1))
    best, best_bic, bics = None, -np.inf, []
    for k in range(1, k_max + 1):
        km = KMeans(n_clusters=k, n_init=3, random_state=seed).fit(fit_on)
        b = kmeans_bic(fit_on, km.labels_, km.cluster_centers_)
        bics.append(b)
        if b > best_bic:
            best, best_bic = km, b
    return _relabel(best.predict(z)), {"k": int(best.n_clusters), "bic": bics}


# ------------------------------------------------------------------ the criterion (pure)


@dataclass
class Score:
    cars: int
    clusters: int
    matched: int
    along_err_m: list[float] = field(default_factory=list)  # |ds| of matched pairs

    @property
    def count_error(self) -> int:
        return self.clusters - self.cars

    @property
    def correct(self) -> bool:
        """The paper's criterion: the right number, and every car has its cluster."""
        return self.clusters == self.cars and self.matched == self.cars


def score_clusters(car_s: np.ndarray, cluster_s: np.ndarray, tol_m: float) -> Score:
    """Pairs clusters with cars one to one along the row (least total |ds|) and counts the
    pairs within ``tol_m``."""
    car_s = np.asarray(car_s, float).ravel()
    cluster_s = np.asarray(cluster_s, float).ravel()
    sc = Score(cars=car_s.size, clusters=cluster_s.size, matched=0)
    if car_s.size == 0 or cluster_s.size == 0:
        return sc
    cost = np.abs(car_s[:, None] - cluster_s[None, :])
    r, c = linear_sum_assignment(cost)
    d = cost[r, c]
    ok = d <= tol_m
    sc.matched = int(ok.sum())
    sc.along_err_m = [float(x) for x in d[ok]]
    return sc


@dataclass
class MethodSummary:
    method: str
    rows: int = 0  # segment sides (rows of cars) evaluated
    correct: int = 0
    cars: int = 0
    clusters: int = 0
    matched: int = 0
    abs_count_error: int = 0
    signed_count_error: int = 0
    along_err_m: list[float] = field(default_factory=list)
    seconds: float = 0.0

    def add(self, s: Score, seconds: float) -> None:
        self.rows += 1
        self.correct += s.correct
        self.cars += s.cars
        self.clusters += s.clusters
        self.matched += s.matched
        self.abs_count_error += abs(s.count_error)
        self.signed_count_error += s.count_error
        self.along_err_m.extend(s.along_err_m)
        self.seconds += seconds

    @property
    def recall(self) -> float | None:
        return self.matched / self.cars if self.cars else None

    @property
    def precision(self) -> float | None:
        return self.matched / self.clusters if self.clusters else None

    @property
    def correct_rate(self) -> float | None:
        return self.correct / self.rows if self.rows else None

    @property
    def mean_abs_count_error(self) -> float | None:
        return self.abs_count_error / self.rows if self.rows else None

    @property
    def mean_along_err_m(self) -> float | None:
        return float(np.mean(self.along_err_m)) if self.along_err_m else None


# ------------------------------------------------------------------ the data


@dataclass
class RowData:
    """One side of one segment: the points the detector would cluster, and the cars."""

    trip: str
    segment: int
    side: int  # +1 left, -1 right
    kind: str
    pitch_m: float
    bandwidth_m: float
    z: np.ndarray  # (n, 2) points (s, l) in the true frame
    car_s: np.ndarray  # (m,) cars' centres along the row
    car_poly: np.ndarray  # (m, 4, 2) footprints in (s, l)
    expected_per_car: float
    stalls: int  # stalls of this row the segment observed
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    scores: dict[str, Score] = field(default_factory=dict)
    selection: dict[str, dict] = field(default_factory=dict)


def rows_of_segment(trip, rec, params) -> list[RowData]:
    """The detector's input points of each side of a segment, in the true frame, and the
    cars of that side that the segment observed."""
    import dataclasses

    seg, res = rec.segment, rec.result
    pts, poses = seg.points, seg.poses
    if trip.stall_map is None or trip.cars is None or len(pts) == 0 or len(poses) < 2:
        return []
    frame = PathFrame.from_poses(poses)
    s, left = frame.project(pts.x_m, pts.y_m)
    side_pt = np.where(left >= 0, 1, -1)
    smap = trip.stall_map
    sc, lc = frame.project(smap.centers_m[:, 0], smap.centers_m[:, 1])
    observed = {j.id for j in res.stalls}
    obs_idx = np.array([i for i, sid in enumerate(smap.ids) if sid in observed], int)
    side_kind = {}
    for side in (1, -1):
        ks = [smap.kinds[i] for i in obs_idx if np.sign(lc[i]) == side]
        side_kind[side] = max(sorted(set(ks)), key=ks.count) if ks else params.default_kind
    filt = row_filter(
        point_filters(pts, left, poses, params.filters),
        pts,
        s,
        left,
        smap,
        side_kind,
        params.filters,
    )
    active = {int(i) for i in np.unique(pts.sensor)}
    veh = dataclasses.replace(
        trip.vehicle, sensors=tuple(x for x in trip.vehicle.sensors if x.id in active)
    )
    xy = np.column_stack([pts.x_m, pts.y_m])
    # Into the true frame.
    if trip.gps_error is not None:
        ex, ey = trip.gps_error(pts.t)
        s_t, l_t = frame.project(pts.x_m - ex, pts.y_m - ey)
    else:
        reg = res.diagnostics.get("registration", {})
        s_t = s - float(reg.get("shift_along_m", 0.0))
        l_t = left - float(reg.get("shift_left_m", 0.0))
    cars = trip.cars
    present = cars.present(seg.t_start, seg.t_end)
    car_obs = np.array([present[i] and sid in observed for i, sid in enumerate(cars.stall_ids)])
    car_s, car_l = frame.project(cars.center_xy[:, 0], cars.center_xy[:, 1])
    out = []
    for side in (1, -1):
        stalls_here = [i for i in obs_idx if np.sign(lc[i]) == side]
        if not stalls_here:
            continue
        kind = side_kind[side]
        pitch = float(
            np.median(
                [
                    smap.width_m[i] if kind == "perpendicular" else smap.length_m[i]
                    for i in stalls_here
                ]
            )
        )
        sel = np.flatnonzero(filt.keep & (side_pt == side))
        face = float(np.percentile(np.abs(left[sel]), 10)) if sel.size else 3.0
        face_len = params.clustering.face_fraction * params.margins.pitch(kind)
        expected = clustering.expected_points_per_car(
            pts, poses, veh, side, face_m=face_len, distance_m=face
        )
        ok = clustering.persistent(xy[sel], expected, face_len, params.clustering)
        sel = sel[ok]
        cs = np.flatnonzero(car_obs & (np.sign(car_l) == side))
        poly = np.zeros((cs.size, 4, 2))
        for j, i in enumerate(cs):
            ps, pl = frame.project(cars.corners_xy[i, :, 0], cars.corners_xy[i, :, 1])
            poly[j] = np.column_stack([ps, pl])
        out.append(
            RowData(
                trip=trip.name,
                segment=rec.index,
                side=side,
                kind=kind,
                pitch_m=pitch,
                bandwidth_m=params.clustering.bandwidth(kind),
                z=np.column_stack([s_t[sel], l_t[sel]]),
                car_s=car_s[cs],
                car_poly=poly,
                expected_per_car=float(expected),
                stalls=len(stalls_here),
            )
        )
    return out


def run_methods(row: RowData, params, methods: tuple[str, ...] = METHODS) -> dict[str, float]:
    """Clusters the row with every method and scores it; returns seconds per method."""
    from threadpoolctl import threadpool_limits

    # One thread: on a few thousand points OpenMP's threads only fight other processes.
    with threadpool_limits(limits=1):
        return _run_methods(row, params, methods)


def _run_methods(row: RowData, params, methods: tuple[str, ...]) -> dict[str, float]:
    z = row.z
    k_max = cap_components(row.stalls)
    tol = 0.5 * row.pitch_m
    secs = {}
    for m in methods:
        t0 = time.perf_counter()
        if m == "msc":
            lab = cluster_msc(z, row.bandwidth_m)
        elif m == "gmm":
            lab, row.selection[m] = cluster_gmm_aic(z, k_max)
        elif m == "gmm_along":
            lab, row.selection[m] = cluster_gmm_aic(z[:, :1], k_max)
        elif m == "kmeans":
            lab, row.selection[m] = cluster_kmeans_bic(z, k_max)
        elif m == "ours":
            if z.shape[0]:
                cp = params.clustering
                face_len = cp.face_fraction * params.margins.pitch(row.kind)
                lab, _, _, _ = clustering.cluster_side(
                    z,
                    row.bandwidth_m,
                    clustering.min_cluster_points(row.expected_per_car, cp),
                    z[:, 0],
                    cp.min_cluster_extent_m,
                    clustering.void_length(row.expected_per_car, face_len, cp),
                )
                lab = _relabel(np.asarray(lab))
            else:
                lab = np.empty(0, int)
        else:
            raise ValueError(m)
        secs[m] = time.perf_counter() - t0
        if m in row.selection:
            row.selection[m]["k_max"] = k_max
        row.labels[m] = lab
        cen = _centres(z, lab) if z.shape[0] else np.empty((0, 2))
        row.scores[m] = score_clusters(row.car_s, cen[:, 0] if cen.size else np.empty(0), tol)
    return secs


def summarize(rows: list[RowData], secs: list[dict[str, float]]) -> dict[str, MethodSummary]:
    out = {m: MethodSummary(m) for m in METHODS}
    for row, sec in zip(rows, secs, strict=True):
        for m, s in row.scores.items():
            out[m].add(s, sec.get(m, 0.0))
    return {m: v for m, v in out.items() if v.rows}


def best_paper_method(summary: dict[str, MethodSummary]) -> str | None:
    """Of the paper's four: most rows right, then fewest count errors, then position."""
    cands = [summary[m] for m in PAPER_METHODS if m in summary]
    if not cands:
        return None
    return min(
        cands,
        key=lambda s: (
            -(s.correct_rate or 0.0),
            s.mean_abs_count_error if s.mean_abs_count_error is not None else np.inf,
            s.mean_along_err_m if s.mean_along_err_m is not None else np.inf,
        ),
    ).method
