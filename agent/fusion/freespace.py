""" "Where should I go": the stalls near a point ranked by P(free) when the driver gets there.

``GET /free?lat=..&lon=..&radius_m=..&eta_s=..&limit=..`` (docs/http.md): the map's stalls
whose centroid lies within ``radius_m`` of (lat, lon) (great-circle distance on the mean
Earth sphere; a k-d tree of the centroids on the unit sphere finds them), each stall's
belief predicted forward to now + ``eta_s`` with its two-state Markov decay (the belief
model's prediction, not its last value: a stall seen free an hour ago has had time to
fill), ranked by that P(free), the nearer first among equals. A stall never observed
ranks at its prior.

Pure: ``parse_free_query`` checks the parameters (``mapview.QueryError``: the 400 answer),
``rank_free`` answers from a ``mapview.BeliefTable``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from agent.fusion.geojson import iso_utc
from agent.fusion.mapview import (
    BeliefTable,
    QueryError,
    check_params,
    number_param,
    unit_vectors,
)

SCHEMA = "parkagent.free/1"
EARTH_RADIUS_M = 6_371_008.8  # the mean radius (IUGG): distances good to ~0.5 %
# A driver's "near me": beyond 2 km the answer is a city's worth of stalls and a drive
# long enough that the ranking should be by route, not by a circle.
MAX_RADIUS_M = 2000.0
DEFAULT_RADIUS_M = 300.0
# Past a day every belief has long relaxed to its prior; a bound keeps the time finite.
MAX_ETA_S = 86400.0
DEFAULT_LIMIT = 10
MAX_LIMIT = 100
PARAMS = ("lat", "lon", "radius_m", "eta_s", "limit")


@dataclass(frozen=True)
class FreeQuery:
    lat: float
    lon: float
    radius_m: float = DEFAULT_RADIUS_M
    eta_s: float = 0.0
    limit: int = DEFAULT_LIMIT


def parse_free_query(params: Mapping[str, Sequence[str]]) -> FreeQuery:
    """From a parsed query string (``urllib.parse.parse_qs``): lat and lon in degrees
    (WGS84), radius_m in (0, 2000] (default 300), eta_s in [0, 86400] (default 0), limit in
    [1, 100] (default 10). Unknown parameters are refused, so that a misspelt one is not
    silently ignored."""
    check_params(params, PARAMS)
    lat = number_param(params, "lat", -90.0, 90.0)
    lon = number_param(params, "lon", -180.0, 180.0)
    radius = number_param(params, "radius_m", 0.0, MAX_RADIUS_M, DEFAULT_RADIUS_M)
    if radius <= 0.0:
        raise QueryError("radius_m must be > 0")
    eta = number_param(params, "eta_s", 0.0, MAX_ETA_S, 0.0)
    limit = number_param(params, "limit", 1, MAX_LIMIT, DEFAULT_LIMIT)
    if limit != int(limit):
        raise QueryError(f"limit must be a whole number, got {limit:g}")
    return FreeQuery(lat, lon, radius, eta, int(limit))


def great_circle_m(lat0: float, lon0: float, lat, lon) -> np.ndarray:
    """Haversine distance in metres from (lat0, lon0) to each (lat, lon)."""
    p0, p = math.radians(lat0), np.radians(np.asarray(lat, float))
    dlat = p - p0
    dlon = np.radians(np.asarray(lon, float) - lon0)
    h = np.sin(dlat / 2) ** 2 + math.cos(p0) * np.cos(p) * np.sin(dlon / 2) ** 2
    return 2.0 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))


def in_radius(table: BeliefTable, q: FreeQuery) -> np.ndarray:
    """Indices of the stalls whose centroid is within the radius (k-d tree, then the exact
    distance)."""
    geom = table.geom
    if geom.tree is None:
        return np.zeros(0, dtype=np.int64)
    chord = 2.0 * math.sin(min(q.radius_m / EARTH_RADIUS_M, math.pi) / 2.0)
    # a hair wider, then cut by the exact distance: the tree's test is in floating point
    idx = np.asarray(geom.tree.query_ball_point(unit_vectors(q.lat, q.lon)[0], chord * 1.001))
    return idx.astype(np.int64)


def rank_free(table: BeliefTable, q: FreeQuery, now: float) -> dict:
    """The answer of ``/free`` at time ``now`` (the map's time)."""
    geom = table.geom
    idx = in_radius(table, q)
    lonlat = geom.centroid_lonlat[idx] if len(idx) else np.zeros((0, 2))
    dist = great_circle_m(q.lat, q.lon, lonlat[:, 1], lonlat[:, 0])
    keep = dist <= q.radius_m
    idx, dist, lonlat = idx[keep], dist[keep], lonlat[keep]
    n_in = int(len(idx))
    t_arrival = now + q.eta_s
    p_free = 1.0 - table.p_at(t_arrival, idx)
    top = np.lexsort((idx, dist, -p_free))[: q.limit]
    idx, dist, lonlat, p_free = idx[top], dist[top], lonlat[top], p_free[top]
    p_free_now = 1.0 - table.p_at(now, idx)
    out = []
    for rank, i in enumerate(idx.tolist(), 1):
        k = rank - 1
        t0 = float(table.t0[i])
        seen = not math.isnan(t0)
        out.append(
            {
                "rank": rank,
                "id": geom.ids[i],
                "kind": geom.kinds[i],
                "group": geom.groups[i],
                "lat": round(float(lonlat[k, 1]), 7),
                "lon": round(float(lonlat[k, 0]), 7),
                "distance_m": round(float(dist[k]), 1),
                "p_free": round(float(p_free[k]), 4),
                "p_free_now": round(float(p_free_now[k]), 4),
                "observed": seen,
                "age_s": round(max(now - t0, 0.0), 1) if seen else None,
                "last_seen_utc": iso_utc(t0) if seen else None,
                "last_vehicle": table.vehicle[i],
                "observations": int(table.nobs[i]),
            }
        )
    return {
        "schema": SCHEMA,
        "t": round(now, 3),
        "t_utc": iso_utc(now),
        "t_arrival": round(t_arrival, 3),
        "t_arrival_utc": iso_utc(t_arrival),
        "query": {
            "lat": q.lat,
            "lon": q.lon,
            "radius_m": q.radius_m,
            "eta_s": q.eta_s,
            "limit": q.limit,
        },
        "in_radius": n_in,
        "stalls": out,
    }
