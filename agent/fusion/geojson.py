"""The fused map as GeoJSON: each stall with its P(occupied) now and when it was last seen.

A FeatureCollection (RFC 7946) of the map's stall polygons (lon, lat), one feature a stall,
with properties:

- ``id``, ``kind``, ``group`` (the stall's lot or street: the map's, or derived from the
  id, ``agent.fusion.mapview.derive_groups``);
- ``p_occupied``: the belief predicted to the map's time ``t`` (it relaxes toward the prior
  as the last observation ages); ``occupied``: p_occupied >= 0.5;
- ``last_seen`` (UTC epoch seconds, null if never) and ``last_seen_utc`` (ISO 8601),
  ``age_s`` (t - last_seen); ``p_at_last_seen``: the belief just after that observation;
- ``observations``: judgements fused so far; ``prior``: the stationary occupancy the
  belief decays to; ``last_vehicle``.

Stalls that vehicles reported but the map does not know are features with a null
geometry (RFC 7946 section 3.2), so that nothing fused is hidden. Foreign members on the
collection: ``schema``, ``t`` and ``t_utc`` (the map's time), ``stalls_observed``, and,
where the stall map has them, ``lines``: its aisles and curbs as LineString Features
(``properties.kind`` "aisle" or "curb"), kept out of ``features`` so that every feature
is a stall.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path

from agent.fusion.belief import Belief, StallModel
from agent.io.atomic import write_atomic

SCHEMA = "parkagent.fusedmap/1"


def iso_utc(t: float | None) -> str | None:
    """ISO 8601 UTC to the millisecond: 2024-05-14T14:00:00.000Z."""
    if t is None:
        return None
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds")[:-6] + "Z"


def rows_from_beliefs(beliefs: Mapping[str, Belief]) -> list[tuple]:
    """A BeliefMap's ``beliefs`` as the rows ``build_geojson`` takes (the daemon's own map
    of its passes has no database)."""
    return [
        (sid, b.p_occupied, b.t, b.observations, b.last_judged, None, None)
        for sid, b in sorted(beliefs.items())
    ]


def build_geojson(
    belief_rows: Iterable[tuple],
    stall_map,
    model_for: Callable[[str], StallModel],
    t: float,
    groups: Sequence[str] | None = None,
) -> dict:
    """``belief_rows``: (stall_id, p_occupied, t, observations, last_judged, last_vehicle,
    last_seq) as ``agent.fusion.store`` keeps them; ``stall_map``: agent.io.stallmap.StallMap
    or None; ``groups``: each map stall's group (default: derived from the map, as
    ``agent.fusion.mapview.derive_groups`` does)."""
    rows = {r[0]: r for r in belief_rows}
    feats = []
    ids = list(stall_map.ids) if stall_map is not None else []
    geom = {}
    kinds = {}
    group_of = {}
    if stall_map is not None:
        if groups is None:
            from agent.fusion.mapview import MapGeometry  # it reads this module

            groups = MapGeometry.from_stall_map(stall_map).groups
        group_of = dict(zip(stall_map.ids, groups, strict=True))
        for sid, kind, ring in zip(
            stall_map.ids, stall_map.kinds, stall_map.polygons_lonlat, strict=True
        ):
            coords = [[round(float(x), 8), round(float(y), 8)] for x, y in ring]
            if coords and coords[0] != coords[-1]:
                coords.append(coords[0])
            geom[sid] = {"type": "Polygon", "coordinates": [coords]}
            kinds[sid] = kind
    ids += sorted(set(rows) - set(ids))
    observed = 0
    for sid in ids:
        model = model_for(sid)
        r = rows.get(sid)
        props: dict = {"id": sid, "kind": kinds.get(sid), "group": group_of.get(sid)}
        if r is None or r[2] is None:
            p_now, p_last, last, nobs, vehicle = model.markov.prior, None, None, 0, None
        else:
            observed += 1
            p_last, last, nobs, vehicle = float(r[1]), float(r[2]), int(r[3]), r[5]
            p_now = model.markov.predict(p_last, t - last)
        props.update(
            {
                "p_occupied": round(p_now, 4),
                "occupied": bool(p_now >= 0.5),
                "last_seen": None if last is None else round(last, 3),
                "last_seen_utc": iso_utc(last),
                "age_s": None if last is None else round(max(t - last, 0.0), 1),
                "p_at_last_seen": None if p_last is None else round(p_last, 4),
                "observations": nobs,
                "prior": round(model.markov.prior, 4),
                "last_vehicle": vehicle,
            }
        )
        feats.append({"type": "Feature", "id": sid, "properties": props, "geometry": geom.get(sid)})
    doc = {
        "type": "FeatureCollection",
        "schema": SCHEMA,
        "t": round(t, 3),
        "t_utc": iso_utc(t),
        "stalls_observed": observed,
        "features": feats,
    }
    lines = getattr(stall_map, "lines", None)
    if lines:
        doc["lines"] = [
            {
                "type": "Feature",
                "properties": {"kind": ln.kind},
                "geometry": {
                    "type": "LineString",
                    "coordinates": [[round(float(x), 8), round(float(y), 8)] for x, y in ln.lonlat],
                },
            }
            for ln in lines
        ]
    return doc


def dumps(doc: dict) -> bytes:
    return (json.dumps(doc, separators=(",", ":")) + "\n").encode()


def write_geojson(path: str | Path, doc: dict) -> None:
    """Atomically: a reader (a web server serving the file) never sees half a map."""
    write_atomic(path, dumps(doc))
