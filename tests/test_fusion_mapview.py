"""The page's and /free's pure logic: colours, fades, groups, the change cursor, the ranking
by P(free) on arrival (checked against beliefs computed by hand), parameter checks."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agent.errors import SkipCounter
from agent.fusion.belief import Markov, Measurement, StallModel
from agent.fusion.freespace import (
    EARTH_RADIUS_M,
    MAX_LIMIT,
    MAX_RADIUS_M,
    parse_free_query,
    rank_free,
)
from agent.fusion.mapview import (
    AGE_OPACITY,
    P_COLOURS,
    UNSEEN_OPACITY,
    BeliefTable,
    ChangeLog,
    MapGeometry,
    QueryError,
    colour,
    colour_class,
    derive_groups,
    group_counts,
    opacity,
    parse_map_time,
    parse_view_params,
    view_doc,
)
from agent.io.stallmap import StallMap, parse_stall_map

LAT0, LON0 = 42.2934, -83.7125
M_PER_DEG = EARTH_RADIUS_M * math.pi / 180.0  # along a meridian, on the sphere
T = 1_715_695_200.0
SLOW = StallModel(Measurement(0.1, 0.2), Markov(0.5, 1.0 / 900.0))
FAST = StallModel(Measurement(0.1, 0.2), Markov(0.7, 1.0 / 300.0))


def square(north_m: float, east_m: float = 0.0, half_m: float = 1.0) -> np.ndarray:
    """A 2 m square stall centred ``north_m`` north and ``east_m`` east of (LAT0, LON0)."""
    kx = M_PER_DEG * math.cos(math.radians(LAT0))
    c = [(-half_m, -half_m), (half_m, -half_m), (half_m, half_m), (-half_m, half_m)]
    return np.array([(LON0 + (east_m + x) / kx, LAT0 + (north_m + y) / M_PER_DEG) for x, y in c])


def stall_map(north: list[float], ids: list[str] | None = None) -> StallMap:
    ids = ids or [f"S-{k + 1:03d}" for k in range(len(north))]
    kinds = ["parallel" if i.startswith("F") else "perpendicular" for i in ids]
    return StallMap(ids, kinds, [square(n) for n in north])


def model_for(sid: str) -> StallModel:
    return FAST if sid.startswith("F") else SLOW


def row(sid, p, t, n=1, vehicle="probe-01"):
    return (sid, p, t, n, 1, vehicle, 1)


# -- colours and fades ------------------------------------------------------------------


def test_colour_classes_split_at_the_tenths_and_at_one_half():
    p = [0.0, 0.0999, 0.1, 0.4999, 0.5, 0.75, 0.9, 1.0]
    assert colour_class(p).tolist() == [0, 0, 1, 4, 5, 7, 9, 9]
    # the GeoJSON calls p >= 0.5 occupied: every class lies wholly on one side
    assert colour(0.4999) == P_COLOURS[4] and colour(0.5) == P_COLOURS[5]
    # a diverging scale: blue for free, red for occupied, the middle the palest
    rgb = [tuple(int(c[k : k + 2], 16) for k in (1, 3, 5)) for c in P_COLOURS]
    assert rgb[0][2] > rgb[0][0] and rgb[-1][0] > rgb[-1][2]
    light = [sum(c) for c in rgb]
    assert max(light) in (light[4], light[5])
    assert light[:5] == sorted(light[:5]) and light[5:] == sorted(light[5:], reverse=True)


def test_opacity_fades_with_age_and_unseen_is_faintest():
    ages = [0.0, 299.0, 300.0, 1799.0, 7200.0, 43199.0, 43200.0, 1e7, math.nan]
    got = opacity(ages).tolist()
    a = AGE_OPACITY
    assert got == [a[0], a[0], a[1], a[1], a[3], a[3], a[4], a[4], UNSEEN_OPACITY]
    assert list(a) == sorted(a, reverse=True) and a[-1] > UNSEEN_OPACITY


# -- groups -------------------------------------------------------------------------------


def test_groups_from_the_map_then_the_id_then_the_place():
    ids = ["A-001", "A-002", "lotB_7", "way/11", "way/12", "way/13", "node/9", "S-004"]
    given = [None, None, None, None, None, None, None, "Main Street"]
    # way/11 and way/12 touch (3 m apart); way/13 and node/9 stand 100 m east, together
    centres = np.array([[0, 0], [3, 0], [9, 9], [40, 0], [43, 0], [140, 0], [145, 0], [0, 50]])
    got = derive_groups(ids, given, centres.astype(float))
    assert got == ["A", "A", "lotB", "area 1", "area 1", "area 2", "area 2", "Main Street"]


def test_the_map_file_names_groups_and_carries_aisles_and_curbs():
    ring = [[LON0, LAT0], [LON0 + 3e-5, LAT0], [LON0 + 3e-5, LAT0 + 5e-5], [LON0, LAT0 + 5e-5]]
    feats = [
        {
            "type": "Feature",
            "properties": {"id": "x1", "kind": "perpendicular", "lot": "North lot"},
            "geometry": {"type": "Polygon", "coordinates": [ring + [ring[0]]]},
        },
        {
            "type": "Feature",
            "properties": {"kind": "aisle"},
            "geometry": {"type": "LineString", "coordinates": [ring[0], ring[1]]},
        },
        {
            "type": "Feature",
            "properties": {"barrier": "kerb"},
            "geometry": {"type": "MultiLineString", "coordinates": [[ring[2], ring[3]]]},
        },
        {"type": "Feature", "properties": {"kind": "curb"}, "geometry": {"type": "Point"}},
    ]
    skips = SkipCounter()
    sm = parse_stall_map(json.dumps({"type": "FeatureCollection", "features": feats}), "m", skips)
    assert sm.ids == ["x1"] and sm.groups == ["North lot"]
    assert [ln.kind for ln in sm.lines] == ["aisle", "curb"]
    assert skips.total() == 0  # lines are not stalls, and not skipped stalls either
    geom = MapGeometry.from_stall_map(sm)
    assert geom.groups == ["North lot"]
    # the aisle runs 3e-5 deg of longitude east: ~2.47 m at this latitude
    (kind, xy), _ = geom.lines_m
    assert kind == "aisle" and xy[1, 0] - xy[0, 0] == pytest.approx(2.466, abs=0.01)


# -- the change cursor ------------------------------------------------------------------


def test_change_log_gives_what_changed_since_a_cursor():
    log = ChangeLog(entries=3)
    c0, ids = log.since(None)
    assert ids is None  # no cursor: everything
    log.record({"a", "b"})
    log.record(set())  # an empty batch moves nothing
    c1 = log.cursor
    log.record({"c"})
    assert log.since(c0) == (log.cursor, {"a", "b", "c"})
    assert log.since(c1) == (log.cursor, {"c"})
    assert log.since(log.cursor) == (log.cursor, set())
    # another service's cursor, a cursor from the future, garbage: reload everything
    other = ChangeLog().cursor
    assert log.since(other)[1] is None
    assert log.since(f"{log.epoch}.{log.n + 1}")[1] is None
    assert log.since("nonsense")[1] is None
    # a cursor older than the log keeps: reload
    for k in range(4):
        log.record({f"x{k}"})
    assert log.since(c1)[1] is None
    # after a reset (the beliefs were rebuilt) every old cursor means a reload
    c = log.cursor
    log.reset()
    assert log.since(c)[1] is None and log.since(log.cursor) == (log.cursor, set())


# -- beliefs, counts, the page's document -----------------------------------------------


def test_belief_table_predicts_like_the_markov_model_and_counts_by_group():
    sm = stall_map([0, 10, 20, 30], ["A-1", "A-2", "B-1", "B-2"])
    geom = MapGeometry.from_stall_map(sm)
    table = BeliefTable(geom, model_for)
    table.load([row("A-1", 0.9, T - 600), row("A-2", 0.1, T - 60), row("Q-9", 0.5, T)], full=True)
    assert table.not_in_map == {"Q-9"}
    p = table.p_at(T)
    # by hand: prior + (p - prior) exp(-rate dt)
    assert p[0] == pytest.approx(0.5 + 0.4 * math.exp(-600 / 900))
    assert p[1] == pytest.approx(0.5 - 0.4 * math.exp(-60 / 900))
    assert p[2] == p[3] == 0.5  # never observed: the prior
    c = group_counts(table, T)
    a, b = c["groups"]
    assert (a["group"], a["stalls"], a["free"], a["occupied"], a["unseen"]) == ("A", 2, 1, 1, 0)
    assert a["expected_free"] == round(2 - p[0] - p[1], 1)
    assert (b["group"], b["free"], b["occupied"], b["unseen"]) == ("B", 0, 0, 2)
    assert c["total"]["stalls"] == 4 and c["total"]["unseen"] == 2
    full = view_doc(table, T, "ab-1.0")
    assert full["full"] and [s["id"] for s in full["stalls"]] == ["A-1", "A-2", "B-1", "B-2"]
    s0 = full["stalls"][0]
    assert (s0["p0"], s0["t0"], s0["prior"], s0["veh"]) == (0.9, T - 600, 0.5, "probe-01")
    assert s0["rate"] == pytest.approx(1 / 900) and len(s0["ring"]) == 4
    assert full["stalls"][2]["t0"] is None and full["not_in_map"] == 1
    assert full["palette"]["colours"] == list(P_COLOURS)
    delta = view_doc(table, T, "ab-1.1", changed=[1])
    assert not delta["full"] and [s["id"] for s in delta["stalls"]] == ["A-2"]
    assert "ring" not in delta["stalls"][0] and "palette" not in delta


# -- /free ------------------------------------------------------------------------------


def free_table():
    """Stalls due north of (LAT0, LON0) at 10, 20, 30, 40, 55, 400 m."""
    ids = ["S-1", "S-2", "F-3", "S-4", "S-5", "S-6"]
    geom = MapGeometry.from_stall_map(stall_map([10, 20, 30, 40, 55, 400], ids))
    table = BeliefTable(geom, model_for)
    table.load(
        [
            row("S-1", 0.9, T - 60),  # occupied a minute ago
            row("S-2", 0.3, T - 3600, vehicle="probe-02"),  # free-ish an hour ago
            row("F-3", 0.15, T - 30),  # a street stall (fast turnover), free just now
            row("S-4", 0.15, T - 30),  # the same belief, slow turnover, further away
            # S-5: never observed (the prior); S-6: out of the radius
            row("S-6", 0.01, T),
        ],
        full=True,
    )
    return table


def p_by_hand(p0, prior, rate, dt):
    return prior + (p0 - prior) * math.exp(-rate * dt)


def test_free_ranks_by_p_free_on_arrival_computed_by_hand():
    table = free_table()
    q = parse_free_query({"lat": [str(LAT0)], "lon": [str(LON0)], "radius_m": ["100"]})
    doc = rank_free(table, q, T)
    expect_now = {
        "S-1": 1 - p_by_hand(0.9, 0.5, 1 / 900, 60),
        "S-2": 1 - p_by_hand(0.3, 0.5, 1 / 900, 3600),
        "F-3": 1 - p_by_hand(0.15, 0.7, 1 / 300, 30),
        "S-4": 1 - p_by_hand(0.15, 0.5, 1 / 900, 30),
        "S-5": 0.5,
    }
    assert doc["in_radius"] == 5  # S-6, 400 m away, is not
    got = {s["id"]: s for s in doc["stalls"]}
    assert set(got) == set(expect_now)
    order = sorted(expect_now, key=lambda k: -expect_now[k])
    assert [s["id"] for s in doc["stalls"]] == order == ["S-4", "F-3", "S-2", "S-5", "S-1"]
    for sid, pf in expect_now.items():
        assert got[sid]["p_free"] == pytest.approx(pf, abs=1e-4)
        assert got[sid]["p_free_now"] == pytest.approx(pf, abs=1e-4)
    assert got["S-1"]["distance_m"] == pytest.approx(10.0, abs=0.05)
    assert got["S-5"]["distance_m"] == pytest.approx(55.0, abs=0.05)
    assert got["S-5"]["observed"] is False and got["S-5"]["age_s"] is None
    assert got["S-2"]["age_s"] == 3600.0 and got["S-2"]["last_vehicle"] == "probe-02"
    assert [s["rank"] for s in doc["stalls"]] == [1, 2, 3, 4, 5]


def test_free_predicts_forward_to_the_arrival():
    """Ten minutes on, the street stall (fast turnover, busy street: prior 0.7) has likely
    filled, the lot stall seen free an hour ago has not: the order changes."""
    table = free_table()
    params = {"lat": [str(LAT0)], "lon": [str(LON0)], "radius_m": ["100"], "eta_s": ["600"]}
    doc = rank_free(table, parse_free_query(params), T)
    got = {s["id"]: s["p_free"] for s in doc["stalls"]}
    f3 = 1 - p_by_hand(0.15, 0.7, 1 / 300, 630)
    s2 = 1 - p_by_hand(0.3, 0.5, 1 / 900, 4200)
    assert got["F-3"] == pytest.approx(f3, abs=1e-4)
    assert got["S-2"] == pytest.approx(s2, abs=1e-4)
    ids = [s["id"] for s in doc["stalls"]]
    assert ids.index("S-2") < ids.index("F-3")  # at eta 0 it was the other way round
    assert doc["t_arrival"] == T + 600


def test_free_radius_limit_and_ties_by_distance():
    table = free_table()
    base = {"lat": [str(LAT0)], "lon": [str(LON0)]}
    doc = rank_free(table, parse_free_query({**base, "radius_m": ["25"]}), T)
    assert [s["id"] for s in doc["stalls"]] == ["S-2", "S-1"]
    doc = rank_free(table, parse_free_query({**base, "radius_m": ["500"], "limit": ["2"]}), T)
    assert [s["id"] for s in doc["stalls"]] == ["S-6", "S-4"] and doc["in_radius"] == 6
    # equal beliefs (never observed): the nearer first
    geom = MapGeometry.from_stall_map(stall_map([30, 10, 20]))
    t2 = BeliefTable(geom, model_for)
    doc = rank_free(t2, parse_free_query(base), T)
    assert [s["id"] for s in doc["stalls"]] == ["S-002", "S-003", "S-001"]
    # an empty map answers with nothing
    empty = BeliefTable(MapGeometry.from_stall_map(None), model_for)
    assert rank_free(empty, parse_free_query(base), T)["stalls"] == []


@pytest.mark.parametrize(
    "params, why",
    [
        ({"lon": ["1"]}, "lat is required"),
        ({"lat": ["nan"], "lon": ["1"]}, "lat must be a number"),
        ({"lat": ["inf"], "lon": ["1"]}, "lat must be a number"),
        ({"lat": ["1e400"], "lon": ["1"]}, "lat must be a number"),
        ({"lat": ["91"], "lon": ["1"]}, "lat must be in"),
        ({"lat": ["1"], "lon": ["-181"]}, "lon must be in"),
        ({"lat": ["1"], "lon": ["x"]}, "lon must be a number"),
        ({"lat": ["1"], "lon": ["1"], "radius_m": ["0"]}, "radius_m must be > 0"),
        ({"lat": ["1"], "lon": ["1"], "radius_m": [str(MAX_RADIUS_M + 1)]}, "radius_m must be in"),
        ({"lat": ["1"], "lon": ["1"], "eta_s": ["-1"]}, "eta_s must be in"),
        ({"lat": ["1"], "lon": ["1"], "limit": ["0"]}, "limit must be in"),
        ({"lat": ["1"], "lon": ["1"], "limit": [str(MAX_LIMIT + 1)]}, "limit must be in"),
        ({"lat": ["1"], "lon": ["1"], "limit": ["2.5"]}, "whole number"),
        ({"lat": ["1"], "lon": ["1"], "radius": ["5"]}, "unknown parameter 'radius'"),
        ({"lat": ["1", "2"], "lon": ["1"]}, "lat is given 2 times"),
        ({"lat": ["1" * 40], "lon": ["1"]}, "lat must be a number"),
    ],
)
def test_free_query_refuses_bad_parameters(params, why):
    with pytest.raises(QueryError, match=why):
        parse_free_query(params)


def test_free_query_defaults():
    q = parse_free_query({"lat": ["42.5"], "lon": ["-83"]})
    assert (q.lat, q.lon, q.radius_m, q.eta_s, q.limit) == (42.5, -83.0, 300.0, 0.0, 10)


def test_map_time_and_cursor_parameters():
    assert parse_map_time({}) is None
    assert parse_map_time({"t": ["1715695200.5"]}) == 1715695200.5
    for bad in ("1e300", "-1", "nan", "soon"):
        with pytest.raises(QueryError, match="^t must be"):
            parse_map_time({"t": [bad]})
    with pytest.raises(QueryError, match="unknown parameter"):
        parse_map_time({"x": ["1"]})
    assert parse_view_params({}) is None and parse_view_params({"since": [""]}) is None
    assert parse_view_params({"since": ["0a1b-2.17"]}) == "0a1b-2.17"
    for bad in ("17", "ab-1.x", "<script>", "a" * 70 + "-1.1"):
        with pytest.raises(QueryError, match="since must be a cursor"):
            parse_view_params({"since": [bad]})
