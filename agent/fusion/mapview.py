"""The fused map as the page and the "find me a space" query read it: arrays, pure.

- ``MapGeometry``: the stall map once, as the page draws it (stall outlines, aisles and
  curbs in metres on a local plane around the map's centre) and as the query searches it
  (stall centroids on the unit sphere, in a k-d tree).
- ``BeliefTable``: each map stall's stored belief (P(occupied) just after its last
  observation, that time, the count, the last vehicle) and its Markov model (prior,
  rate) in arrays aligned with the geometry, so that the belief at any time is one
  vectorised ``belief.predict_array``.
- Colours: P(occupied) on a diverging scale of ten classes (ColorBrewer RdBu: free blue,
  occupied red, the uncertain middle pale; classes 5..9 are p >= 0.5, what the GeoJSON
  calls occupied), faded by the age of the last observation. The same tables colour the
  page (sent to it in ``palette_doc``) and the PNG (``agent.plot.fused``).
- ``ChangeLog``: the change cursor the page polls with: the stalls whose stored belief
  changed since the cursor it holds, or "reload everything".
- ``group_counts``: per lot or street, the stalls likely free, likely occupied and never
  seen, and the expected number free.

No sockets, files or threads here: ``agent.fusion.service`` feeds it and ``http`` serves it.
"""

from __future__ import annotations

import math
import re
import secrets
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from agent.fusion.belief import StallModel, predict_array
from agent.fusion.geojson import iso_utc
from agent.io.stallmap import polygon_centroid

VIEW_SCHEMA = "parkagent.mapview/1"

# P(occupied) classes: class k holds [P_EDGES[k-1], P_EDGES[k]); ColorBrewer RdBu, 10
# classes, free (p = 0) dark blue to occupied (p = 1) dark red.
P_EDGES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
P_COLOURS = (
    "#053061",
    "#2166ac",
    "#4393c3",
    "#92c5de",
    "#d1e5f0",
    "#fddbc7",
    "#f4a582",
    "#d6604d",
    "#b2182b",
    "#67001f",
)
# Fill opacity by the age of the last observation: a fresh look is worth more than the
# prediction of an old one, and the page should say so at a glance.
AGE_EDGES_S = (300.0, 1800.0, 7200.0, 43200.0)
AGE_OPACITY = (1.0, 0.8, 0.6, 0.4, 0.25)
UNSEEN_OPACITY = 0.15  # never observed: the prior only
AGE_LABELS = ("< 5 min", "< 30 min", "< 2 h", "< 12 h", "older")
# Stalls whose ids say nothing of their place (OSM element ids) are grouped by distance:
# centroids closer than this are one row or lot (stalls are 2.3-3 m wide, aisles 6-8 m).
GROUP_LINK_M = 12.0
_OSM_TYPES = ("way", "node", "relation")
# A change log this long serves a page that missed this many commits; older: a reload.
CHANGELOG_ENTRIES = 4096
# Local plane: metres per degree of latitude, and of longitude at the equator.
M_PER_DEG_LAT = 110_574.0
M_PER_DEG_LON = 111_320.0


# -- colours ------------------------------------------------------------------------------


def colour_class(p) -> np.ndarray:
    """The P(occupied) class (0..9) of each p."""
    return np.searchsorted(np.asarray(P_EDGES), np.asarray(p, float), side="right")


def colour(p: float) -> str:
    return P_COLOURS[int(colour_class(p))]


def age_class(age_s) -> np.ndarray:
    """The age class (0..4) of each age; NaN (never seen) -> -1."""
    a = np.asarray(age_s, float)
    k = np.searchsorted(np.asarray(AGE_EDGES_S), np.where(np.isnan(a), 0.0, a), side="right")
    return np.where(np.isnan(a), -1, k)


def opacity(age_s) -> np.ndarray:
    k = age_class(age_s)
    return np.where(k < 0, UNSEEN_OPACITY, np.asarray(AGE_OPACITY)[np.maximum(k, 0)])


def palette_doc() -> dict:
    """The tables the page colours with (it looks classes up the same way: the number of
    edges at or below the value)."""
    return {
        "p_edges": list(P_EDGES),
        "colours": list(P_COLOURS),
        "age_edges_s": list(AGE_EDGES_S),
        "age_opacity": list(AGE_OPACITY),
        "age_labels": list(AGE_LABELS),
        "unseen_opacity": UNSEEN_OPACITY,
    }


# -- geometry -----------------------------------------------------------------------------


def unit_vectors(lat_deg, lon_deg) -> np.ndarray:
    """(n, 3) points on the unit sphere: chord length is monotonic in great-circle
    distance, so a k-d tree of them answers "within d metres" anywhere on Earth."""
    la, lo = np.radians(np.asarray(lat_deg, float)), np.radians(np.asarray(lon_deg, float))
    c = np.cos(la)
    return np.column_stack([c * np.cos(lo), c * np.sin(lo), np.sin(la)])


def derive_groups(
    ids: Sequence[str], given: Sequence[str | None], centres_m: np.ndarray
) -> list[str]:
    """Each stall's lot or street: the map's ``group`` where given; else its id without
    the trailing number ("A-017" -> "A"); else (OSM ids such as "way/123") the stalls
    within ``GROUP_LINK_M`` of each other, as "area 1", "area 2", ... from west to east."""
    out: list[str | None] = []
    for sid, g in zip(ids, given, strict=True):
        if g:
            out.append(g)
            continue
        m = re.fullmatch(r"(.*?[^\W\d_][^/]*?)[-_ .]*\d+", sid)
        prefix = m.group(1) if m else None
        out.append(prefix if prefix and prefix.lower() not in _OSM_TYPES else None)
    rest = [i for i, g in enumerate(out) if g is None]
    if rest:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        pts = centres_m[rest]
        pairs = cKDTree(pts).query_pairs(GROUP_LINK_M, output_type="ndarray")
        n = len(rest)
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, label = connected_components(graph, directed=False)
        west = {}
        for lab, x in zip(label, pts[:, 0], strict=True):
            west[lab] = min(west.get(lab, math.inf), x)
        name = {lab: f"area {k}" for k, lab in enumerate(sorted(west, key=west.get), 1)}
        for i, lab in zip(rest, label, strict=True):
            out[i] = name[lab]
    return [str(g) for g in out]


@dataclass
class MapGeometry:
    """The stall map once: ids, kinds, groups; outlines and lines in metres east/north of
    ``origin`` (lon, lat); centroids in lon/lat and on the unit sphere (``tree``)."""

    ids: list[str]
    kinds: list[str]
    groups: list[str]
    origin: tuple[float, float]
    rings_m: list[np.ndarray]
    lines_m: list[tuple[str, np.ndarray]]
    centroid_lonlat: np.ndarray  # (n, 2)
    tree: cKDTree | None

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def index(self) -> dict[str, int]:
        return {sid: i for i, sid in enumerate(self.ids)}

    @classmethod
    def from_stall_map(cls, stall_map) -> MapGeometry:
        """From an ``agent.io.stallmap.StallMap`` (or None: an empty map)."""
        if stall_map is None or len(stall_map) == 0:
            lines = list(getattr(stall_map, "lines", []) or [])
            pts = np.vstack([ln.lonlat for ln in lines]) if lines else np.zeros((1, 2))
            origin = (float(pts[:, 0].mean()), float(pts[:, 1].mean()))
            return cls([], [], [], origin, [], _lines_m(lines, origin), np.zeros((0, 2)), None)
        rings = stall_map.polygons_lonlat
        allpts = np.vstack(rings)
        origin = (
            float((allpts[:, 0].min() + allpts[:, 0].max()) / 2),
            float((allpts[:, 1].min() + allpts[:, 1].max()) / 2),
        )
        rings_m = [to_local(r, origin) for r in rings]
        centres_m = np.array([polygon_centroid(r) for r in rings_m])
        centroid_lonlat = from_local(centres_m, origin)
        groups = derive_groups(stall_map.ids, stall_map.groups, centres_m)
        tree = cKDTree(unit_vectors(centroid_lonlat[:, 1], centroid_lonlat[:, 0]))
        return cls(
            list(stall_map.ids),
            list(stall_map.kinds),
            groups,
            origin,
            rings_m,
            _lines_m(stall_map.lines, origin),
            centroid_lonlat,
            tree,
        )


def to_local(lonlat: np.ndarray, origin: tuple[float, float]) -> np.ndarray:
    """(lon, lat) -> metres east and north of ``origin`` on an equirectangular plane (good
    to ~0.1 % across a town: enough to draw)."""
    kx = M_PER_DEG_LON * math.cos(math.radians(origin[1]))
    return np.column_stack(
        [(lonlat[:, 0] - origin[0]) * kx, (lonlat[:, 1] - origin[1]) * M_PER_DEG_LAT]
    )


def from_local(xy: np.ndarray, origin: tuple[float, float]) -> np.ndarray:
    kx = M_PER_DEG_LON * math.cos(math.radians(origin[1]))
    return np.column_stack([xy[:, 0] / kx + origin[0], xy[:, 1] / M_PER_DEG_LAT + origin[1]])


def _lines_m(lines, origin) -> list[tuple[str, np.ndarray]]:
    return [(ln.kind, to_local(ln.lonlat, origin)) for ln in lines]


# -- beliefs ------------------------------------------------------------------------------


class BeliefTable:
    """The stored beliefs of the map's stalls as arrays (never observed: NaN time, the
    prior). ``load`` takes rows as ``agent.fusion.store.read_beliefs`` gives them;
    stalls the map does not know are counted, not kept (they have no place to draw)."""

    def __init__(self, geom: MapGeometry, model_for: Callable[[str], StallModel]):
        self.geom = geom
        self._index = geom.index
        models = [model_for(sid) for sid in geom.ids]
        n = len(geom)
        self.prior = np.array([m.markov.prior for m in models], float).reshape(n)
        self.rate_per_s = np.array([m.markov.rate_per_s for m in models], float).reshape(n)
        self.not_in_map: set[str] = set()
        self.group_names, self.group_code = groups_code(geom.groups)
        self.reset()

    def reset(self) -> None:
        n = len(self.geom)
        self.p0 = self.prior.copy()
        self.t0 = np.full(n, np.nan)
        self.nobs = np.zeros(n, dtype=np.int64)
        self.vehicle: list[str | None] = [None] * n
        self.not_in_map.clear()

    def load(self, rows: Iterable[tuple], full: bool = False) -> list[int]:
        """Rows (stall_id, p_occupied, t, observations, last_judged, last_vehicle,
        last_seq); ``full``: they are the whole table. Returns the indices set."""
        if full:
            self.reset()
        done = []
        for sid, p, t, nobs, _, vehicle, _ in rows:
            i = self._index.get(sid)
            if i is None:
                self.not_in_map.add(sid)
                continue
            if t is None:
                self.p0[i], self.t0[i] = self.prior[i], np.nan
            else:
                self.p0[i], self.t0[i] = float(p), float(t)
            self.nobs[i] = int(nobs)
            self.vehicle[i] = vehicle
            done.append(i)
        return done

    def indices(self, ids: Iterable[str]) -> list[int]:
        """The rows of these stalls (those the map does not know left out)."""
        return [i for i in (self._index.get(sid) for sid in ids) if i is not None]

    def p_at(self, t: float, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """P(occupied) at ``t`` (never-observed stalls: their prior, which ``p0`` holds)."""
        dt = np.nan_to_num(t - self.t0[idx], nan=0.0)
        return predict_array(self.p0[idx], dt, self.prior[idx], self.rate_per_s[idx])

    def age_s(self, t: float, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Seconds since the last observation at ``t`` (NaN: never; never negative)."""
        return np.maximum(t - self.t0[idx], 0.0)


def group_counts(table: BeliefTable, t: float) -> dict:
    """Per lot or street (and in total) at ``t``: see ``count_by_group``."""
    return count_by_group(table.group_names, table.group_code, table.p_at(t), ~np.isnan(table.t0))


def count_by_group(names: Sequence[str], code: np.ndarray, p: np.ndarray, seen: np.ndarray) -> dict:
    """Stalls, likely free (observed, p < 0.5), likely occupied, never seen, and the
    expected number free (the sum of P(free), unseen stalls at their prior), per group
    (``code[i]``: stall i's index in ``names``) and in total."""
    m = len(names)

    def count(mask) -> np.ndarray:
        return np.bincount(code, weights=mask.astype(float), minlength=m)

    free, occ = seen & (p < 0.5), seen & (p >= 0.5)
    columns = (
        np.bincount(code, minlength=m),
        count(free),
        count(occ),
        count(~seen),
        np.bincount(code, weights=1.0 - p, minlength=m),
    )

    def entry(name, n, f, o, u, e) -> dict:
        return {
            "group": name,
            "stalls": int(n),
            "free": int(f),
            "occupied": int(o),
            "unseen": int(u),
            "expected_free": round(float(e), 1),
        }

    rows = [entry(name, *(c[k] for c in columns)) for k, name in enumerate(names)]
    total = entry("all", len(p), free.sum(), occ.sum(), (~seen).sum(), (1.0 - p).sum())
    return {"groups": rows, "total": total}


def groups_code(groups: Sequence[str]) -> tuple[list[str], np.ndarray]:
    """The group names in natural order and each stall's index among them."""
    names = sorted(set(groups), key=_natural)
    index = {g: k for k, g in enumerate(names)}
    return names, np.array([index[g] for g in groups], dtype=np.int64)


def _natural(text: str) -> list:
    """Sort key: "A2" before "A10"."""
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", text)]


# -- the change cursor --------------------------------------------------------------------


class ChangeLog:
    """Which stalls changed since a cursor. ``record`` after each committed batch (the
    ids whose stored belief it changed); ``since(cursor)`` -> (current cursor, the ids
    changed after ``cursor``, or None: the client must reload everything: a cursor of
    another run of the service, of before a ``reset``, or older than the log keeps)."""

    def __init__(self, epoch: str | None = None, entries: int = CHANGELOG_ENTRIES):
        self._base = epoch or secrets.token_hex(4)
        self._generation = 0
        self._entries = entries
        self.reset()

    def reset(self) -> None:
        """Forget everything (the beliefs were rebuilt): every cursor means a reload."""
        self._generation += 1
        self.epoch = f"{self._base}-{self._generation}"
        self.n = 0
        self._log: deque[tuple[int, frozenset[str]]] = deque()
        self._oldest = 0  # the cursor n from which deltas can still be given

    @property
    def cursor(self) -> str:
        return f"{self.epoch}.{self.n}"

    def record(self, ids: Iterable[str]) -> None:
        ids = frozenset(ids)
        if not ids:
            return
        self.n += 1
        self._log.append((self.n, ids))
        while len(self._log) > self._entries:
            n, _ = self._log.popleft()
            self._oldest = n

    def since(self, cursor: str | None) -> tuple[str, set[str] | None]:
        if not cursor:
            return self.cursor, None
        epoch, _, num = cursor.rpartition(".")
        if epoch != self.epoch or not num.isdigit():
            return self.cursor, None
        n = int(num)
        if n > self.n or n < self._oldest:
            return self.cursor, None
        out: set[str] = set()
        for k, ids in reversed(self._log):
            if k <= n:
                break
            out |= ids
        return self.cursor, out


# -- query parameters ---------------------------------------------------------------------


class QueryError(ValueError):
    """A query parameter that cannot be used; its text is the 400 answer to the client."""


# A map time (``/map.geojson?t=``) is an epoch between 1970 and 2100: beyond, datetime
# cannot print it and no observation is that old or that new.
T_MAX = 4102444800.0


def check_params(params: Mapping[str, Sequence[str]], known: Sequence[str]) -> None:
    """Unknown or repeated parameters are refused, so that a misspelt one is not
    silently ignored."""
    unknown = sorted(set(params) - set(known))
    if unknown:
        names = ", ".join(known) or "none"
        raise QueryError(f"unknown parameter {unknown[0][:40]!r} (known: {names})")
    for name, vals in params.items():
        if len(vals) > 1:
            raise QueryError(f"{name} is given {len(vals)} times")


def number_param(
    params: Mapping[str, Sequence[str]], name: str, lo: float, hi: float, default=None
) -> float:
    """A finite number in [lo, hi]; ``default`` when absent (None: required)."""
    vals = params.get(name)
    if not vals:
        if default is None:
            raise QueryError(f"{name} is required")
        return default
    text = vals[0].strip()
    try:
        v = float(text) if len(text) <= 32 else math.nan
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise QueryError(f"{name} must be a number, got {vals[0][:40]!r}")
    if not lo <= v <= hi:
        raise QueryError(f"{name} must be in [{lo:.10g}, {hi:.10g}], got {v:.10g}")
    return v


def parse_map_time(params: Mapping[str, Sequence[str]]) -> float | None:
    """``/map.geojson``'s ``t`` (UTC epoch seconds), None for the map's own time."""
    check_params(params, ("t",))
    if "t" not in params:
        return None
    return number_param(params, "t", 0.0, T_MAX)


def parse_view_params(params: Mapping[str, Sequence[str]]) -> str | None:
    """``/view.json``'s ``since``: a cursor the service gave out (None: everything)."""
    check_params(params, ("since",))
    vals = params.get("since")
    if not vals or not vals[0]:
        return None
    text = vals[0]
    if len(text) > 64 or not re.fullmatch(r"[0-9a-f]+-[0-9]+\.[0-9]+", text):
        raise QueryError("since must be a cursor this service gave out")
    return text


# -- the page's document ------------------------------------------------------------------


def _r(x: float, nd: int) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def view_doc(
    table: BeliefTable,
    t: float,
    cursor: str,
    changed: Iterable[int] | None = None,
    clock: str = "now",
) -> dict:
    """What the page draws (``changed`` None) or updates (the indices of the stalls that
    changed; [] for none): each stall's belief after its last observation (``p0``, ``t0``)
    and model (``prior``, ``rate``), so that the page predicts it to ``t`` with the Markov
    decay as the service does; counts per group at ``t``."""
    geom = table.geom
    full = changed is None
    idx = range(len(geom)) if full else sorted(set(changed))
    stalls = []
    for i in idx:
        s = {
            "id": geom.ids[i],
            "p0": _r(table.p0[i], 6),
            "t0": _r(table.t0[i], 3),
            "n": int(table.nobs[i]),
            "veh": table.vehicle[i],
        }
        if full:
            s.update(
                {
                    "kind": geom.kinds[i],
                    "group": geom.groups[i],
                    "prior": _r(table.prior[i], 6),
                    "rate": float(table.rate_per_s[i]),
                    "ring": np.round(geom.rings_m[i], 2).tolist(),
                }
            )
        stalls.append(s)
    doc = {
        "schema": VIEW_SCHEMA,
        "cursor": cursor,
        "full": full,
        "t": round(t, 3),
        "t_utc": iso_utc(t),
        "clock": clock,
        "stalls": stalls,
        "counts": group_counts(table, t),
        "not_in_map": len(table.not_in_map),
    }
    if full:
        doc["origin"] = list(geom.origin)
        doc["palette"] = palette_doc()
        doc["lines"] = [{"kind": kind, "xy": np.round(xy, 2).tolist()} for kind, xy in geom.lines_m]
    return doc
