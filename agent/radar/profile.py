"""Radar profiles: which CAN messages carry the object list, and how to read (and write) them.

A profile is chosen by the vehicle file's ``[radar]`` table (docs/formats.md §4). Every key
of that table other than ``profile``, ``dbc`` and ``sensors`` is a profile option.

Profile ``conti-ars-srr`` (the default)
    The Continental ARS408-21 / ARS404 / SRR308-21 object list of docs/formats.md §1,
    read with the project's own DBC (``dbc/conti_ars_srr.dbc``) unless ``dbc`` names another
    one. In another DBC the messages may be named ``Obj_0_Status_S<s>`` (one per sensor) or
    ``Obj_0_Status`` (sensor 0; sensor s at id + 0x10 * s), and the signals ``NofObjects`` or
    ``Obj_NofObjects`` (the naming of Continental's own DBC). A measurement cycle is one
    Obj_0_Status and the Obj_1_General frames that follow it (with Obj_2_Quality and
    Obj_3_Extended joined by object ID). Options:

    - ``cycle_timeout_s`` (default 0.5): a cycle whose next Obj_0_Status has not come this
      long after its own is closed anyway, at the first frame whose time differs from its
      status frame's by more (a sensor that fell silent, a host clock step); its object
      frames that come after that are counted as late and dropped. The sensors cycle at
      about 14 Hz.

Profile ``generic``: any radar that sends one object (track) per CAN frame
    For other vendors' object or track messages (Toyota ``TRACK_A_*``, Delphi ESR
    ``CAN_TX_TRACK_*``...). ``dbc`` is required. Options:

    - ``object_messages``: a list of message names (``["TRACK_A_0", "TRACK_A_1"]``), or one
      string, a regular expression that message names must match in full
      (``"TRACK_A_\\d+"``). Required. The object id of a frame is ``id_signal`` when given,
      else the message's position in this list (its track slot), sorted by CAN id for a regex.
    - position, either ``x_signal`` + ``y_signal`` (m; x forward along the boresight, y
      lateral) or ``range_signal`` (m) + ``azimuth_signal`` (deg, from the boresight).
    - ``y_positive = "left"`` (default) or ``"right"``: the side where the DBC's lateral
      position (or azimuth) is positive; the agent's own frame is left-positive (ISO 8855).
    - optional: ``vx_signal`` + ``vy_signal`` (m/s, same axes), or ``range_rate_signal``
      (m/s, split along the azimuth); ``rcs_signal`` (dBm2); ``id_signal``.
    - optional: ``valid_signal`` with ``valid_values = [1]`` (default) or
      ``invalid_values = [0]``: frames of empty track slots are dropped (not counted as
      skipped: a radar sends them every cycle).
    - which sensor sends a message: ``sensor_of_message = {TRACK_A_0 = 0, ...}``, or
      ``sensor_id_shift = 16`` (the Continental scheme: the listed messages are sensor 0's,
      sensor s sends them at id + shift * s), or nothing when the vehicle has one sensor.
    - ``cycle_gap_s`` (default 0.02): without a status frame a cycle is the burst of one
      sensor's object frames; it ends at the first frame (any id) whose time differs by more
      than this from the sensor's last object frame (radars send the whole list within a
      few ms, every 50 to 70 ms). The cycle's time is the receive time of its first frame.

Example (Toyota radar, one sensor)::

    [radar]
    profile = "generic"
    dbc = "toyota_radar.dbc"
    object_messages = "TRACK_A_\\d+"
    x_signal = "LONG_DIST"
    y_signal = "LAT_DIST"
    y_positive = "right"
    vx_signal = "REL_SPEED"
    valid_signal = "VALID"
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import cantools
import numpy as np

from agent.can_frames import CAN_EFF_FLAG, CAN_EFF_MASK, CAN_SFF_MASK, frame_key
from agent.errors import InputError
from agent.radar.bitfields import MessageLayout
from agent.vehicle import DEFAULT_PROFILE, RadarProfileConfig

CONTI = DEFAULT_PROFILE  # "conti-ars-srr"
GENERIC = "generic"
DBC_NAME = "conti_ars_srr.dbc"

# Kinds of frame a profile's decoder wants (the values are used as array codes).
KIND_STATUS = 0
KIND_GENERAL = 1
KIND_QUALITY = 2
KIND_EXTENDED = 3

CONTI_MESSAGES = {
    KIND_STATUS: ("Obj_0_Status", 0x60A, ("NofObjects", "MeasCounter", "InterfaceVersion")),
    KIND_GENERAL: (
        "Obj_1_General",
        0x60B,
        ("ID", "DistLong", "DistLat", "VrelLong", "VrelLat", "DynProp", "RCS"),
    ),
    KIND_QUALITY: (
        "Obj_2_Quality",
        0x60C,
        (
            "ID",
            "DistLong_rms",
            "DistLat_rms",
            "VrelLong_rms",
            "VrelLat_rms",
            "ArelLong_rms",
            "Orientation_rms",
            "ArelLat_rms",
            "MeasState",
            "ProbOfExist",
        ),
    ),
    KIND_EXTENDED: (
        "Obj_3_Extended",
        0x60D,
        ("ID", "ArelLong", "ArelLat", "Class", "OrientationAngle", "Length", "Width"),
    ),
}
# Signals a decoder cannot do without; the others are optional in a foreign DBC.
_REQUIRED = {
    KIND_STATUS: ("NofObjects",),
    KIND_GENERAL: ("ID", "DistLong", "DistLat"),
    KIND_QUALITY: ("ID",),
    KIND_EXTENDED: ("ID",),
}

# ProbOfExist classes (0 invalid, 1 "<25 %", 2 "<50 %", 3 "<75 %", 4 "<90 %", 5 "<99 %",
# 6 "<99.9 %", 7 "<=100 %") as numbers: the midpoint of each class interval. A class says only
# that the probability lies in [lower, upper); the midpoint is the estimate with the smallest
# worst-case error, where the upper bound would call every class-7 object certain and a
# "<25 %" object 25 % likely. Ordering is kept, so thresholds on it still select classes.
PROB_OF_EXIST_UPPER = np.array([0.0, 0.25, 0.5, 0.75, 0.9, 0.99, 0.999, 1.0])
PROB_OF_EXIST_VALUE = np.concatenate(
    [[0.0], (PROB_OF_EXIST_UPPER[:-1] + PROB_OF_EXIST_UPPER[1:]) / 2]
)  # 0, 0.125, 0.375, 0.625, 0.825, 0.945, 0.9945, 0.9995


def prob_exist_from_class(cls: np.ndarray) -> np.ndarray:
    """ProbOfExist class (0..7) -> probability in [0, 1] (class midpoints, 0 for invalid)."""
    return PROB_OF_EXIST_VALUE[np.clip(np.asarray(cls, np.int64), 0, 7)]


def prob_exist_to_class(p: np.ndarray) -> np.ndarray:
    """Probability -> ProbOfExist class: the class whose interval holds p (0 for p <= 0)."""
    p = np.asarray(p, np.float64)
    cls = np.searchsorted(PROB_OF_EXIST_UPPER[1:-1], p, side="right") + 1
    return np.where(p > 0, cls, 0).astype(np.int64)


# Detections-style names the encoders accept besides the DBC's signal names.
ALIASES = {
    "obj_id": "ID",
    "dist_long_m": "DistLong",
    "dist_lat_m": "DistLat",
    "vrel_long_mps": "VrelLong",
    "vrel_lat_mps": "VrelLat",
    "dyn_prop": "DynProp",
    "rcs_dbsm": "RCS",
}
# Physical defaults for signals the simulator does not give (raw 0 would mean -500 m etc.).
_DEFAULTS = {"VrelLong": 0.0, "VrelLat": 0.0, "DynProp": 1, "RCS": 0.0, "MeasState": 2}


def default_dbc_path() -> Path:
    """The project's DBC: the repo's ``dbc/`` next to the package, else the installed copy."""
    repo = Path(__file__).resolve().parents[2] / "dbc" / DBC_NAME
    if repo.is_file():
        return repo
    return Path(sys.prefix) / "share" / "parkagent" / "dbc" / DBC_NAME


def message_key(msg) -> int:
    """A cantools message's CAN id as a FrameBatch can_id: CAN_EFF_FLAG set for an extended
    (29-bit) message, so that a 29-bit frame with an 11-bit message's number never decodes
    as that message (cantools keys its own table the same way)."""
    return frame_key(int(msg.frame_id), bool(msg.is_extended_frame))


def shifted_key(key: int, shift: int) -> int | None:
    """A FrameBatch id moved by ``shift`` within its own format (a sensor's copy of a
    message), or None when it leaves the format's id range."""
    ext = bool(key & CAN_EFF_FLAG)
    ident = (key & CAN_EFF_MASK) + shift
    if ident < 0 or ident > (CAN_EFF_MASK if ext else CAN_SFF_MASK):
        return None
    return ident | CAN_EFF_FLAG if ext else ident


def load_dbc(path: str | Path) -> cantools.database.can.Database:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=False)
    except Exception as e:  # cantools raises many kinds (ParseError, Error, UnicodeError...)
        raise InputError(path, f"not a readable DBC file: {e}") from None
    return db


@dataclass
class RadarProfile:
    """What the decoder needs to know about a radar's CAN protocol. Build with load_profile."""

    name: str
    kind: str  # CONTI or GENERIC
    sensor_ids: tuple[int, ...]
    db: cantools.database.can.Database
    dbc_path: Path
    cycle_timeout_s: float = 0.5
    # --- conti: per sensor, per KIND_*: (can_id, layout with canonical signal names) ---
    conti: dict[int, dict[int, tuple[int, MessageLayout]]] = field(default_factory=dict)
    # --- generic ---
    objects: tuple[GenericMessage, ...] = ()
    generic: GenericSignals | None = None
    cycle_gap_s: float = 0.02

    def can_ids(self) -> list[int]:
        """Every CAN id the decoder uses (for kernel can_filters), sorted; FrameBatch ids:
        those of extended (29-bit) DBC messages carry CAN_EFF_FLAG."""
        if self.kind == CONTI:
            ids = {cid for per in self.conti.values() for cid, _ in per.values()}
        else:
            ids = {m.can_id for m in self.objects}
        return sorted(ids)

    def known_ids(self) -> set[int]:
        """Ids the DBC knows (the decoder ignores these quietly when it does not use them)."""
        ids = {message_key(m) for m in self.db.messages}
        return ids | set(self.can_ids())

    # --- encoders for the simulator ---------------------------------------------------------

    def encode_cycle(
        self, sensor_id: int, meas_counter: int, objects: Mapping[str, np.ndarray]
    ) -> list[tuple[int, bytes]]:
        """The frames of one measurement cycle, in the order the sensor sends them.

        Conti: Obj_0_Status, then one Obj_1_General per object, then Obj_2_Quality frames if
        any quality field is given, then Obj_3_Extended frames if any extended field is given.
        ``objects`` maps DBC signal names (``ID``, ``DistLong``, ``DistLat``, ``VrelLong``,
        ``VrelLat``, ``DynProp``, ``RCS``, ``ProbOfExist`` (class), ``MeasState``, ``Class``,
        ``Length``, ``Width``, ...) or the Detections names (``obj_id``, ``dist_long_m``,
        ``dist_lat_m``, ``vrel_long_mps``, ``vrel_lat_mps``, ``dyn_prop``, ``rcs_dbsm``,
        ``prob_exist`` (0..1, turned into its class)) to arrays of n, physical values.
        Required: DistLong, DistLat. Defaults: ID 0..n-1, Vrel 0, DynProp 1 (stationary),
        RCS 0 dBm2, MeasState 2 (measured), other signals 0 (clipped into range).

        Generic: one frame per object, object i in sensor's i-th object message; ``x_m`` /
        ``y_m`` (left-positive; or the DBC signal names), optional ``vx_mps``, ``vy_mps``,
        ``rcs_dbsm``, ``obj_id``. With a ``valid_signal``, unused slots are sent as invalid.
        """
        if self.kind == CONTI:
            return self._encode_conti(sensor_id, meas_counter, objects)
        return self._encode_generic(sensor_id, objects)

    def _encode_conti(self, sensor_id, meas_counter, objects) -> list[tuple[int, bytes]]:
        if sensor_id not in self.conti:
            raise ValueError(f"sensor {sensor_id} is not in this profile")
        per = self.conti[sensor_id]
        vals: dict[str, np.ndarray] = {}
        prob = None
        for k, v in objects.items():
            if k == "prob_exist":
                prob = prob_exist_to_class(v)
            else:
                vals[ALIASES.get(k, k)] = np.asarray(v)
        if "DistLong" not in vals or "DistLat" not in vals:
            raise ValueError("encode_cycle needs DistLong and DistLat (dist_long_m, dist_lat_m)")
        n = int(np.size(vals["DistLong"]))
        if n > 255:
            raise ValueError(f"{n} objects: NofObjects holds at most 255")
        if prob is not None:
            vals["ProbOfExist"] = prob
        vals.setdefault("ID", np.arange(n))
        frames: list[tuple[int, bytes]] = []
        sid, lay = per[KIND_STATUS]
        status = {"NofObjects": n, "MeasCounter": int(meas_counter) & 0xFFFF}
        if "InterfaceVersion" in lay:
            status["InterfaceVersion"] = 1
        frames += _frames(sid, lay, lay.pack_raw(status, 1))
        for kind in (KIND_GENERAL, KIND_QUALITY, KIND_EXTENDED):
            if kind not in per:
                continue
            cid, lay = per[kind]
            names = [s for s in lay.fields if s != "ID"]
            if kind != KIND_GENERAL and not any(s in vals for s in names):
                continue
            phys = {}
            for s in lay.fields:
                if s in vals:
                    phys[s] = np.broadcast_to(np.asarray(vals[s], np.float64), (n,))
                else:
                    phys[s] = np.full(n, float(_DEFAULTS.get(s, 0.0)))
            frames += _frames(cid, lay, lay.pack(phys, n))
        return frames

    def _encode_generic(self, sensor_id, objects) -> list[tuple[int, bytes]]:
        g = self.generic
        assert g is not None
        slots = [m for m in self.objects if m.sensor == sensor_id]
        if not slots:
            raise ValueError(f"sensor {sensor_id} is not in this profile")
        x = np.asarray(objects.get("x_m", objects.get(g.x or "", [])), np.float64)
        y = np.asarray(objects.get("y_m", objects.get(g.y or "", [])), np.float64)
        n = x.size
        if y.size != n:
            raise ValueError("encode_cycle needs x_m and y_m of equal length")
        if n > len(slots):
            raise ValueError(f"{n} objects but sensor {sensor_id} has {len(slots)} slots")
        y_dbc = y * g.y_sign
        phys: dict[str, np.ndarray] = {}
        if g.x is not None:
            phys[g.x], phys[g.y] = x, y_dbc
        else:
            phys[g.range], phys[g.azimuth] = np.hypot(x, y_dbc), np.degrees(np.arctan2(y_dbc, x))
        for key, sig, sign in (("vx_mps", g.vx, 1.0), ("vy_mps", g.vy, g.y_sign)):
            if sig is not None and key in objects:
                phys[sig] = np.asarray(objects[key], np.float64) * sign
        if g.rcs is not None and "rcs_dbsm" in objects:
            phys[g.rcs] = np.asarray(objects["rcs_dbsm"], np.float64)
        if g.id is not None and "obj_id" in objects:
            phys[g.id] = np.asarray(objects["obj_id"], np.float64)
        frames: list[tuple[int, bytes]] = []
        for i, m in enumerate(slots):
            if i < n:
                p = {k: v[i : i + 1] for k, v in phys.items() if k in m.layout}
                raw = {k: m.layout[k].to_raw(v) for k, v in p.items()}
                if g.valid is not None:
                    raw[g.valid] = np.array([g.a_valid_value()])
            elif g.valid is not None:
                raw = {g.valid: np.array([g.an_invalid_value()])}
            else:
                break
            frames += _frames(m.can_id, m.layout, m.layout.pack_raw(raw, 1))
        return frames


def _frames(can_id: int, lay: MessageLayout, payload: np.ndarray) -> list[tuple[int, bytes]]:
    dlc = lay.length
    return [(can_id, bytes(row[:dlc])) for row in payload]


@dataclass(frozen=True)
class GenericMessage:
    can_id: int
    sensor: int
    slot: int  # position in object_messages: the object id when there is no id_signal
    layout: MessageLayout


@dataclass(frozen=True)
class GenericSignals:
    x: str | None
    y: str | None
    range: str | None
    azimuth: str | None
    y_sign: float  # +1: the DBC's lateral axis points left; -1: right
    vx: str | None = None
    vy: str | None = None
    range_rate: str | None = None
    rcs: str | None = None
    id: str | None = None
    valid: str | None = None
    valid_values: tuple[int, ...] | None = None
    invalid_values: tuple[int, ...] | None = None

    def a_valid_value(self) -> int:
        if self.valid_values:
            return self.valid_values[0]
        bad = set(self.invalid_values or ())
        return next(v for v in range(1 << 16) if v not in bad)

    def an_invalid_value(self) -> int:
        if self.invalid_values:
            return self.invalid_values[0]
        good = set(self.valid_values or ())
        return next(v for v in range(1 << 16) if v not in good)


# --- loading --------------------------------------------------------------------------------

_CONTI_OPTIONS = {"cycle_timeout_s"}
_GENERIC_OPTIONS = {
    "object_messages",
    "x_signal",
    "y_signal",
    "range_signal",
    "azimuth_signal",
    "y_positive",
    "vx_signal",
    "vy_signal",
    "range_rate_signal",
    "rcs_signal",
    "id_signal",
    "valid_signal",
    "valid_values",
    "invalid_values",
    "sensor_of_message",
    "sensor_id_shift",
    "cycle_gap_s",
}


def _bad(message: str) -> InputError:
    return InputError(None, f"vehicle file [radar]: {message}")


def _positive(options: dict, key: str, default: float) -> float:
    v = options.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not (v > 0 and math.isfinite(v)):
        raise _bad(f"'{key}' must be a positive number, not {v!r}")
    return float(v)


def load_profile(cfg: RadarProfileConfig, sensor_ids: Iterable[int]) -> RadarProfile:
    """The profile the vehicle file's [radar] table describes, for these sensor ids."""
    sensor_ids = tuple(sorted({int(s) for s in sensor_ids}))
    if not sensor_ids:
        raise _bad("no sensors")
    options = dict(cfg.options or {})
    if cfg.name == CONTI:
        unknown = set(options) - _CONTI_OPTIONS
        if unknown:
            raise _bad(f"unknown option(s) for profile '{CONTI}': {', '.join(sorted(unknown))}")
        dbc_path = Path(cfg.dbc) if cfg.dbc else default_dbc_path()
        return _load_conti(dbc_path, sensor_ids, options)
    if cfg.name == GENERIC:
        unknown = set(options) - _GENERIC_OPTIONS
        if unknown:
            raise _bad(f"unknown option(s) for profile '{GENERIC}': {', '.join(sorted(unknown))}")
        if not cfg.dbc:
            raise _bad(f"profile '{GENERIC}' needs a 'dbc' file")
        return _load_generic(Path(cfg.dbc), sensor_ids, options)
    raise _bad(f"unknown radar profile '{cfg.name}' (known: '{CONTI}', '{GENERIC}')")


def _find_message(db, names: dict[str, int], name: str, sensor: int, base_id: int):
    """Message `<name>_S<s>`, else `<name>` (sensor 0's, shifted by 0x10 * s), else by id
    (the 11-bit one: the protocol's ids are 11-bit). The id is a FrameBatch id."""
    per_sensor = f"{name}_S{sensor}"
    if per_sensor in names:
        m = db.get_message_by_name(per_sensor)
        return message_key(m), m
    if name in names:
        m = db.get_message_by_name(name)
        key = shifted_key(message_key(m), 0x10 * sensor)
        return None if key is None else (key, m)
    try:
        m = db.get_message_by_frame_id(base_id + 0x10 * sensor)
    except KeyError:
        return None
    return message_key(m), m


def _canonical_layout(msg, wanted: tuple[str, ...]) -> MessageLayout:
    """The message's layout keyed by our signal names (accepting Conti's `Obj_` prefix)."""
    full = MessageLayout.from_message(msg)
    fields = {}
    for s in wanted:
        for candidate in (s, f"Obj_{s}"):
            if candidate in full.fields:
                fields[s] = full.fields[candidate]
                break
    return MessageLayout(full.name, full.frame_id, full.length, fields, full.extended)


def _load_conti(dbc_path: Path, sensor_ids: tuple[int, ...], options: dict) -> RadarProfile:
    db = load_dbc(dbc_path)
    names = {m.name: int(m.frame_id) for m in db.messages}
    conti: dict[int, dict[int, tuple[int, MessageLayout]]] = {}
    for s in range(8):
        per: dict[int, tuple[int, MessageLayout]] = {}
        for kind, (name, base_id, wanted) in CONTI_MESSAGES.items():
            found = _find_message(db, names, name, s, base_id)
            if found is None:
                continue
            cid, msg = found
            lay = _canonical_layout(msg, wanted)
            missing = [x for x in _REQUIRED[kind] if x not in lay]
            if missing:
                raise InputError(dbc_path, f"{msg.name} lacks signal(s) {', '.join(missing)}")
            per[kind] = (cid, lay)
        if s in sensor_ids and (KIND_STATUS not in per or KIND_GENERAL not in per):
            raise InputError(dbc_path, f"no Obj_0_Status / Obj_1_General for sensor {s}")
        if KIND_STATUS in per and KIND_GENERAL in per:
            conti[s] = per
    if any(s > 7 for s in sensor_ids):
        raise _bad(f"profile '{CONTI}' has sensor ids 0..7, not {max(sensor_ids)}")
    return RadarProfile(
        name=CONTI,
        kind=CONTI,
        sensor_ids=sensor_ids,
        db=db,
        dbc_path=dbc_path,
        cycle_timeout_s=_positive(options, "cycle_timeout_s", 0.5),
        conti={s: conti[s] for s in sensor_ids},
    )


def _str_option(options: dict, key: str) -> str | None:
    v = options.get(key)
    if v is None:
        return None
    if not isinstance(v, str) or not v:
        raise _bad(f"'{key}' must be a signal name")
    return v


def _int_list(options: dict, key: str) -> tuple[int, ...] | None:
    v = options.get(key)
    if v is None:
        return None
    if isinstance(v, int) and not isinstance(v, bool):
        v = [v]
    if not isinstance(v, list) or not all(
        isinstance(x, int) and not isinstance(x, bool) for x in v
    ):
        raise _bad(f"'{key}' must be a list of integers")
    return tuple(v)


def _load_generic(dbc_path: Path, sensor_ids: tuple[int, ...], options: dict) -> RadarProfile:
    db = load_dbc(dbc_path)
    by_name = {m.name: m for m in db.messages}
    spec = options.get("object_messages")
    if isinstance(spec, str):
        try:
            rx = re.compile(spec)
        except re.error as e:
            raise _bad(f"object_messages is not a valid regular expression: {e}") from None
        msgs = sorted((m for m in db.messages if rx.fullmatch(m.name)), key=lambda m: m.frame_id)
        if not msgs:
            raise _bad(f"no message of {dbc_path.name} matches object_messages '{spec}'")
    elif isinstance(spec, list) and spec and all(isinstance(x, str) for x in spec):
        missing = [x for x in spec if x not in by_name]
        if missing:
            raise _bad(f"object_messages not in {dbc_path.name}: {', '.join(missing)}")
        msgs = [by_name[x] for x in spec]
    else:
        raise _bad("'object_messages' (a list of message names or a regex) is required")

    x, y = _str_option(options, "x_signal"), _str_option(options, "y_signal")
    rng, az = _str_option(options, "range_signal"), _str_option(options, "azimuth_signal")
    if (x is None) != (y is None) or (rng is None) != (az is None) or (x is None) == (rng is None):
        raise _bad("give x_signal and y_signal, or range_signal and azimuth_signal")
    side = options.get("y_positive", "left")
    if side not in ("left", "right"):
        raise _bad(f'y_positive must be "left" or "right", not {side!r}')
    vx, vy = _str_option(options, "vx_signal"), _str_option(options, "vy_signal")
    if (vx is None) != (vy is None):
        raise _bad("give both vx_signal and vy_signal (or neither)")
    sig = GenericSignals(
        x=x,
        y=y,
        range=rng,
        azimuth=az,
        y_sign=1.0 if side == "left" else -1.0,
        vx=vx,
        vy=vy,
        range_rate=_str_option(options, "range_rate_signal"),
        rcs=_str_option(options, "rcs_signal"),
        id=_str_option(options, "id_signal"),
        valid=_str_option(options, "valid_signal"),
        valid_values=_int_list(options, "valid_values"),
        invalid_values=_int_list(options, "invalid_values"),
    )
    if sig.valid is not None and sig.valid_values is None and sig.invalid_values is None:
        sig = replace(sig, valid_values=(1,))
    needed = [s for s in (x, y, rng, az, vx, vy, sig.range_rate, sig.rcs, sig.id, sig.valid) if s]
    layouts = []
    for m in msgs:
        lay = MessageLayout.from_message(m)
        missing = [s for s in needed if s not in lay]
        if missing:
            raise InputError(dbc_path, f"{m.name} lacks signal(s) {', '.join(missing)}")
        layouts.append(lay)

    of_msg = options.get("sensor_of_message")
    shift = options.get("sensor_id_shift")
    objects: list[GenericMessage] = []
    if of_msg is not None:
        if not isinstance(of_msg, dict):
            raise _bad("sensor_of_message must be a table {MESSAGE = sensor id}")
        for slot, (m, lay) in enumerate(zip(msgs, layouts, strict=True)):
            s = of_msg.get(m.name, sensor_ids[0] if len(sensor_ids) == 1 else None)
            if s is None:
                raise _bad(f"sensor_of_message does not name {m.name}")
            if s not in sensor_ids:
                raise _bad(f"sensor_of_message: {m.name} = {s} is not a sensor in the file")
            objects.append(GenericMessage(message_key(m), int(s), slot, lay))
    elif shift is not None:
        if isinstance(shift, bool) or not isinstance(shift, int) or shift <= 0:
            raise _bad("sensor_id_shift must be a positive integer (16 for 0x10)")
        for s in sensor_ids:
            for slot, (m, lay) in enumerate(zip(msgs, layouts, strict=True)):
                key = shifted_key(message_key(m), shift * s)
                if key is None:
                    raise _bad(f"sensor_id_shift: {m.name} of sensor {s} is past the CAN ids")
                objects.append(GenericMessage(key, s, slot, lay))
    elif len(sensor_ids) == 1:
        for slot, (m, lay) in enumerate(zip(msgs, layouts, strict=True)):
            objects.append(GenericMessage(message_key(m), sensor_ids[0], slot, lay))
    else:
        raise _bad("several sensors: say which sends what (sensor_of_message or sensor_id_shift)")
    ids = [o.can_id for o in objects]
    if len(set(ids)) != len(ids):
        raise _bad("two object messages share a CAN id (check sensor_id_shift)")
    return RadarProfile(
        name=GENERIC,
        kind=GENERIC,
        sensor_ids=sensor_ids,
        db=db,
        dbc_path=dbc_path,
        objects=tuple(objects),
        generic=sig,
        cycle_gap_s=_positive(options, "cycle_gap_s", 0.02),
    )
