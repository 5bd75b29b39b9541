"""Section (a): the agent's mean-shift against scikit-learn's MeanShift, n = 1,000 ... 100,000.

The points are shaped like one pass along a lot: two rows of perpendicular stalls (2.65 m
pitch, 70 % occupied, as agent.lab.sim's lot scene lays them) facing a 7.3 m aisle, each parked
car seen at the face it shows the aisle (returns spread along its 1.8 m width, scattered
0.3 m into the car and 0.12 m by the radar), about 200 returns per car as a slow pass gives,
and 5 % clutter; the rows run at 30 degrees to the grid. n grows by adding cars: the density
of one row stays what a pass gives, as in a real trip where a bigger segment is a longer row.
The cloud is centred (as agent.car.detect.clustering does before clustering) and both get the
same array.

scikit-learn runs ``MeanShift(bandwidth=h, bin_seeding=False, cluster_all=True)`` (seeds at
every point, as the seed paper's definition has it) with a time limit; past the limit the
child is killed and the time shown as "> limit". Its time is then estimated from a run that
climbs only k random seeds (MeanShift(seeds=...): sklearn's cost is that of its seeds, each
climbed on its own) as t_k * n / k, shown as "~". Times are CPU times of the child (one CPU,
one thread); scikit-learn's import is not timed. The time limit is on the wall clock.
"""

from __future__ import annotations

import math
import time

import numpy as np

from agent.car.detect.meanshift import mean_shift
from agent.lab.bench.proc import Child

BANDWIDTH_M = 2.0  # the paper's bandwidth facing perpendicular stalls
PITCH_M = 2.65
AISLE_HALF_M = 3.65
OCCUPANCY = 0.7
POINTS_PER_CAR = 200
CLUTTER = 0.05
ESTIMATE_SEEDS = 1000


def lot_row_points(n: int, seed: int = 0) -> np.ndarray:
    """(n, 2) points of a pass along two rows of parked cars (see the module docstring)."""
    rng = np.random.default_rng(seed)
    n_clutter = int(round(CLUTTER * n))
    n_car = n - n_clutter
    n_cars = max(1, math.ceil(n_car / POINTS_PER_CAR))
    per_row = max(1, math.ceil(n_cars / OCCUPANCY / 2))
    stalls = rng.permutation(2 * per_row)[:n_cars]
    counts = np.full(n_cars, n_car // n_cars)
    counts[: n_car - counts.sum()] += 1
    k = np.repeat(stalls // 2, counts)
    side = np.where(np.repeat(stalls % 2, counts) == 0, -1.0, 1.0)
    x = k * PITCH_M + rng.uniform(-0.9, 0.9, n_car)
    y = side * (AISLE_HALF_M + rng.exponential(0.3, n_car))
    pts = np.column_stack([x, y]) + rng.normal(0.0, 0.12, (n_car, 2))
    lo, hi = pts[:, 0].min() - 2.0, pts[:, 0].max() + 2.0
    cy = rng.choice([-1.0, 1.0], n_clutter) * rng.uniform(1.2, 12.0, n_clutter)
    clutter = np.column_stack([rng.uniform(lo, hi, n_clutter), cy])
    allp = np.concatenate([pts, clutter])[rng.permutation(n)]
    a = np.radians(30.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    allp = allp @ rot.T
    return allp - allp.mean(axis=0)


def _time_ours(X: np.ndarray, h: float, min_total_s: float = 0.3):
    """Best of repeated runs (at least one, more while they total under min_total_s)."""
    best = math.inf
    total = 0.0
    out = None
    while out is None or total < min_total_s:
        t0 = time.process_time()
        out = mean_shift(X, h)
        dt = time.process_time() - t0
        best = min(best, dt)
        total += dt
    return best, out


def child(args: dict, emit) -> None:
    """Child task: for each n, ours then (unless told not to) sklearn, events as they go."""
    from sklearn.cluster import MeanShift
    from sklearn.metrics import adjusted_rand_score

    h = float(args.get("bandwidth", BANDWIDTH_M))
    seed = int(args.get("seed", 0))
    run_sklearn = bool(args.get("sklearn", True))
    for n in args["ns"]:
        X = lot_row_points(int(n), seed)
        t_ours, (labels, centres) = _time_ours(X, h)
        emit({"kind": "ours", "n": n, "s": t_ours, "clusters": int(len(centres))})
        if args.get("estimate_only"):
            k = min(int(args.get("estimate_seeds", ESTIMATE_SEEDS)), len(X))
            idx = np.random.default_rng(seed + 1).choice(len(X), k, replace=False)
            t0 = time.process_time()
            MeanShift(bandwidth=h, seeds=X[idx], bin_seeding=False, cluster_all=True).fit(X)
            dt = time.process_time() - t0
            emit({"kind": "estimate", "n": n, "seeds": k, "s": dt * len(X) / k})
            continue
        if not run_sklearn:
            continue
        emit({"kind": "sklearn_start", "n": n})
        t0 = time.process_time()
        ms = MeanShift(bandwidth=h, bin_seeding=False, cluster_all=True).fit(X)
        dt = time.process_time() - t0
        sk_c = ms.cluster_centers_
        err = (
            float(np.max(np.min(np.linalg.norm(sk_c[:, None] - centres[None], axis=2), axis=1)))
            if len(sk_c) and len(centres)
            else 0.0
        )
        emit(
            {
                "kind": "sklearn",
                "n": n,
                "s": dt,
                "clusters": int(len(sk_c)),
                "ari": float(adjusted_rand_score(ms.labels_, labels)),
                "centre_err_m": err,
            }
        )
    emit({"kind": "result"})


def run(
    ns: list[int], limit_s: float, settings, estimate_seeds: int = ESTIMATE_SEEDS
) -> list[dict]:
    """Rows {n, ours_s, clusters, sklearn_s, sklearn ("ok" | "> limit" | "not run"), ari,
    centre_err_m, estimate_s, estimate_seeds}."""
    rows = {n: {"n": n, "sklearn": "not run"} for n in ns}
    todo = list(ns)
    over = False  # sklearn went past the limit at some n: larger ones only estimated
    while todo:
        child = Child("clustering", {"ns": todo, "sklearn": not over}, settings)
        killed = False
        try:
            while True:
                ev = child.event(None)
                kind = ev["kind"]
                if kind == "result":
                    break
                n = ev["n"]
                if kind == "ours":
                    rows[n].update(ours_s=ev["s"], clusters=ev["clusters"])
                    todo.remove(n)
                elif kind == "sklearn_start":
                    got = child.wait_for("sklearn", limit_s)
                    if got is None:
                        rows[n]["sklearn"] = "> limit"
                        child.kill()
                        killed = True
                        over = True
                        break
                    rows[n].update(
                        sklearn="ok",
                        sklearn_s=got["s"],
                        sklearn_clusters=got["clusters"],
                        ari=got["ari"],
                        centre_err_m=got["centre_err_m"],
                    )
        finally:
            if not killed:
                child.close()
    # Estimates for the sizes sklearn did not finish.
    est = [n for n in ns if rows[n]["sklearn"] != "ok"]
    if est:
        child = Child(
            "clustering",
            {"ns": est, "estimate_only": True, "estimate_seeds": estimate_seeds},
            settings,
        )
        try:
            while True:
                ev = child.event(None)
                if ev["kind"] == "result":
                    break
                if ev["kind"] == "estimate":
                    rows[ev["n"]].update(estimate_s=ev["s"], estimate_seeds=ev["seeds"])
        finally:
            child.close()
    return [rows[n] for n in ns]
