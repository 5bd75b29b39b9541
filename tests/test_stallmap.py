"""agent.model.stallmap: the GeoJSON parking-space map, native and OpenStreetMap-style."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agent.model.errors import InputError, SkipCounter
from agent.model.projection import UtmProjection
from agent.model.stallmap import StallMap, load_stall_map, write_stall_map

LAT0, LON0 = 42.2931, -83.7161  # Ann Arbor
M_LAT = 1.0 / 111_132.0
M_LON = 1.0 / (111_320.0 * math.cos(math.radians(LAT0)))


def rect(x0: float, y0: float, dx: float, dy: float) -> list[list[float]]:
    """A closed counter-clockwise ring of a dx x dy metre box with its corner at (x0, y0)
    metres east and north of the origin, in (lon, lat)."""
    pts = [(x0, y0), (x0 + dx, y0), (x0 + dx, y0 + dy), (x0, y0 + dy), (x0, y0)]
    return [[LON0 + x * M_LON, LAT0 + y * M_LAT] for x, y in pts]


def feature(ring, **props) -> dict:
    return {
        "type": "Feature",
        "properties": props,
        "geometry": {"type": "Polygon", "coordinates": [ring]},
    }


def write(tmp_path, feats, name="map.geojson"):
    p = tmp_path / name
    p.write_text(json.dumps({"type": "FeatureCollection", "features": feats}, indent=1))
    return p


def test_native_map_loads(tmp_path):
    feats = [
        feature(rect(2.6 * i, 0, 2.6, 5.0), id=f"A-{i:03d}", kind="perpendicular") for i in range(5)
    ]
    feats.append(feature(rect(0, -10, 6.5, 2.4), id="B-001", kind="parallel"))
    skips = SkipCounter()
    m = load_stall_map(write(tmp_path, feats), skips)
    assert skips.total() == 0
    assert m.ids == ["A-000", "A-001", "A-002", "A-003", "A-004", "B-001"]
    assert m.kinds == ["perpendicular"] * 5 + ["parallel"]
    assert all(p.shape == (4, 2) for p in m.polygons_lonlat)  # open rings
    assert not any(m.kind_inferred)
    assert m.kind_by_id()["B-001"] == "parallel"


def test_broken_polygons_are_skipped_and_counted(tmp_path):
    good = feature(rect(0, 0, 2.6, 5), id="ok-1", kind="perpendicular")
    unclosed = feature(rect(3, 0, 2.6, 5)[:-1], id="open", kind="perpendicular")
    two_points = feature(
        [[LON0, LAT0], [LON0 + 1e-5, LAT0], [LON0, LAT0]], id="thin", kind="parallel"
    )
    text_coord = feature(
        [["a", LAT0], [LON0, LAT0], [LON0, LAT0 + 1e-5], ["a", LAT0]], id="txt", kind="parallel"
    )
    r = rect(6, 0, 2.6, 5)
    bowtie = feature([r[0], r[2], r[1], r[3], r[0]], id="bow", kind="perpendicular")
    dup = feature(rect(9, 0, 2.6, 5), id="ok-1", kind="perpendicular")
    point = {
        "type": "Feature",
        "properties": {"id": "pt", "kind": "parallel"},
        "geometry": {"type": "Point", "coordinates": [LON0, LAT0]},
    }
    # Ann Arbor's (lat, lon) read as (lon, lat) is a valid place; a latitude of 95 is not
    beyond = feature(
        [[LON0, 95.0], [LON0 + 1e-5, 95.0], [LON0, 95.00001], [LON0, 95.0]],
        id="latlon",
        kind="parallel",
    )
    good2 = feature(rect(12, 0, 2.6, 5), id="ok-2", kind="perpendicular")
    path = write(
        tmp_path, [good, unclosed, two_points, text_coord, bowtie, dup, point, beyond, good2]
    )
    skips = SkipCounter(max_examples=5)
    m = load_stall_map(path, skips)
    assert m.ids == ["ok-1", "ok-2"]
    c = skips.counts
    assert c["stall map: unclosed ring"] == 1
    assert c["stall map: fewer than 3 distinct corners"] == 1
    assert c["stall map: non-numeric coordinate"] == 1
    assert c["stall map: self-intersecting polygon"] == 1
    assert c["stall map: duplicate id"] == 1
    assert c["stall map: not a Polygon (Point)"] == 1
    assert c["stall map: coordinate out of range (lon, lat order?)"] == 1
    assert skips.total() == 7
    assert skips.examples["stall map: unclosed ring"] == [f"{path}: feature 2 (id open)"]
    assert skips.examples["stall map: duplicate id"] == [f"{path}: feature 6 (id ok-1)"]


def test_osm_features(tmp_path):
    feats = []
    # overpass-turbo style: flat tags, "@id", orientation tag
    for i in range(3):
        f = feature(rect(0, 7 * i, 2.4, 6.5), amenity="parking_space", orientation="parallel")
        f["properties"]["@id"] = f"way/{100 + i}"
        feats.append(f)
    # older exports: tags nested, a numeric id with its element type
    f = feature(
        rect(20, 0, 2.5, 5),
        type="way",
        id=555,
        tags={"amenity": "parking_space", "parking_space": "diagonal"},
    )
    feats.append(f)
    # no orientation: a row side by side -> perpendicular; nose to tail -> parallel
    for i in range(4):
        f = feature(rect(40 + 2.5 * i, 0, 2.5, 5.0), amenity="parking_space")
        f["id"] = f"way/{200 + i}"
        feats.append(f)
    for i in range(3):
        f = feature(
            rect(40 + 6.6 * i, 20, 6.5, 2.3), amenity="parking_space", parking_space="standard"
        )
        f["id"] = f"way/{300 + i}"
        feats.append(f)
    # the lot itself and a road: not stalls
    feats.append(feature(rect(-50, -50, 100, 100), amenity="parking"))
    feats.append(
        {
            "type": "Feature",
            "properties": {"highway": "service"},
            "geometry": {"type": "LineString", "coordinates": [[LON0, LAT0], [LON0 + 1e-4, LAT0]]},
        }
    )
    skips = SkipCounter()
    m = load_stall_map(write(tmp_path, feats), skips)
    kinds = m.kind_by_id()
    assert [kinds[f"way/{100 + i}"] for i in range(3)] == ["parallel"] * 3
    assert kinds["way/555"] == "angled"
    assert [kinds[f"way/{200 + i}"] for i in range(4)] == ["perpendicular"] * 4
    assert [kinds[f"way/{300 + i}"] for i in range(3)] == ["parallel"] * 3
    inferred = dict(zip(m.ids, m.kind_inferred, strict=True))
    assert inferred["way/200"] and not inferred["way/100"]
    assert skips.counts["stall map: not a parking space"] == 2
    assert len(m) == 11


def test_not_json_names_the_line(tmp_path):
    p = tmp_path / "bad.geojson"
    p.write_text('{"type": "FeatureCollection",\n "features": [\n  {"type": "Feature",,}\n]}\n')
    with pytest.raises(InputError) as e:
        load_stall_map(p, SkipCounter())
    assert e.value.line == 3
    assert str(p) in str(e.value) and ":3:" in str(e.value)


def test_not_a_feature_collection(tmp_path):
    p = tmp_path / "f.geojson"
    p.write_text(json.dumps(feature(rect(0, 0, 2, 5), id="x", kind="parallel")))
    with pytest.raises(InputError, match="FeatureCollection"):
        load_stall_map(p, SkipCounter())
    p.write_text(json.dumps({"type": "FeatureCollection", "features": {}}))
    with pytest.raises(InputError, match="features"):
        load_stall_map(p, SkipCounter())
    with pytest.raises(InputError, match="no such file"):
        load_stall_map(tmp_path / "missing.geojson", SkipCounter())


def test_write_then_read_round_trip(tmp_path):
    rings = [np.array(rect(2.6 * i, 0, 2.6, 5)[:-1]) for i in range(3)]
    rings.append(np.array(rect(0, -9, 6.5, 2.4)[:-1])[::-1])  # clockwise: written CCW
    m = StallMap(["a", "b", "c", "d"], ["perpendicular"] * 3 + ["parallel"], rings)
    p = tmp_path / "out.geojson"
    write_stall_map(p, m)
    doc = json.loads(p.read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 4
    ring = doc["features"][0]["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1]
    back = load_stall_map(p, SkipCounter())
    assert back.ids == m.ids and back.kinds == m.kinds
    for a, b in zip(back.polygons_lonlat[:3], rings[:3], strict=True):
        assert np.array_equal(a, b)  # exact: the simulator's map is the detector's map


def test_to_utm_geometry():
    proj = UtmProjection.for_point(LAT0, LON0)
    rings = [np.array(rect(2.6 * i, 0, 2.6, 5.0)[:-1]) for i in range(4)]
    rings.append(np.array(rect(0, -12, 6.5, 2.4)[:-1]))
    m = StallMap(list("abcde"), ["perpendicular"] * 4 + ["parallel"], rings).to_utm(proj)
    assert m.centers_m.shape == (5, 2)
    assert np.allclose(m.width_m[:4], 2.6, atol=0.02) and np.allclose(
        m.length_m[:4], 5.0, atol=0.02
    )
    assert abs(m.width_m[4] - 2.4) < 0.02 and abs(m.length_m[4] - 6.5) < 0.02
    # neighbours 2.6 m apart along the row (east), perpendicular stalls' long axis north
    # (UTM grid north is ~1.8 degrees off true north here)
    d = m.centers_m[1] - m.centers_m[0]
    assert abs(np.hypot(*d) - 2.6) < 0.02
    assert abs(m.axis_long[0] @ d) / np.hypot(*d) < 0.05
    assert abs(m.axis_long[4] @ d) / np.hypot(*d) > 0.99
    x, y = proj.forward(LAT0 + 2.5 * M_LAT, LON0 + 1.3 * M_LON)
    assert np.hypot(m.centers_m[0, 0] - x, m.centers_m[0, 1] - y) < 0.02


def _rings(rng, n_per_k: int = 300) -> list[np.ndarray]:
    out = []
    for k in (3, 4, 4, 5, 6, 9):
        for _ in range(n_per_k):
            c = rng.normal(size=2) * rng.uniform(1.0, 1e6)
            ang = np.sort(rng.uniform(0.0, 2 * np.pi, k))
            out.append(c + rng.uniform(0.5, 10.0) * np.column_stack([np.cos(ang), np.sin(ang)]))
    out.append(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]))  # degenerate: the corners' mean
    return out


def test_centroids_at_once_are_each_rings_own_floats():
    from agent.model.stallmap import polygon_centroid, polygon_centroids

    rings = _rings(np.random.default_rng(3))
    ref = np.array([polygon_centroid(p) for p in rings])
    assert np.array_equal(polygon_centroids(rings), ref)


def test_to_utm_works_rectangles_out_for_the_stalls_taken_only():
    from agent.model.stallmap import StallMapUtm

    rng = np.random.default_rng(4)
    lon0, lat0 = -83.7, 42.29
    rings = [np.column_stack([lon0 + r[:, 0] * 1e-9, lat0 + r[:, 1] * 1e-9]) for r in _rings(rng)]
    m = StallMap([f"S{i}" for i in range(len(rings))], ["perpendicular"] * len(rings), rings)
    proj = UtmProjection.for_point(lat0, lon0)
    polys = [np.column_stack(proj.forward(r[:, 1], r[:, 0])) for r in rings]
    eager = StallMapUtm.from_polygons(list(m.ids), list(m.kinds), polys)
    lazy = m.to_utm(proj)
    assert all(np.array_equal(a, b) for a, b in zip(lazy.polygons_m, eager.polygons_m, strict=True))
    assert np.array_equal(lazy.centers_m, eager.centers_m)
    idx = np.array([5, 1, 5, 700])
    part = lazy.take(idx)
    assert int(lazy._done.sum()) == 3  # only the stalls taken
    assert part.ids == [eager.ids[i] for i in idx]
    for name in ("axis_long", "width_m", "length_m"):
        assert np.array_equal(getattr(part, name), getattr(eager, name)[idx]), name
        assert np.array_equal(getattr(lazy, name), getattr(eager, name)), name  # all of them


@pytest.mark.parametrize(
    "ring, why",
    [
        ([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 0.0]], None),
        ([[0.0, 0.0], [1, 0.0], [1.0, 1.0], [0.0, 0.0]], None),  # an int: the checked path
        ([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 0.0]], "fewer than 3 distinct corners"),
        ([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], "unclosed ring"),
        ([[0.0, 0.0], [1.0, True], [1.0, 1.0], [0.0, 0.0]], "non-numeric coordinate"),
        ([[0.0, 0.0], [1.0, 95.0], [1.0, 1.0], [0.0, 0.0]], "coordinate out of range"),
        ([[0.0, 0.0], [float("nan"), 1.0], [1.0, 1.0], [0.0, 0.0]], "non-numeric coordinate"),
        ([[0.0, 0.0], "ab", [1.0, 1.0], [0.0, 0.0]], "a corner is not a [lon, lat] pair"),
    ],
)
def test_ring_reading_fast_and_checked_paths_agree(ring, why):
    from agent.model.stallmap import _parse_ring

    got, reason = _parse_ring({"type": "Polygon", "coordinates": [ring]})
    if why is None:
        assert reason is None and got.dtype == np.float64 and got.shape == (3, 2)
    else:
        assert got is None and reason.startswith(why), reason
