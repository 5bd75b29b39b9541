"""The DBC catalog cache (agent.car.radar.dbc_cache): a profile read from a cached catalog
decodes what the profile built from cantools' parse decodes, on the project's DBC and on
the three opendbc DBCs; a changed DBC misses the cache; a damaged, foreign or unwritable
cache is no error; and the vehicle file's errors are the same, cache or not."""

from __future__ import annotations

import json
import shutil
from dataclasses import fields
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from agent.car.io.canlog import read_can_log
from agent.car.radar import dbc_cache
from agent.car.radar.bitfields import MessageLayout
from agent.car.radar.dbc_cache import cache_dir, catalog_key, load_catalog, load_dbc
from agent.car.radar.dbc_catalog import catalog_from_database, catalog_from_json
from agent.car.radar.decoder import BusDecoders
from agent.car.radar.detections import Detections
from agent.car.radar.profile import default_dbc_path, load_radars
from agent.lab.sim.scenes import SceneOptions
from agent.lab.sim.trip import simulate_to_dir
from agent.model.errors import InputError, SkipCounter
from agent.model.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parents[1]
OPENDBC = ROOT / "tests" / "data" / "opendbc"
EXAMPLES = ROOT / "docs" / "vehicles"
VENDORS = {
    "toyota-track-a.toml": "toyota_adas.dbc",
    "delphi-esr.toml": "ESR.dbc",
    "mando-corner.toml": "hyundai_kia_mando_corner_radar.dbc",
}
DBCS = [default_dbc_path(), *(OPENDBC / d for d in VENDORS.values())]


@pytest.fixture
def cache_home(tmp_path, monkeypatch) -> Path:
    """An empty cache of this test's own."""
    home = tmp_path / "xdg"
    monkeypatch.setenv("XDG_CACHE_HOME", str(home))
    return home


def _entries(home: Path) -> list[Path]:
    return sorted((home / "parkagent" / "dbc").glob("*.json"))


def _no_parse(path, data):
    raise AssertionError(f"{path} parsed: the cache was not used")


@pytest.fixture(scope="module")
def trips(tmp_path_factory) -> dict[str, Path]:
    """The shipped Continental trip, and the pilot scene through each vendor's DBC."""
    base = tmp_path_factory.mktemp("trips")
    out = {"conti": ROOT / "replay_logs" / "pilot"}
    for name, dbc in VENDORS.items():
        files = base / f"files-{name}"
        files.mkdir()
        shutil.copyfile(EXAMPLES / name, files / name)
        shutil.copyfile(OPENDBC / dbc, files / dbc)
        simulate_to_dir("pilot", base / name, SceneOptions(seed=1), vehicle_file=files / name)
        out[name] = base / name
    return out


def _decode(trip: Path) -> tuple[Detections, int]:
    veh = load_vehicle(trip / "vehicle.toml")
    batch = next(read_can_log(trip / "radar.log", SkipCounter(), chunk_frames=10**7, fast=True))
    dec = BusDecoders(load_radars(veh.radar, veh.sensors))
    got = Detections.concat([dec.push(batch), dec.flush()])
    return got, dec.skips.total()


def _cantools_catalog(path):
    return catalog_from_database(load_dbc(path))


@pytest.mark.parametrize("name", ["conti", *VENDORS])
def test_the_cached_profile_decodes_what_the_cantools_one_does(trips, cache_home, name):
    with mock.patch("agent.car.radar.profile.load_catalog", _cantools_catalog):
        want, want_skips = _decode(trips[name])
    assert _entries(cache_home) == []  # the reference did not touch the cache
    _decode(trips[name])  # fills the cache
    assert len(_entries(cache_home)) == 1
    with mock.patch.object(dbc_cache, "parse_dbc", _no_parse):
        got, skips = _decode(trips[name])
    assert len(want) > 1000 and skips == want_skips
    for f in fields(Detections):
        a, b = getattr(want, f.name), getattr(got, f.name)
        if a is None:
            assert b is None, f.name
        else:
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), f.name


@pytest.mark.parametrize("dbc", DBCS, ids=lambda p: p.name)
def test_a_cached_catalog_is_cantools_message_for_message(dbc, cache_home):
    db = load_dbc(dbc)
    load_catalog(dbc)
    with mock.patch.object(dbc_cache, "parse_dbc", _no_parse):
        cat = load_catalog(dbc)
    assert [m.name for m in cat.messages] == [m.name for m in db.messages]
    checked = 0
    for msg, ours in zip(db.messages, cat.messages, strict=True):
        assert (ours.frame_id, ours.extended, ours.length) == (
            msg.frame_id,
            msg.is_extended_frame,
            msg.length,
        )
        assert ours.layout() == MessageLayout.from_message(msg)
        checked += len(ours.fields)
        # cantools' look-up by id, which the Continental profile falls back on
        try:
            theirs = db.get_message_by_frame_id(msg.frame_id).name
        except KeyError:
            theirs = None
        found = cat.by_frame_id(msg.frame_id)
        assert (found and found.name) == theirs
    assert checked > 20


def test_a_catalog_survives_json_exactly():
    cat = catalog_from_database(load_dbc(OPENDBC / "ESR.dbc"))
    again = catalog_from_json(json.loads(json.dumps(dbc_cache.dbc_catalog.catalog_to_json(cat))))
    assert again == cat
    assert sum(len(m.fields) for m in cat.messages) > 500
    assert {f.scale for m in cat.messages for f in m.fields} > {1.0, 0.0625, 0.5}


def test_signals_written_alike_share_one_bitfield():
    cat = catalog_from_database(load_dbc(OPENDBC / "ESR.dbc"))
    doc = dbc_cache.dbc_catalog.catalog_to_json(cat)
    again = catalog_from_json(json.loads(json.dumps(doc)))
    assert again == cat
    t1, t2 = (again.by_name[f"Target{i}"] for i in (1, 2))
    assert t1.fields and all(a is b for a, b in zip(t1.fields, t2.fields, strict=True))
    assert len({id(f) for m in again.messages for f in m.fields}) < 200  # of 868
    # Only what is written alike: -0.0 and 0.0 (equal as numbers) stay two fields.
    sig = doc[0][5][0]
    neg = [[*m[:5], [[*sig[:6], -0.0, *sig[7:]], [*sig[:6], 0.0, *sig[7:]]]] for m in doc[:1]]
    a, b = catalog_from_json(neg).messages[0].fields
    assert a == b and a is not b and str(a.offset) == "-0.0"


def test_a_changed_dbc_misses_the_cache(tmp_path, cache_home):
    dbc = tmp_path / "radar.dbc"
    text = default_dbc_path().read_bytes()
    dbc.write_bytes(text)
    first = load_catalog(dbc)
    scale = b"SG_ DistLong : 15|13@0+ (0.2,-500)"  # in Obj_1_General (and Cluster_1_General)
    assert scale in text
    dbc.write_bytes(text.replace(scale, scale.replace(b"0.2,", b"0.3,")))  # one byte each
    assert catalog_key(dbc.read_bytes()) != catalog_key(text)
    second = load_catalog(dbc)
    assert len(_entries(cache_home)) == 2
    assert first.by_name["Obj_1_General_S0"].layout()["DistLong"].scale == 0.2
    assert second.by_name["Obj_1_General_S0"].layout()["DistLong"].scale == 0.3


@pytest.mark.parametrize(
    "damage",
    [
        b"",
        b'{"format": "parkagent-dbc-catalog/1", "key": ',  # cut short
        b"\xff\xfe not utf-8",
        b"[1, 2, 3]",
        b"[" * 100_000,  # too deep for the parser
        "foreign format",
        "other key",
        "bad signal length",
        "string for an id",
    ],
)
def test_a_damaged_cache_file_is_ignored_and_rewritten(cache_home, damage):
    dbc = default_dbc_path()
    good = load_catalog(dbc)
    (entry,) = _entries(cache_home)
    doc = json.loads(entry.read_bytes())
    if damage == "foreign format":
        doc["format"] = "parkagent-dbc-catalog/0"
    elif damage == "other key":
        doc["key"] = "0" * 64
    elif damage == "bad signal length":
        doc["messages"][0][5][0][2] = 65
    elif damage == "string for an id":
        doc["messages"][0][1] = "1546"
    entry.write_bytes(json.dumps(doc).encode() if isinstance(damage, str) else damage)
    with mock.patch.object(dbc_cache, "parse_dbc", wraps=dbc_cache.parse_dbc) as parse:
        again = load_catalog(dbc)
    assert parse.call_count == 1  # the damaged file was not believed
    assert again == good
    with mock.patch.object(dbc_cache, "parse_dbc", _no_parse):
        assert load_catalog(dbc) == good  # and it was written anew


def test_an_unwritable_cache_is_no_cache_and_no_error(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker / "cache"))  # mkdir fails
    with mock.patch.object(dbc_cache, "parse_dbc", wraps=dbc_cache.parse_dbc) as parse:
        a = load_catalog(default_dbc_path())
        b = load_catalog(default_dbc_path())
    assert parse.call_count == 2 and a == b
    assert blocker.read_text() == "not a directory"


def test_the_cache_is_under_xdg_cache_home_else_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert cache_dir() == tmp_path / "x" / "parkagent" / "dbc"
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    for value in ("", "relative/dir"):  # the XDG spec: ignored
        monkeypatch.setenv("XDG_CACHE_HOME", value)
        assert cache_dir() == tmp_path / "home" / ".cache" / "parkagent" / "dbc"


def _vehicle(tmp_path: Path, replace: tuple[str, str]) -> Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    text = (EXAMPLES / "toyota-track-a.toml").read_text()
    assert replace[0] in text
    shutil.copyfile(OPENDBC / "toyota_adas.dbc", tmp_path / "toyota_adas.dbc")
    path = tmp_path / "vehicle.toml"
    path.write_text(text.replace(*replace))
    return path


@pytest.mark.parametrize(
    "replace, says",
    [
        (('"TRACK_A_\\\\d+"', '["TRACK_A_0", "TRACK_Q_1"]'), "object_messages not in"),
        (('valid_signal = "VALID"', 'valid_signal = "VALIDITY"'), "lacks signal(s) VALIDITY"),
        (('prob_exist_signal = "SCORE"', 'prob_exist_signal = "SCOR"'), "lacks signal SCOR"),
    ],
)
def test_a_dbc_without_the_named_message_or_signal_says_so_cache_or_not(
    tmp_path, cache_home, replace, says
):
    path = _vehicle(tmp_path / "car", replace)
    v = load_vehicle(path)
    errors = []
    for _ in range(2):  # cold, then warm
        with pytest.raises(InputError) as e:
            load_radars(v.radar, v.sensors)
        errors.append(str(e.value))
    assert len(_entries(cache_home)) == 1  # the second load was the cache's
    assert errors[0] == errors[1] and says in errors[0]
    if says.startswith("object_messages"):
        assert errors[0].startswith(f"{path}: [radar]")  # the vehicle file's path
    else:
        assert errors[0].startswith(str(tmp_path / "car" / "toyota_adas.dbc"))
