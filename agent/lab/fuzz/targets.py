"""The fuzz targets: one per parser or decoder that outsiders' bytes reach.

A target is a strategy (what to feed) and a check (feed it, and check what can be checked
beyond "no exception": the two candump readers agree, the NMEA parser counted no
internal error, the fusion processed every message it accepted). A check may raise
``InputError`` (the project's own error: allowed); anything else is a defect.
"""

from __future__ import annotations

import gzip
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
from hypothesis import strategies as st

from agent.backend.ingest import KINDS, Ingestor, SpoolReader
from agent.backend.store import FusionStore
from agent.car.can_frames import FD_LENGTHS, FrameBatch
from agent.car.config import parse_config
from agent.car.driver import Driver
from agent.car.geo.pose import PoseTrack
from agent.car.gps.nmea import R_INTERNAL, NmeaParser
from agent.car.interfaces.gpsd import decode_reports, tpv_to_fixes
from agent.car.io.canlog import read_can_log
from agent.car.io.nmealog import read_nmea_log
from agent.car.pipeline import Pipeline
from agent.car.radar.dbc_cache import load_catalog
from agent.car.radar.decoder import RadarDecoder
from agent.car.radar.detections import Detections
from agent.car.radar.profile import default_dbc_path, load_profile, load_radars
from agent.car.segmenter import Segmenter
from agent.car.sinks.ownmap import OwnMapSink
from agent.car.sinks.spool import last_spooled_seq, read_spool
from agent.lab.evaluate import evaluate_messages
from agent.lab.fuzz import seeds
from agent.lab.fuzz import strategies as fs
from agent.lab.truth import parse_truth
from agent.model.auth import sign
from agent.model.belief import BeliefMap, Markov, Measurement, StallModel
from agent.model.bounds import parse_toml
from agent.model.calibration import Calibration, parse_calibration
from agent.model.errors import SkipCounter
from agent.model.messages import iter_messages, validate_message
from agent.model.projection import UtmProjection
from agent.model.stallmap import parse_stall_map
from agent.model.vehicle import RadarProfileConfig, parse_vehicle


class Defect(AssertionError):
    """A target's own check failed."""


def expect(cond: bool, what: str) -> None:
    if not cond:
        raise Defect(what)


@dataclass(frozen=True)
class Target:
    name: str
    about: str
    strategy: Callable[[], st.SearchStrategy]
    check: Callable[[object], None]


_counter = itertools.count()


def _file(suffix: str, data: bytes) -> Path:
    """A fresh file for one input (names never repeat: no cache sees an old one)."""
    d = seeds.workdir() / "inputs"
    d.mkdir(exist_ok=True)
    p = d / f"in-{next(_counter)}{suffix}"
    p.write_bytes(data)
    return p


def _done(p: Path) -> None:
    p.unlink(missing_ok=True)


# ------------------------------------------------------------------------------ CAN logs


def _frames(batches) -> list[tuple]:
    out = []
    for b in batches:
        expect(len(b.t) == len(b.can_id) == len(b.dlc) == b.data.shape[0], "ragged batch")
        expect(bool((b.dlc <= b.data.shape[1]).all()), "dlc beyond the data")
        expect(bool((b.dlc[~b.fd] <= 8).all()), "a classic frame's dlc > 8")
        expect(bool(np.isin(b.dlc[b.fd], FD_LENGTHS).all()), "a CAN FD length that is none")
        for i in range(len(b)):
            out.append((float(b.t[i]), int(b.can_id[i]), int(b.dlc[i]), bytes(b.data[i])))
    return out


def _candump_strategy():
    lines = seeds.candump_text().splitlines()
    text = fs.mutated_lines(lines).map(lambda ls: b"\n".join(ls) + b"\n")
    return st.one_of(
        text,
        fs.mutated([seeds.candump_text()]),
        st.tuples(text, st.just("gz")),
    )


def check_candump(data) -> None:
    """Both readers of candump text (python-can's behind the line filter, and numpy's):
    the same frames and the same skip counts, whatever the bytes."""
    if isinstance(data, tuple):  # compressed, then damaged: readers may stop apart
        raw = fs.apply_ops(gzip.compress(data[0], mtime=0), [("flip", 0.7, 3)])
        p = _file(".log.gz", raw)
        try:
            for fast in (False, True):
                _frames(read_can_log(p, SkipCounter(), fast=fast))
        finally:
            _done(p)
        return
    p = _file(".log", data)
    try:
        got = []
        for fast in (False, True):
            s = SkipCounter()
            got.append((_frames(read_can_log(p, s, fast=fast, chunk_frames=97)), s.as_dict()))
    finally:
        _done(p)
    (f0, s0), (f1, s1) = got
    expect(s0 == s1, f"the candump readers count differently: {s0} != {s1}")
    expect(f0 == f1, f"the candump readers read different frames ({len(f0)}, {len(f1)})")
    expect(all(math.isfinite(f[0]) for f in f0), "a non-finite frame time")


def _log_check(suffix: str):
    def check(data: bytes) -> None:
        p = _file(suffix, data)
        try:
            frames = _frames(read_can_log(p, SkipCounter()))
        finally:
            _done(p)
        expect(len(frames) <= max(1, len(data)), "more frames than bytes")

    return check


# ------------------------------------------------------------------------------ radar


def _radar_strategy(profile: str):
    fr = seeds.radar_frames(profile)
    ids = sorted({f[1] for f in fr}) + [0x7FF, 0x60A | 0x80000000, 0]
    real = st.lists(st.sampled_from(fr), max_size=40)
    made = st.lists(
        st.tuples(
            st.floats(0, 2e9, allow_nan=False),
            st.sampled_from(ids),
            st.binary(max_size=8),
        ),
        max_size=40,
    )
    times = st.sampled_from(["keep", "sorted", "jumps", "same"])
    batch = st.tuples(st.one_of(real, made, st.tuples(real, made).map(lambda x: x[0] + x[1])))
    return st.tuples(
        st.lists(batch.map(lambda b: b[0]), min_size=1, max_size=4),
        times,
        st.lists(st.tuples(st.integers(0, 39), st.integers(0, 7), st.integers(0, 7)), max_size=6),
    )


def _radar_check(profile: str):
    def check(data) -> None:
        batches, times, flips = data
        dec = RadarDecoder(seeds.profiles()[profile])
        outs = []
        t_last = seeds.T0
        for frames in batches:
            rows = [list(f) for f in frames]
            for i, byte, bit in flips:  # bit errors in the payloads
                if i < len(rows) and byte < len(rows[i][2]):
                    b = bytearray(rows[i][2])
                    b[byte] ^= 1 << bit
                    rows[i][2] = bytes(b)
            ts = [r[0] for r in rows]
            if times == "sorted":
                ts = sorted(ts)
            elif times == "jumps":
                ts = [t_last + (1e6 if i % 3 == 1 else -5.0) * i for i in range(len(rows))]
            elif times == "same":
                ts = [t_last] * len(rows)
            if ts:
                t_last = max(ts)
            b = FrameBatch.from_lists(ts, [r[1] for r in rows], [r[2] for r in rows])
            outs.append(dec.push(b))
        outs.append(dec.flush())
        det = Detections.concat(outs)
        for name in ("dist_long_m", "dist_lat_m", "t"):
            a = np.asarray(getattr(det, name))
            expect(bool(np.isfinite(a).all()), f"a non-finite {name} from the decoder")

    return check


# ------------------------------------------------------------------------------ GPS


def _nmea_strategy():
    lines = [ln.encode() for ln in seeds.nmea_lines()]
    return fs.mutated_lines(lines, max_ops=10)


def check_nmea(lines: list[bytes]) -> None:
    """The parser, the log reader (bytes, not UTF-8 maybe) and the pose track after it."""
    p = NmeaParser()
    text = [ln.decode("utf-8", "replace") for ln in lines]
    fixes = [p.feed(text[: len(text) // 2]), p.feed(text[len(text) // 2 :]), p.flush()]
    expect(R_INTERNAL not in p.skips.counts, f"NMEA parser internal error: {p.skips.examples}")
    g = NmeaParser(fast=False)  # the general path: the fast one must give the same, bit for bit
    ref = [g.feed(text[: len(text) // 2]), g.feed(text[len(text) // 2 :]), g.flush()]
    expect(
        all(
            np.asarray(getattr(a, c)).tobytes() == np.asarray(getattr(b, c)).tobytes()
            for a, b in zip(fixes, ref, strict=True)
            for c in a.__dataclass_fields__
        )
        and (p.skips.counts, p.skips.examples, p.ignored)
        == (g.skips.counts, g.skips.examples, g.ignored),
        "the NMEA parser's fast and general paths differ",
    )
    f = _file(".nmea", b"\n".join(lines))
    try:
        s = SkipCounter()
        whole = read_nmea_log(f, s)
    finally:
        _done(f)
    expect(R_INTERNAL not in s.counts, "NMEA log reader internal error")
    expect(len(whole) == sum(len(x) for x in fixes), "the log reader and the parser differ")
    _track(whole, PoseTrack, Segmenter)


def _track(fixes, PoseTrack, Segmenter) -> None:  # noqa: N803 - the classes, imported late
    if not len(fixes):
        return
    expect(bool(np.isfinite(fixes.t_utc).all()), "a fix without a finite time")
    expect(bool((np.abs(fixes.lat_deg) <= 90).all()), "a latitude beyond 90")
    track = PoseTrack()
    seg = Segmenter()
    for part in (slice(0, len(fixes) // 2), slice(len(fixes) // 2, None)):
        poses = track.extend(fixes.take(part))
        seg.push_poses(poses)
    for s in seg.close():
        expect(len(s.poses) >= 2, "a segment of fewer than 2 poses")


def _gpsd_strategy():
    return st.one_of(
        fs.mutated_lines(list(seeds.GPSD_LINES)),
        st.lists(fs.values().map(_json), max_size=5),
        st.lists(st.builds(_tpv, fs.field_edits(_TPV_PATHS)), max_size=5),
    )


_TPV_PATHS = [("class",), ("mode",), ("time",), ("lat",), ("lon",), ("speed",), ("track",)]


def _tpv(edits) -> bytes:
    import json

    base = json.loads(seeds.GPSD_LINES[1])
    return _json(fs.apply_edits(base, edits))


def _json(v) -> bytes:
    import json

    try:
        return json.dumps(v, default=repr).encode()
    except (ValueError, TypeError):
        return b"{}"


def check_gpsd(lines: list[bytes]) -> None:
    reports, bad = decode_reports(lines)
    expect(len(reports) + bad <= len(lines), "more reports than lines")
    fixes = tpv_to_fixes(reports, [seeds.T0 + i for i in range(len(reports))])
    _track(fixes, PoseTrack, Segmenter)


# ------------------------------------------------------------------------------ files


def check_vehicle(text: bytes) -> None:
    from unittest import mock

    _shipped_dbc(None)  # loaded before the patch below
    v = parse_vehicle(text.decode("utf-8", "replace"), "vehicle.toml")
    # The profile's options come from the vehicle file; its DBC path would read any file:
    # the shipped DBC's catalog stands in, loaded once.
    cfg = RadarProfileConfig(v.radar.name, None, v.radar.options)
    with mock.patch("agent.car.radar.profile.load_catalog", _shipped_dbc):
        load_profile(cfg, [s.id for s in v.sensors])


def _shipped_dbc(path):
    if "dbc" not in _CAR:
        _CAR["dbc"] = load_catalog(default_dbc_path())  # this module's name: never the patch
    return _CAR["dbc"]


def check_config(text: bytes) -> None:
    parse_config(parse_toml(text.decode("utf-8", "replace"), "agent.toml"), "agent.toml")


def _json_file_strategy(seed: str, paths: list[tuple]):
    import json

    return st.one_of(
        fs.mutated([seed.encode()], max_ops=8),
        fs.json_edited(json.loads(seed), paths),
        fs.values().map(_json),
    )


def _toml_strategy(seed: str):
    return st.one_of(fs.mutated([seed.encode()], max_ops=8), fs.toml_edited(seed))


_MAP_PATHS = [("type",), ("features",)] + [
    p
    for i in range(5)
    for p in [
        ("features", i),
        ("features", i, "type"),
        ("features", i, "id"),
        ("features", i, "properties"),
        ("features", i, "properties", "id"),
        ("features", i, "properties", "kind"),
        ("features", i, "properties", "orientation"),
        ("features", i, "geometry"),
        ("features", i, "geometry", "type"),
        ("features", i, "geometry", "coordinates"),
        ("features", i, "geometry", "coordinates", 0),
        *[("features", i, "geometry", "coordinates", 0, j) for j in range(5)],
        *[("features", i, "geometry", "coordinates", 0, j, k) for j in range(5) for k in (0, 1)],
    ]
]
_TRUTH_PATHS = [
    ("stalls",),
    ("stalls", 0),
    ("stalls", 0, "id"),
    ("stalls", 1, "occupied"),
    ("intervals",),
    ("intervals", 0),
    ("intervals", 0, "id"),
    ("intervals", 0, "occupied"),
    ("intervals", 0, "occupied", 0),
    ("intervals", 0, "occupied", 0, 1),
    ("passed",),
    ("passed", 0),
]


def check_stall_map(text: bytes) -> None:
    s = SkipCounter()
    m = parse_stall_map(text.decode("utf-8", "replace"), "map.geojson", s)
    if len(m):
        ring = m.polygons_lonlat[0]
        proj = UtmProjection.for_point(float(ring[0, 1]), float(ring[0, 0]))
        utm = m.to_utm(proj)
        expect(len(utm) == len(m), "stalls lost in the projection")


def check_truth(text: bytes) -> None:
    t = parse_truth(text.decode("utf-8", "replace"), "truth.json")
    for sid in list(t.occupied)[:5] + list(t.intervals)[:5]:
        t.occupied_at(sid, seeds.T0, seeds.T0 + 30.0)
        t.occupied_at(sid, seeds.T0, seeds.T0)


# ------------------------------------------------------------------------------ messages


_PATHS = [
    ("schema",),
    ("vehicle_id",),
    ("seq",),
    ("segment",),
    ("segment", "t_start"),
    ("segment", "t_end"),
    ("segment", "id"),
    ("segment", "points"),
    ("stalls",),
    ("stalls", 0),
    ("stalls", 0, "id"),
    ("stalls", 0, "occupied"),
    ("stalls", 1, "p_occupied"),
    ("gaps",),
    ("gaps", 0, "start"),
    ("gaps", 0, "length_m"),
    ("clusters",),
    ("clusters", 0, "center"),
    ("hmac",),
    ("extra",),
]


def _message_strategy():
    """Messages as bytes: edited (and signed again, so that the edits get past the HMAC
    and reach what comes after it), then maybe byte-mutated; a stream of a few."""
    edited = st.builds(
        lambda seq, edits, resign: _wire(fs.apply_edits(seeds.message(seq), edits), resign),
        st.integers(1, 5),
        fs.field_edits(_PATHS),
        st.booleans(),
    )
    one = st.one_of(edited, fs.mutated([seeds.message_stream(1)], max_ops=4))
    jsonl = st.lists(
        st.builds(lambda e: _json(fs.apply_edits(seeds.message(), e)), fs.field_edits(_PATHS)),
        min_size=1,
        max_size=3,
    ).map(lambda ls: b"\n".join(ls) + b"\n")  # JSON's numbers: any size, NaN
    return st.one_of(st.lists(one, min_size=1, max_size=4).map(b"".join), jsonl)


def _wire(msg: dict, resign: bool) -> bytes:
    try:
        if resign:
            msg = sign(msg, seeds.KEY)
    except ValueError:
        pass  # no canonical form: sent as it is
    try:
        return msgpack.packb(msg, use_bin_type=True)
    except (ValueError, OverflowError, TypeError):
        return msgpack.packb(seeds.message(9), use_bin_type=True)


def _jsonl(data: bytes) -> bytes:
    out = []
    for start, end in __import__("agent.model.bounds", fromlist=["x"]).frame_records(data)[0]:
        try:
            out.append(_json(msgpack.unpackb(data[start:end], strict_map_key=False)))
        except Exception:  # noqa: BLE001 - a seed we could not turn into JSON
            out.append(data[start:end])
    return b"\n".join(out) + b"\n"


def check_messages(data: bytes) -> None:
    """The message reader (msgpack and JSON Lines), the check, and the evaluation of what
    passes it."""
    truth = parse_truth(seeds.TRUTH_JSON)
    for form in (data, _jsonl(data)) if data[:1] != b"{" else (data,):
        s = SkipCounter()
        msgs = list(iter_messages(form, "m", s))
        expect(all(isinstance(m, dict) for m in msgs), "a message that is not a map")
        valid = [m for m in msgs if validate_message(m) is None]
        evaluate_messages(valid, truth, {"P-001": "perpendicular"})


@dataclass
class _Fusion:
    store: object
    ingestor: object
    spool_dir: Path


_FUSION: list[_Fusion] = []


def _fusion() -> _Fusion:
    """One fusion store for the whole run (a fresh one would cost a schema each input);
    the seq counter below keeps inputs apart."""
    if not _FUSION:
        store = FusionStore(seeds.workdir() / "fusion.sqlite")
        store.conn.execute("PRAGMA synchronous = OFF")  # durability is not under test
        model = StallModel(Measurement(0.1, 0.2), Markov.from_turnover(0.5, 1.0))
        ing = Ingestor(
            store,
            {seeds.VEHICLE_ID: seeds.KEY},
            BeliefMap(lambda sid: model),
            {"P-001", "P-002"},
            clock=lambda: seeds.T0 + 3600.0,
        )
        spool = seeds.workdir() / "fusion-spool"
        spool.mkdir(exist_ok=True)
        _FUSION.append(_Fusion(store, ing, spool))
    return _FUSION[0]


def check_ingest(data: bytes) -> None:
    """The fusion service's ingest of one datagram and of a spool file, as received."""
    f = _fusion()
    ing = f.ingestor
    before = ing.failures
    with f.store.transaction():
        v = ing.submit(data, "udp")
    expect(v.kind in KINDS, f"verdict {v.kind!r}")
    p = f.spool_dir / f"spool-{next(_counter):012d}.msgpack"
    p.write_bytes(data)
    try:
        with f.store.transaction():
            SpoolReader([f.spool_dir], settle_s=0.0, batch=50).scan(ing, now=p.stat().st_mtime + 1)
    finally:
        p.unlink()
    expect(ing.failures == before, f"a message the fusion could not process: {ing.last_failure}")


def check_spool(data: bytes) -> None:
    """The car's spool readers and its own map rebuilt from the spool."""
    d = seeds.workdir() / f"spool-{next(_counter)}"
    d.mkdir()
    p = d / "spool-000000000001.msgpack"
    p.write_bytes(data)
    try:
        s = SkipCounter()
        msgs = read_spool(d, s)
        last_spooled_seq(d, SkipCounter())
        own = OwnMapSink(d / "own.geojson", _calibration(Calibration))
        own.restore(msgs)
    finally:
        for q in d.iterdir():
            q.unlink()
        d.rmdir()


_CAL: list = []


def _calibration(Calibration):  # noqa: N803
    if not _CAL:
        _CAL.append(
            parse_calibration(
                {
                    "schema": "parkagent.calibration/1",
                    "kinds": {"perpendicular": {"type1": 0.05, "type2": 0.05}},
                },
                "fuzz",
            )
        )
    return _CAL[0]


# ------------------------------------------------------------------------------ the car


def _pipeline_strategy():
    lines = seeds.candump_text().splitlines()[:19]
    gps = [ln.encode() for ln in seeds.nmea_lines()[:24]]
    return st.tuples(fs.mutated_lines(lines, max_ops=4), fs.mutated_lines(gps, max_ops=4))


def check_pipeline(data) -> None:
    """Radar frames and NMEA, both damaged, through the car's whole pipeline (decoder,
    clock, poses, segmenter, detection, messages): every message it emits is one the
    fusion takes (validate_message)."""
    can_lines, gps_lines = data
    p = _file(".log", b"\n".join(can_lines) + b"\n")
    try:
        batches = list(read_can_log(p, SkipCounter(), fast=True))
    finally:
        _done(p)
    from unittest import mock

    if "radars" not in _CAR:  # the vehicle's: loading its DBC costs 0.3 s an input
        _CAR["radars"] = load_radars(_vehicle().radar, _vehicle().sensors)
    radars = _CAR["radars"]
    with mock.patch("agent.car.pipeline.load_radars", lambda cfg, sensors: radars):
        pipe = Pipeline(_vehicle(), _stall_map())

    driver = Driver(pipe.front)
    msgs = []
    half = len(gps_lines) // 2
    msgs += pipe.process(driver.nmea([g.decode("utf-8", "replace") for g in gps_lines[:half]]))
    for b in batches:
        msgs += pipe.process(driver.frames(b))
    msgs += pipe.process(driver.nmea([g.decode("utf-8", "replace") for g in gps_lines[half:]]))
    msgs += pipe.process(driver.close())
    for m in msgs:
        why = validate_message(m)
        expect(why is None, f"the car emitted a message the fusion refuses: {why}")


_CAR: dict = {}


def _vehicle():
    if "vehicle" not in _CAR:
        _CAR["vehicle"] = parse_vehicle(seeds.VEHICLE_TOML, "vehicle.toml")
    return _CAR["vehicle"]


def _stall_map():
    if "map" not in _CAR:
        _CAR["map"] = parse_stall_map(seeds.stall_map_text(), "map.geojson", SkipCounter())
    return _CAR["map"]


# ------------------------------------------------------------------------------ the list


def _targets() -> list[Target]:
    return [
        Target("candump", "candump -L text: both readers", _candump_strategy, check_candump),
        Target(
            "asc", ".asc through python-can", lambda: fs.mutated([seeds.log_file("asc")]),
            _log_check(".asc"),
        ),
        Target(
            "blf", ".blf through python-can", lambda: fs.mutated([seeds.log_file("blf")]),
            _log_check(".blf"),
        ),
        Target(
            "trc", ".trc through python-can", lambda: fs.mutated([seeds.log_file("trc")]),
            _log_check(".trc"),
        ),
        Target(
            "radar-conti", "the radar decoder, Conti ARS/SRR profile",
            lambda: _radar_strategy("conti"), _radar_check("conti"),
        ),
        Target(
            "radar-generic", "the radar decoder, generic DBC profile",
            lambda: _radar_strategy("generic"), _radar_check("generic"),
        ),
        Target("nmea", "NMEA lines, the log reader, the pose track", _nmea_strategy, check_nmea),
        Target("gpsd", "gpsd JSON reports", _gpsd_strategy, check_gpsd),
        Target(
            "vehicle", "the vehicle file (TOML) and its radar profile",
            lambda: _toml_strategy(seeds.VEHICLE_TOML), check_vehicle,
        ),
        Target(
            "config", "the agent's config file (TOML)",
            lambda: _toml_strategy(seeds.CONFIG_TOML), check_config,
        ),
        Target(
            "stallmap", "the GeoJSON stall map",
            lambda: _json_file_strategy(seeds.stall_map_text(), _MAP_PATHS), check_stall_map,
        ),
        Target(
            "truth", "truth.json",
            lambda: _json_file_strategy(seeds.TRUTH_JSON, _TRUTH_PATHS), check_truth,
        ),
        Target(
            "pipeline", "damaged radar and NMEA through the car's whole pipeline",
            _pipeline_strategy, check_pipeline,
        ),
        Target("messages", "messages: msgpack and JSON Lines", _message_strategy, check_messages),
        Target("spool", "the car's spool and own map", _message_strategy, check_spool),
        Target("ingest", "the fusion ingest: datagram and spool", _message_strategy, check_ingest),
    ]  # fmt: skip


TARGETS: dict[str, Target] = {t.name: t for t in _targets()}
