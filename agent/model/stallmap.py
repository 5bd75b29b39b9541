"""The parking-space map (docs/formats.md §5 (stall map)): GeoJSON in, GeoJSON out.

A FeatureCollection of Polygon features in WGS84 (lon, lat), one a stall, with properties
``id`` (a unique string) and ``kind`` (perpendicular, parallel, angled). OpenStreetMap
exports are accepted too: a feature tagged ``amenity=parking_space`` (tags flat in the
properties as overpass-turbo writes them, or under ``tags`` as the older exports do) with
its id in ``@id``, ``id`` or the feature's own ``id``. Its kind comes from the tags that
mappers use for it (``orientation``, ``parking:orientation``, or a ``parking_space`` value
that names one); without them it is inferred from the stall's shape and where its
neighbours are (see ``infer_kind``).

A broken stall (not a polygon, unclosed ring, fewer than three distinct corners, a
non-numeric or out-of-range coordinate, a self-intersecting outline, a duplicate id) is
skipped and counted with ``path: feature N (id ...)``, and the rest of the map is loaded. A
file that is not JSON, or not a FeatureCollection, cannot be used at all: InputError.

Optional, for the pictures of the fused map (``agent.backend.mapview``): a stall's ``group``
(its lot or street, also read from ``lot`` or ``street``), and LineString features of
``kind`` ``aisle`` or ``curb`` (OSM: ``service=parking_aisle``, ``barrier=kerb``), kept
as ``lines``; they are not stalls and are neither skipped nor counted.

Rings are kept open in memory (the closing corner dropped) and closed again on writing.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.model.bounds import parse_json
from agent.model.errors import InputError, SkipCounter
from agent.model.native import cKDTree  # scipy.spatial.cKDTree, without scipy.spatial's __init__
from agent.model.pointgrid import PointGrid
from agent.model.projection import UtmProjection

KINDS = ("perpendicular", "parallel", "angled")
# A stall has 4 corners, a mapped one with rounded ends a dozen or two; the outline checks
# (self-intersection) are quadratic in the corners, so a 3,000-corner "stall" is refused.
MAX_CORNERS = 64
# Far more than a city's stalls (a map is matched to every segment: it must fit memory).
MAX_STALLS = 200_000

# OSM values that say how a stall lies to its aisle or road.
_OSM_KIND = {
    "perpendicular": "perpendicular",
    "parallel": "parallel",
    "diagonal": "angled",
    "angled": "angled",
    "angle": "angled",
    "echelon": "angled",
}
_OSM_KIND_KEYS = ("orientation", "parking:orientation", "parking_space", "parking")
LINE_KINDS = ("aisle", "curb")
_GROUP_KEYS = ("group", "lot", "street")
# Bounds on what an aisle or curb feature may cost (they are drawn, not computed with).
MAX_LINE_PARTS = 64
MAX_LINE_CORNERS = 4096
MAX_GROUP_LEN = 64


@dataclass(frozen=True)
class MapLine:
    """An aisle or a curb of the map: an open polyline (k, 2) of (lon, lat)."""

    kind: str  # one of LINE_KINDS
    lonlat: np.ndarray


@dataclass
class StallMap:
    """Stalls in WGS84. ``polygons_lonlat[i]`` is an open ring (k, 2) of (lon, lat)."""

    ids: list[str]
    kinds: list[str]
    polygons_lonlat: list[np.ndarray]
    # True where the kind was not given and was inferred from the shape (OSM stalls)
    kind_inferred: list[bool] = field(default_factory=list)
    # each stall's lot or street as the map names it (None: not given)
    groups: list[str | None] = field(default_factory=list)
    lines: list[MapLine] = field(default_factory=list)  # aisles and curbs, where given

    def __post_init__(self) -> None:
        if not self.kind_inferred:
            self.kind_inferred = [False] * len(self.ids)
        if not self.groups:
            self.groups = [None] * len(self.ids)

    def __len__(self) -> int:
        return len(self.ids)

    def kind_by_id(self) -> dict[str, str]:
        return dict(zip(self.ids, self.kinds, strict=True))

    def to_utm(self, projection: UtmProjection) -> StallMapUtm:
        """The stalls in the projection's plane. One transform for every corner (PROJ
        works point by point, so the same metres as a call per stall), and the stalls'
        rectangles worked out only for the stalls the detector takes (``take``): a town's
        map has tens of thousands of stalls and a segment passes a few dozen."""
        rings = self.polygons_lonlat
        if not rings:
            return StallMapUtm.from_polygons([], [], [])
        lonlat = np.concatenate(rings)
        x, y = projection.forward(lonlat[:, 1], lonlat[:, 0])
        xy = np.column_stack([x, y])
        ends = np.cumsum([len(r) for r in rings])[:-1]
        polys = np.split(xy, ends)
        return StallMapUtm.from_polygons(list(self.ids), list(self.kinds), polys, lazy=True)


@dataclass
class StallMapUtm:
    """Stalls in the trip's UTM plane (metres), with the geometry the detector needs.

    ``axis_long[i]`` is the unit direction of stall i's long side and ``length_m`` its
    extent along it, ``width_m`` the extent across (both from its minimum-area bounding
    rectangle). A perpendicular stall meets its aisle with its short side, so its width is
    what it takes along the row; a parallel stall lies along the road, so its length is.
    """

    ids: list[str]
    kinds: list[str]
    polygons_m: list[np.ndarray]
    centers_m: np.ndarray  # (n, 2), area centroids
    axis_long: np.ndarray  # (n, 2), unit vectors
    width_m: np.ndarray  # (n,)
    length_m: np.ndarray  # (n,)

    def __len__(self) -> int:
        return len(self.ids)

    def centers_in_box(self, lo_xy, hi_xy) -> np.ndarray:
        """Indices (ascending) of the stalls whose centre lies in the box [lo, hi]; the
        grid behind it is built at the first query (one per map, kept with it)."""
        grid = self.__dict__.get("_grid")
        if grid is None:
            grid = self.__dict__["_grid"] = PointGrid(self.centers_m)
        return grid.in_box(lo_xy, hi_xy)

    @staticmethod
    def from_polygons(
        ids: list[str], kinds: list[str], polys: list[np.ndarray], lazy: bool = False
    ) -> StallMapUtm:
        """``lazy``: each stall's rectangle (axis, width, length) worked out at its first
        use, by ``take`` or by reading the arrays."""
        centers = polygon_centroids(polys)
        if lazy:
            return _LazyRectsMapUtm(ids, kinds, polys, centers)
        rects = _rects(polys, range(len(polys)))
        return StallMapUtm(ids, kinds, polys, centers, *rects)

    def take(self, idx: np.ndarray) -> StallMapUtm:
        """The stalls ``idx``."""
        return StallMapUtm(
            [self.ids[i] for i in idx],
            [self.kinds[i] for i in idx],
            [self.polygons_m[i] for i in idx],
            self.centers_m[idx],
            self.axis_long[idx],
            self.width_m[idx],
            self.length_m[idx],
        )


def _rects(polys: list[np.ndarray], which) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(axis_long, width_m, length_m) of the stalls ``which``, by min_area_rect."""
    which = list(which)
    axes = np.zeros((len(which), 2))
    widths = np.zeros(len(which))
    lengths = np.zeros(len(which))
    for j, i in enumerate(which):
        axes[j], lengths[j], widths[j] = min_area_rect(polys[i])
    return axes, widths, lengths


class _LazyRectsMapUtm(StallMapUtm):
    """A StallMapUtm whose rectangles are worked out per stall at first need."""

    def __init__(self, ids, kinds, polys, centers) -> None:
        n = len(polys)
        self.ids, self.kinds, self.polygons_m, self.centers_m = ids, kinds, polys, centers
        self._axis, self._width, self._length = np.zeros((n, 2)), np.zeros(n), np.zeros(n)
        self._done = np.zeros(n, dtype=bool)

    def _ensure(self, idx) -> None:
        todo = np.flatnonzero(~self._done[idx]) if np.size(idx) else []
        need = np.unique(np.asarray(idx)[todo]) if len(todo) else []
        if len(need):
            a, w, ln = _rects(self.polygons_m, need.tolist())
            self._axis[need], self._width[need], self._length[need] = a, w, ln
            self._done[need] = True

    # the arrays in full: every stall's rectangle (what a caller reading them all needs)
    @property
    def axis_long(self) -> np.ndarray:  # type: ignore[override]
        self._ensure(np.arange(len(self.ids)))
        return self._axis

    @property
    def width_m(self) -> np.ndarray:  # type: ignore[override]
        self._ensure(np.arange(len(self.ids)))
        return self._width

    @property
    def length_m(self) -> np.ndarray:  # type: ignore[override]
        self._ensure(np.arange(len(self.ids)))
        return self._length

    def take(self, idx: np.ndarray) -> StallMapUtm:
        idx = np.asarray(idx, dtype=np.intp)
        self._ensure(idx)
        return StallMapUtm(
            [self.ids[i] for i in idx],
            [self.kinds[i] for i in idx],
            [self.polygons_m[i] for i in idx],
            self.centers_m[idx],
            self._axis[idx],
            self._width[idx],
            self._length[idx],
        )


# -- geometry (pure) ---------------------------------------------------------------------


def polygon_area(p: np.ndarray) -> float:
    """Signed area of an open ring (positive counter-clockwise)."""
    x, y = p[:, 0] - p[:, 0].mean(), p[:, 1] - p[:, 1].mean()
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def polygon_centroid(p: np.ndarray) -> np.ndarray:
    o = p.mean(axis=0)
    q = p - o
    x, y = q[:, 0], q[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = cross.sum() / 2.0
    if abs(a) < 1e-12:
        return o
    return o + np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * a)


def polygon_centroids(polys: list[np.ndarray]) -> np.ndarray:
    """(n, 2): polygon_centroid of each ring, the rings of one corner count at a time (the
    same sums in the same order, so the same floats; tests/test_stallmap.py checks)."""
    out = np.zeros((len(polys), 2))
    by_k: dict[int, list[int]] = {}
    for i, p in enumerate(polys):
        by_k.setdefault(len(p), []).append(i)
    for idx in by_k.values():
        P = np.stack([polys[i] for i in idx])  # (m, k, 2)
        o = P.mean(axis=1)
        q = P - o[:, None, :]
        x, y = q[:, :, 0], q[:, :, 1]
        xn, yn = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
        cross = x * yn - xn * y
        a = cross.sum(axis=1) / 2.0
        sums = np.column_stack([((x + xn) * cross).sum(axis=1), ((y + yn) * cross).sum(axis=1)])
        with np.errstate(divide="ignore", invalid="ignore"):
            c = o + sums / (6.0 * a)[:, None]
        flat = np.abs(a) < 1e-12  # polygon_centroid's degenerate ring: the corners' mean
        c[flat] = o[flat]
        out[idx] = c
    return out


def min_area_rect(p: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(unit long axis, length, width) of the minimum-area rectangle around a ring.

    The best rectangle has a side along an edge of the convex hull; a stall has a handful
    of corners, so trying every edge is cheap."""
    best = None
    k = len(p)
    for i in range(k):
        e = p[(i + 1) % k] - p[i]
        n = math.hypot(e[0], e[1])
        if n < 1e-9:
            continue
        u = e / n
        v = np.array([-u[1], u[0]])
        a, b = p @ u, p @ v
        la, lb = float(a.max() - a.min()), float(b.max() - b.min())
        if best is None or la * lb < best[0] - 1e-12:
            best = (la * lb, u, la, lb, v)
    if best is None:
        return np.array([1.0, 0.0]), 0.0, 0.0
    _, u, la, lb, v = best
    if la >= lb:
        axis, length, width = u, la, lb
    else:
        axis, length, width = v, lb, la
    # a canonical sign: the axis points into the half-plane x > 0 (or y > 0)
    if axis[0] < -1e-12 or (abs(axis[0]) <= 1e-12 and axis[1] < 0):
        axis = -axis
    return axis, length, width


def _segments_cross(p1, p2, p3, p4) -> bool:
    """Whether segments p1p2 and p3p4 intersect (touching counts)."""

    def orient(a, b, c) -> float:
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    def on_seg(a, b, c) -> bool:
        return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(
            a[1], b[1]
        )

    d1, d2 = orient(p3, p4, p1), orient(p3, p4, p2)
    d3, d4 = orient(p1, p2, p3), orient(p1, p2, p4)
    if ((d1 > 0 and d2 < 0) or (d1 < 0 and d2 > 0)) and (
        (d3 > 0 and d4 < 0) or (d3 < 0 and d4 > 0)
    ):
        return True
    return (
        (d1 == 0 and on_seg(p3, p4, p1))
        or (d2 == 0 and on_seg(p3, p4, p2))
        or (d3 == 0 and on_seg(p1, p2, p3))
        or (d4 == 0 and on_seg(p1, p2, p4))
    )


def self_intersects(p: np.ndarray) -> bool:
    """Whether an open ring's outline crosses or touches itself (other than at the shared
    corner of adjacent edges)."""
    p = p.tolist()  # Python floats: the same double arithmetic as numpy's scalars, faster
    k = len(p)
    for i in range(k):
        a, b = p[i], p[(i + 1) % k]
        for j in range(i + 1, k):
            if j == i or (j + 1) % k == i or (i + 1) % k == j:
                continue  # adjacent edges share a corner
            if _segments_cross(a, b, p[j], p[(j + 1) % k]):
                return True
    return False


def _local_metres(rings: list[np.ndarray]) -> list[np.ndarray]:
    """(lon, lat) rings -> metres on a local equirectangular plane (good to ~0.1 % over a
    few km): enough to judge a stall's shape and its neighbours."""
    if not rings:
        return []
    lat0 = float(np.mean([r[:, 1].mean() for r in rings]))
    lon0 = float(np.mean([r[:, 0].mean() for r in rings]))
    kx = 111_320.0 * math.cos(math.radians(lat0))
    ky = 110_574.0
    return [np.column_stack([(r[:, 0] - lon0) * kx, (r[:, 1] - lat0) * ky]) for r in rings]


def infer_kind(polys_m: list[np.ndarray]) -> list[str]:
    """Each stall's kind from where its nearest neighbour lies relative to its long axis.

    Stalls in a row touch their neighbours along the row. A perpendicular stall's
    neighbour sits across its long axis (side by side), a parallel stall's along it (nose
    to tail), an angled stall's at a slant (a 45 or 60 degree lot). A stall with no
    neighbour within about a stall length is judged by its size alone: parallel kerbside
    spaces are 6-7 m long, perpendicular bays 4.8-5.5 m.
    """
    n = len(polys_m)
    if n == 0:
        return []
    centers = np.array([polygon_centroid(p) for p in polys_m])
    rects = [min_area_rect(p) for p in polys_m]
    out = []
    for i in range(n):
        axis, length, width = rects[i]
        d = centers - centers[i]
        dist = np.hypot(d[:, 0], d[:, 1])
        dist[i] = np.inf
        j = int(np.argmin(dist))
        if not np.isfinite(dist[j]) or dist[j] > 1.3 * max(length, 1.0):
            out.append("parallel" if length >= 5.8 else "perpendicular")
            continue
        c = abs(float(d[j] @ axis)) / dist[j]  # cos of the angle to the long axis
        angle_deg = math.degrees(math.acos(min(1.0, c)))
        if angle_deg < 20.0:
            out.append("parallel")
        elif angle_deg > 70.0:
            out.append("perpendicular")
        else:
            out.append("angled")
    return out


# -- reading -----------------------------------------------------------------------------


def _num(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        f = float(v)
    except OverflowError:  # an integer of hundreds of digits
        return None
    return f if math.isfinite(f) else None


def _plain_corners(ring: list) -> list[tuple[float, float]] | None:
    """The corners of a ring written the usual way (every one a [lon, lat] list of two
    finite floats in range) as _parse_ring's loop reads them, without its per-value
    checks; None for any other ring, which the loop then reads (and says what is wrong)."""
    try:
        pts = [(lon, lat) for lon, lat in ring]
    except (TypeError, ValueError):
        return None
    for pos, (lon, lat) in zip(ring, pts, strict=True):
        if (
            type(pos) is not list
            or type(lon) is not float
            or type(lat) is not float
            or not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0)  # NaN fails too
        ):
            return None
    return pts


def _parse_ring(geom) -> tuple[np.ndarray | None, str | None]:
    """The exterior ring of a GeoJSON Polygon as an open (k, 2) array, or why not."""
    if not isinstance(geom, dict) or geom.get("type") != "Polygon":
        kind = geom.get("type") if isinstance(geom, dict) else None
        return None, f"not a Polygon ({kind})"
    rings = geom.get("coordinates")
    if not isinstance(rings, list) or not rings or not isinstance(rings[0], list):
        return None, "no polygon coordinates"
    if len(rings[0]) > MAX_CORNERS + 1:  # + 1: the closing corner
        return None, f"more than {MAX_CORNERS} corners"
    pts = _plain_corners(rings[0])
    if pts is None:
        pts = []
        for pos in rings[0]:
            if not isinstance(pos, list | tuple) or len(pos) < 2:
                return None, "a corner is not a [lon, lat] pair"
            lon, lat = _num(pos[0]), _num(pos[1])
            if lon is None or lat is None:
                return None, "non-numeric coordinate"
            if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
                return None, "coordinate out of range (lon, lat order?)"
            pts.append((lon, lat))
    if len(pts) < 2 or pts[0] != pts[-1]:
        return None, "unclosed ring"
    # drop repeated consecutive corners (a digitising artefact), then count what is left
    # (on the tuples: a stall's handful of corners is quicker in Python than in numpy)
    corners = pts[:-1]
    kept = corners[:1] + [c for prev, c in zip(corners[:-1], corners[1:], strict=True) if c != prev]
    if len(kept) > 1 and kept[-1] == kept[0]:
        kept = kept[:-1]
    if len(set(kept)) < 3:
        return None, "fewer than 3 distinct corners"
    return np.array(kept, dtype=np.float64), None


def _osm_tags(props: dict) -> dict:
    tags = dict(props)
    if isinstance(props.get("tags"), dict):  # older overpass exports nest the tags
        tags.update(props["tags"])
    return tags


def _feature_id(feat: dict, props: dict, tags: dict):
    for v in (props.get("id"), props.get("@id"), tags.get("@id"), feat.get("id")):
        if v is None:
            continue
        if isinstance(v, bool):
            return None
        if isinstance(v, int):
            # an OSM export's bare number: name its element type when it says which
            typ = props.get("type")
            return f"{typ}/{v}" if typ in ("way", "relation", "node") else str(v)
        if isinstance(v, str) and v.strip():
            return v.strip()
        return None
    return None


def _line_kind(props: dict, tags: dict) -> str | None:
    if tags.get("amenity") == "parking_space":
        return None
    kind = props.get("kind")
    if isinstance(kind, str) and kind.strip().lower() in LINE_KINDS:
        return kind.strip().lower()
    if tags.get("service") == "parking_aisle":
        return "aisle"
    if tags.get("barrier") == "kerb" or tags.get("kerb") is not None:
        return "curb"
    return None


def _parse_lines(geom) -> list[np.ndarray]:
    """The polylines of a LineString or MultiLineString (or a Polygon's outline, as OSM
    maps some aisles), each (k, 2) of (lon, lat); [] if unusable."""
    if not isinstance(geom, dict):
        return []
    coords = geom.get("coordinates")
    typ = geom.get("type")
    parts = (
        [coords]
        if typ == "LineString"
        else coords
        if typ in ("MultiLineString", "Polygon") and isinstance(coords, list)
        else []
    )
    out = []
    for part in parts[:MAX_LINE_PARTS]:
        if not isinstance(part, list) or not 2 <= len(part) <= MAX_LINE_CORNERS:
            continue
        pts = []
        for pos in part:
            lon = _num(pos[0]) if isinstance(pos, list | tuple) and len(pos) >= 2 else None
            lat = _num(pos[1]) if lon is not None else None
            if lat is None or not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
                break
            pts.append((lon, lat))
        else:
            out.append(np.array(pts, dtype=np.float64))
    return out


def _group(props: dict, tags: dict) -> str | None:
    for key in _GROUP_KEYS:
        v = props.get(key, tags.get(key))
        if isinstance(v, str) and v.strip():
            return v.strip()[:MAX_GROUP_LEN]
    return None


def load_stall_map(path: str | Path, skips: SkipCounter) -> StallMap:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except UnicodeDecodeError as e:
        raise InputError(path, f"not UTF-8 text: {e.reason}") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror}") from None
    return parse_stall_map(text, path, skips)


def parse_stall_map(
    text: str, path: str | Path, skips: SkipCounter, max_stalls: int = MAX_STALLS
) -> StallMap:
    doc = parse_json(text, path)
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise InputError(path, "not a GeoJSON FeatureCollection")
    feats = doc.get("features")
    if not isinstance(feats, list):
        raise InputError(path, "a FeatureCollection needs a 'features' list")
    ids: list[str] = []
    kinds: list[str | None] = []
    rings: list[np.ndarray] = []
    groups: list[str | None] = []
    lines: list[MapLine] = []
    seen: set[str] = set()
    for n, feat in enumerate(feats, 1):
        where = f"{path}: feature {n}"
        if len(ids) >= max_stalls:
            skips.skip(f"stall map: more than {max_stalls} stalls", where)
            continue
        if not isinstance(feat, dict) or feat.get("type") != "Feature":
            skips.skip("stall map: not a Feature", where)
            continue
        props = feat.get("properties") or {}
        if not isinstance(props, dict):
            skips.skip("stall map: properties is not an object", where)
            continue
        tags = _osm_tags(props)
        line_kind = _line_kind(props, tags)
        if line_kind is not None:
            lines += [MapLine(line_kind, part) for part in _parse_lines(feat.get("geometry"))]
            continue
        native = "kind" in props
        osm = tags.get("amenity") == "parking_space"
        if not native and not osm:
            skips.skip("stall map: not a parking space", where)
            continue
        sid = _feature_id(feat, props, tags)
        if sid is None:
            skips.skip("stall map: stall without an id", where)
            continue
        where = f"{where} (id {sid})"
        ring, why = _parse_ring(feat.get("geometry"))
        if ring is None:
            skips.skip(f"stall map: {why}", where)
            continue
        if self_intersects(ring):
            skips.skip("stall map: self-intersecting polygon", where)
            continue
        if sid in seen:
            skips.skip("stall map: duplicate id", where)
            continue
        kind = None
        if native and isinstance(props["kind"], str):
            kind = props["kind"].strip().lower()
            kind = kind if kind in KINDS else _OSM_KIND.get(kind)
        if kind is None:
            for key in _OSM_KIND_KEYS:
                v = tags.get(key)
                if isinstance(v, str) and v.strip().lower() in _OSM_KIND:
                    kind = _OSM_KIND[v.strip().lower()]
                    break
        seen.add(sid)
        ids.append(sid)
        kinds.append(kind)
        rings.append(ring)
        groups.append(_group(props, tags))
    inferred = [k is None for k in kinds]
    if any(inferred):
        guess = infer_kind(_local_metres(rings))
        kinds = [g if k is None else k for k, g in zip(kinds, guess, strict=True)]
    return StallMap(ids, [str(k) for k in kinds], rings, inferred, groups, lines)


# -- writing -----------------------------------------------------------------------------


def stall_map_to_geojson(stall_map: StallMap) -> dict:
    feats = []
    for sid, kind, ring, group in zip(
        stall_map.ids, stall_map.kinds, stall_map.polygons_lonlat, stall_map.groups, strict=True
    ):
        coords = [[float(lon), float(lat)] for lon, lat in ring]
        coords.append(coords[0])
        if polygon_area(np.asarray(ring)) < 0:  # RFC 7946: exterior rings counter-clockwise
            coords.reverse()
        props = {"id": sid, "kind": kind}
        if group is not None:
            props["group"] = group
        feats.append(
            {
                "type": "Feature",
                "properties": props,
                "geometry": {"type": "Polygon", "coordinates": [coords]},
            }
        )
    for line in stall_map.lines:
        feats.append(
            {
                "type": "Feature",
                "properties": {"kind": line.kind},
                "geometry": {
                    "type": "LineString",
                    "coordinates": [[float(lon), float(lat)] for lon, lat in line.lonlat],
                },
            }
        )
    return {"type": "FeatureCollection", "features": feats}


def write_stall_map(path: str | Path, stall_map: StallMap) -> None:
    path = Path(path)
    doc = stall_map_to_geojson(stall_map)
    # one feature a line: diffable, and still one JSON document
    lines = ['{"type": "FeatureCollection", "features": [']
    body = [json.dumps(f, separators=(",", ":")) for f in doc["features"]]
    lines.append(",\n".join(body))
    lines.append("]}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


# -- groups: each stall's lot or street ------------------------------------------------

# Stalls of no named group within this of each other are one area (a lot's rows, a street).
GROUP_LINK_M = 12.0
_OSM_TYPES = ("way", "node", "relation")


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


def stall_groups(stall_map: StallMap) -> list[str]:
    """Each stall's lot or street (derive_groups), from the map alone."""
    if stall_map is None or len(stall_map) == 0:
        return []
    rings = _local_metres(list(stall_map.polygons_lonlat))
    centres_m = np.array([polygon_centroid(r) for r in rings])
    return derive_groups(stall_map.ids, stall_map.groups, centres_m)
