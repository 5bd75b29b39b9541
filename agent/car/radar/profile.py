"""Radar profiles: which CAN messages carry the object list, and how to read (and write) them.

A profile is chosen by the vehicle file's ``[radar]`` table (docs/formats.md §4). Every key
of that table other than ``profile``, ``dbc`` and ``sensors`` is a profile option. A mistake
in them is refused at start with a message that names the vehicle file and says what to change.

Sensors and buses
    Each ``[[radar.sensors]]`` may name its CAN ``channel`` (the interface name candump -L
    writes in a log, the python-can channel live): then each bus is read on its own, and
    several radars sending the same ids on several buses (how Toyota and Hyundai cars wire
    theirs) are several sensors. Either every sensor names its channel or none does. On one
    bus, the rules below say which sensor sends which message.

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
    For other vendors' object or track messages: Toyota's ``TRACK_A_0..15`` (opendbc's
    ``toyota_adas.dbc``), the Delphi ESR's ``Target1..Target64`` with their
    ``CAN_TX_TRACK_*`` signals (``ESR.dbc``)... ``dbc`` is required. Options:

    - ``object_messages``: a list of message names (``["TRACK_A_0", "TRACK_A_1"]``), or one
      string, a regular expression that message names must match in full
      (``"TRACK_A_\\d+"``). Required. The object id of a frame is ``id_signal`` when given,
      else the message's position in this list (its track slot), sorted by CAN id for a regex.
    - position, either ``x_signal`` + ``y_signal`` (m; x forward along the boresight, y
      lateral) or ``range_signal`` (m) + ``azimuth_signal`` (deg, from the boresight; or
      ``azimuth_unit = "rad"``).
    - ``y_positive = "left"`` (default) or ``"right"``: the side where the DBC's lateral
      position (or azimuth) is positive; the agent's own frame is left-positive (ISO 8855).
    - velocity, what the radar measures of the object's velocity relative to the sensor (at
      most two; agent.car.radar.motion turns them into a speed over the ground): ``vx_signal``
      (m/s along the boresight; alone, a longitudinal-only relative speed such as Toyota's
      REL_SPEED), ``vy_signal`` (across it), ``range_rate_signal`` (m/s along the line of
      sight, positive when the range grows: the radial speed most radars give) and
      ``lat_rate_signal`` (m/s across the line of sight, positive towards growing azimuth:
      the ESR's CAN_TX_TRACK_LAT_RATE). Without any, moving objects are not recognised.
    - optional: ``rcs_signal`` (dBm2); ``id_signal``.
    - optional: ``valid_signal`` with ``valid_values = [1]`` (default) or
      ``invalid_values = [0]``: frames of empty track slots are dropped before any other
      work (not counted as skipped: a radar sends them every cycle).
    - optional: ``quality_messages`` (a list, or a regex as for ``object_messages``, of as
      many messages), the message of each slot that carries its confidence (Toyota's
      ``TRACK_B_n``), joined to the object of the same slot in the same cycle, and
      ``prob_exist_signal`` in it, with ``prob_exist_max`` (default 100) the value that
      means certain: prob_exist = value / max.
    - which sensor sends a message (on one bus): ``sensor_of_message = {TRACK_A_0 = 0, ...}``
      (a sensor id, or with channels a list of them: the sensor of each bus that sends it),
      or ``sensor_id_shift = 16`` (the Continental scheme: the listed messages are sensor
      0's, sensor s sends them at id + shift * s), or nothing when each bus has one sensor.
      A shifted id that is another message of the DBC is refused.
    - ``cycle_gap_s`` (default 0.02): without a status frame a cycle is the burst of one
      sensor's object frames; it ends at the first frame (any id) whose time differs by more
      than this from the sensor's last object frame (radars send the whole list within a
      few ms, every 50 to 70 ms). The cycle's time is the receive time of its first frame.

Profile ``mando-corner``: the Hyundai/Kia (Mando) corner radars' point lists, on CAN FD
    opendbc's ``hyundai_kia_mando_corner_radar.dbc``: per sensor a group of messages
    ``RADAR_POINTS_METADATA_0x<a>`` (announces a cycle and its RADAR_POINT_COUNT),
    ``RADAR_POINTS_0x<a+1>`` (64-byte frames of five points each, POINT_k_DISTANCE (m),
    POINT_k_AZIMUTH (rad), POINT_k_REL_VELOCITY (radial, m/s), MESSAGE_ID the frame's place
    1..13 in the cycle) and ``RADAR_POINTS_CHECKSUM_0x<a+4>`` (CRC16, closes the cycle).
    The CRC-16/CCITT (polynomial 0x1021, initial value 0xFFFF, as opendbc's generator
    records it) covers the payloads of the metadata frame and the point frames, in the order
    they came; a cycle whose CRC fails, or that ends without its CRC frame, is dropped and
    counted. Points past RADAR_POINT_COUNT (the last frame's empty places) are skipped.
    ``dbc`` is required. Options:

    - ``sensor_of_message = {RADAR_POINTS_0x101 = 0, RADAR_POINTS_0x201 = 1}``: the sensor of
      each points message (with channels a list per message, one sensor per bus); without
      it, the groups are given to the sensors of each bus in the order of their ids.
    - ``y_positive`` (default ``"left"``): the side where the azimuth is positive.
    - ``cycle_timeout_s`` (default 0.2): a cycle whose CRC frame has not come this long
      after its metadata frame is dropped (the sensors cycle at 20 Hz).

Examples: the vehicle files under ``docs/vehicles/`` (tested by tests/test_vendor_radars.py).

The profiles read the DBC's catalog (agent.car.radar.dbc_catalog), cached by the DBC's hash
(agent.car.radar.dbc_cache): a start whose DBC was seen before imports no cantools.
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agent.car.can_frames import CAN_EFF_FLAG, CAN_EFF_MASK, CAN_SFF_MASK, format_key, frame_key
from agent.car.radar.bitfields import MessageLayout
from agent.car.radar.dbc_cache import load_catalog, load_dbc
from agent.car.radar.dbc_catalog import DbcCatalog, DbcMessage
from agent.model.errors import InputError
from agent.model.vehicle import DEFAULT_PROFILE, RadarProfileConfig, SensorMount

if TYPE_CHECKING:  # the type only: a start with a cached catalog never imports cantools
    from cantools.database.can import Database

CONTI = DEFAULT_PROFILE  # "conti-ars-srr"
GENERIC = "generic"
POINTS = "mando-corner"
PROFILES = (CONTI, GENERIC, POINTS)
DBC_NAME = "conti_ars_srr.dbc"

# Kinds of frame a profile's decoder wants (the values are used as array codes).
KIND_STATUS = 0  # conti: Obj_0_Status; points: the metadata frame
KIND_GENERAL = 1  # conti: Obj_1_General; generic: an object frame; points: a points frame
KIND_QUALITY = 2  # conti: Obj_2_Quality; generic: a slot's quality frame
KIND_EXTENDED = 3
KIND_CHECKSUM = 4  # points: the CRC frame that closes a cycle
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
    repo = Path(__file__).resolve().parents[3] / "dbc" / DBC_NAME
    if repo.is_file():
        return repo
    return Path(sys.prefix) / "share" / "parkagent" / "dbc" / DBC_NAME


def message_key(msg: DbcMessage) -> int:
    """A DBC message's CAN id as a FrameBatch can_id: CAN_EFF_FLAG set for an extended
    (29-bit) message, so that a 29-bit frame with an 11-bit message's number never decodes
    as that message (cantools keys its own table the same way)."""
    return frame_key(int(msg.frame_id), bool(msg.extended))


def shifted_key(key: int, shift: int) -> int | None:
    """A FrameBatch id moved by ``shift`` within its own format (a sensor's copy of a
    message), or None when it leaves the format's id range."""
    ext = bool(key & CAN_EFF_FLAG)
    ident = (key & CAN_EFF_MASK) + shift
    if ident < 0 or ident > (CAN_EFF_MASK if ext else CAN_SFF_MASK):
        return None
    return ident | CAN_EFF_FLAG if ext else ident


@dataclass
class RadarProfile:
    """What the decoder needs to know about the radars of one CAN bus. Build with
    load_profile (one bus) or load_radars (the vehicle's buses)."""

    name: str
    kind: str  # CONTI, GENERIC or POINTS
    sensor_ids: tuple[int, ...]
    dbc: DbcCatalog  # what the decoder reads of the DBC (cached: agent.car.radar.dbc_cache)
    dbc_path: Path
    cycle_timeout_s: float = 0.5
    channel: str | None = None  # the bus it reads (None: every frame, whatever its channel)
    # --- conti: per sensor, per KIND_*: (can_id, layout with canonical signal names) ---
    conti: dict[int, dict[int, tuple[int, MessageLayout]]] = field(default_factory=dict)
    # --- generic: object messages (and their quality messages) ---
    objects: tuple[GenericMessage, ...] = ()
    generic: GenericSignals | None = None
    cycle_gap_s: float = 0.02
    # --- points ---
    points: tuple[PointGroup, ...] = ()
    y_sign: float = 1.0
    # --- several buses merged into one (merge_buses): each sensor's bus, each bus's ids ---
    bus_of_sensor: dict[int, int] = field(default_factory=dict)
    bus_known: tuple[frozenset[int], ...] = ()

    def can_ids(self) -> list[int]:
        """Every CAN id the decoder uses (for kernel can_filters), sorted; FrameBatch ids:
        those of extended (29-bit) DBC messages carry CAN_EFF_FLAG."""
        if self.kind == CONTI:
            ids = {cid for per in self.conti.values() for cid, _ in per.values()}
        elif self.kind == GENERIC:
            ids = {m.can_id for m in self.objects} | {
                m.quality_id for m in self.objects if m.quality_id is not None
            }
        else:
            ids = {i for g in self.points for i in (g.meta_id, g.points_id, g.crc_id)}
        return sorted(ids)

    def known_ids(self) -> set[int]:
        """Ids the DBC knows (the decoder ignores these quietly when it does not use them)."""
        ids = {message_key(m) for m in self.dbc.messages}
        return ids | set(self.can_ids())

    @cached_property
    def db(self) -> Database:
        """The DBC as cantools parses it, for what needs more than the catalog (the lab's
        encoders, the bench's baseline, tests); parsed at the first use."""
        return load_dbc(self.dbc_path)

    @property
    def needs_fd(self) -> bool:
        """Whether its messages are CAN FD frames (longer than 8 bytes)."""
        if self.kind == POINTS:
            return any(g.points_layout.length > 8 for g in self.points)
        if self.kind == GENERIC:
            return any(m.layout.length > 8 for m in self.objects)
        return any(lay.length > 8 for per in self.conti.values() for _, lay in per.values())

    @property
    def width(self) -> int:
        """Payload bytes a frame of this bus can carry: 8, or 64 with CAN FD."""
        return 64 if self.needs_fd else 8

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
        ``range_rate_mps``, ``tangential_mps``, ``rcs_dbsm``, ``obj_id``. With a
        ``valid_signal``, unused slots are sent as invalid. (The points profile's cycles are
        encoded by agent.lab.sim.encoders.)
        """
        if self.kind == CONTI:
            return self._encode_conti(sensor_id, meas_counter, objects)
        if self.kind == GENERIC:
            return self._encode_generic(sensor_id, objects)
        raise ValueError(f"profile '{self.kind}': see agent.lab.sim.encoders")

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
            az = np.arctan2(y_dbc, x)
            phys[g.range] = np.hypot(x, y_dbc)
            phys[g.azimuth] = az if g.azimuth_rad else np.degrees(az)
        for key, sig, sign in (
            ("vx_mps", g.vx, 1.0),
            ("vy_mps", g.vy, g.y_sign),
            ("range_rate_mps", g.range_rate, 1.0),
            ("tangential_mps", g.lat_rate, g.y_sign),
            ("rcs_dbsm", g.rcs, 1.0),
            ("obj_id", g.id, 1.0),
        ):
            if sig is not None and key in objects:
                phys[sig] = np.asarray(objects[key], np.float64) * sign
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
    quality_id: int | None = None  # the slot's quality message (quality_messages)
    quality_layout: MessageLayout | None = None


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
    lat_rate: str | None = None  # across the line of sight
    rcs: str | None = None
    id: str | None = None
    valid: str | None = None
    valid_values: tuple[int, ...] | None = None
    invalid_values: tuple[int, ...] | None = None
    azimuth_rad: bool = False
    prob_exist: str | None = None  # in the quality message
    prob_exist_max: float = 100.0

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

    def is_valid(self, raw: np.ndarray) -> np.ndarray:
        values = self.valid_values if self.valid_values is not None else self.invalid_values
        hit = raw == values[0]  # a value or two: comparisons, not np.isin's sort
        for v in values[1:]:
            hit |= raw == v
        return hit if self.valid_values is not None else ~hit


# The Mando points message: five points a frame, these signals each.
POINTS_PER_FRAME = 5
POINT_SIGNALS = ("DISTANCE", "AZIMUTH", "REL_VELOCITY")


@dataclass(frozen=True)
class PointGroup:
    """One point sensor's three messages on its bus."""

    sensor: int
    meta_id: int
    points_id: int
    crc_id: int
    meta_layout: MessageLayout  # RADAR_POINT_COUNT
    points_layout: MessageLayout  # MESSAGE_ID, POINT_k_DISTANCE / _AZIMUTH / _REL_VELOCITY
    crc_layout: MessageLayout  # CRC16
    name: str  # the points message's name, for reports


# --- loading --------------------------------------------------------------------------------

# The options each profile accepts (besides profile, dbc and sensors).
PROFILE_OPTIONS: dict[str, frozenset[str]] = {
    CONTI: frozenset({"cycle_timeout_s"}),
    GENERIC: frozenset(
        {
            "object_messages",
            "x_signal",
            "y_signal",
            "range_signal",
            "azimuth_signal",
            "azimuth_unit",
            "y_positive",
            "vx_signal",
            "vy_signal",
            "range_rate_signal",
            "lat_rate_signal",
            "rcs_signal",
            "id_signal",
            "valid_signal",
            "valid_values",
            "invalid_values",
            "quality_messages",
            "prob_exist_signal",
            "prob_exist_max",
            "sensor_of_message",
            "sensor_id_shift",
            "cycle_gap_s",
        }
    ),
    POINTS: frozenset({"sensor_of_message", "y_positive", "cycle_timeout_s"}),
}
POINTS_TIMEOUT_S = 0.2  # 4 cycles of a 20 Hz corner radar: its CRC frame comes within one


@dataclass(frozen=True)
class _Ctx:
    """Where the [radar] table came from, and which bus is being loaded (for messages)."""

    source: str | None
    channel: str | None = None
    dbs: dict = field(default_factory=dict)  # DBC catalogs loaded (by path) and layouts

    def load_dbc(self, path: Path) -> DbcCatalog:
        if path not in self.dbs:
            self.dbs[path] = load_catalog(path)
        return self.dbs[path]

    def layout(self, msg: DbcMessage) -> MessageLayout:
        """The message's layout, made once for all the buses that share the DBC."""
        key = (id(msg), msg.name)
        if key not in self.dbs:
            self.dbs[key] = msg.layout()
        return self.dbs[key]

    def bad(self, message: str) -> InputError:
        on = f" (channel {self.channel})" if self.channel else ""
        if self.source is None:
            return InputError(None, f"vehicle file [radar]{on}: {message}")
        return InputError(self.source, f"[radar]{on}: {message}")


def _positive(ctx: _Ctx, options: dict, key: str, default: float) -> float:
    v = options.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not (v > 0 and math.isfinite(v)):
        raise ctx.bad(f"'{key}' must be a positive number, not {v!r}")
    return float(v)


@dataclass
class RadarSetup:
    """The vehicle's radars: one RadarProfile per CAN bus (one, channel None, when the
    sensors name no channel)."""

    buses: tuple[RadarProfile, ...]

    @property
    def name(self) -> str:
        return self.buses[0].name

    @property
    def kind(self) -> str:
        return self.buses[0].kind

    def channels(self) -> list[str | None]:
        return [b.channel for b in self.buses]

    def can_ids(self, channel: str | None = None) -> list[int]:
        """The ids read on ``channel`` (all buses' with None)."""
        ids: set[int] = set()
        for b in self.buses:
            if channel is None or b.channel is None or b.channel == channel:
                ids.update(b.can_ids())
        return sorted(ids)

    @property
    def needs_fd(self) -> bool:
        return any(b.needs_fd for b in self.buses)


def merge_buses(setup: RadarSetup) -> RadarProfile:
    """The buses' profiles as one, for one decoder that is told each frame's bus (its index
    in ``setup.buses``): the same id on two buses is two messages. The buses share their
    profile's kind and options; their sensors are distinct."""
    buses = setup.buses
    if len(buses) == 1:
        return buses[0]
    conti: dict[int, dict[int, tuple[int, MessageLayout]]] = {}
    for b in buses:
        conti.update(b.conti)
    return replace(
        buses[0],
        sensor_ids=tuple(sorted(s for b in buses for s in b.sensor_ids)),
        channel=None,
        conti=conti,
        objects=tuple(m for b in buses for m in b.objects),
        points=tuple(g for b in buses for g in b.points),
        bus_of_sensor={s: i for i, b in enumerate(buses) for s in b.sensor_ids},
        bus_known=tuple(frozenset(b.known_ids()) for b in buses),
    )


def load_radars(cfg: RadarProfileConfig, sensors: Sequence[SensorMount]) -> RadarSetup:
    """The profiles the vehicle file's [radar] table describes: one per channel that its
    sensors name, or one for all when they name none."""
    ctx = _Ctx(cfg.source)
    if not sensors:
        raise ctx.bad("no sensors")
    by_channel: dict[str | None, list[int]] = {}
    for s in sensors:
        by_channel.setdefault(s.channel, []).append(s.id)
    if None in by_channel and len(by_channel) > 1:
        raise ctx.bad("name the CAN channel of every sensor, or of none")
    of_msg = (cfg.options or {}).get("sensor_of_message")
    if isinstance(of_msg, dict):
        ids = {s.id for s in sensors}
        for name, v in of_msg.items():
            for x in v if isinstance(v, list) else [v]:
                if isinstance(x, int) and not isinstance(x, bool) and x not in ids:
                    raise ctx.bad(
                        f"sensor_of_message: {name} = {v!r}: sensor {x} is not in [[radar.sensors]]"
                    )
    dbs: dict[Path, DbcCatalog] = {}  # the buses share their DBC
    buses = tuple(
        load_profile(cfg, ids, channel=ch, _dbs=dbs)
        for ch, ids in sorted(by_channel.items(), key=_ch_key)
    )
    return RadarSetup(buses)


def _ch_key(item) -> str:
    return item[0] or ""


def load_profile(
    cfg: RadarProfileConfig,
    sensor_ids: Iterable[int],
    channel: str | None = None,
    _dbs: dict | None = None,
) -> RadarProfile:
    """The profile the vehicle file's [radar] table describes for the sensors of one bus."""
    ctx = _Ctx(cfg.source, channel, {} if _dbs is None else _dbs)
    sensor_ids = tuple(sorted({int(s) for s in sensor_ids}))
    if not sensor_ids:
        raise ctx.bad("no sensors")
    options = dict(cfg.options or {})
    if cfg.name not in PROFILE_OPTIONS:
        known = ", ".join(f"'{p}'" for p in PROFILES)
        raise ctx.bad(f"unknown radar profile '{cfg.name}' (known: {known})")
    unknown = set(options) - PROFILE_OPTIONS[cfg.name]
    if unknown:
        raise ctx.bad(
            f"unknown option(s) for profile '{cfg.name}': {', '.join(sorted(unknown))} "
            f"(its options: {', '.join(sorted(PROFILE_OPTIONS[cfg.name]))})"
        )
    if cfg.name == CONTI:
        dbc_path = Path(cfg.dbc) if cfg.dbc else default_dbc_path()
        prof = _load_conti(ctx, dbc_path, sensor_ids, options)
    else:
        if not cfg.dbc:
            raise ctx.bad(f"profile '{cfg.name}' needs a 'dbc' file")
        loader = _load_generic if cfg.name == GENERIC else _load_points
        prof = loader(ctx, Path(cfg.dbc), sensor_ids, options)
    prof.channel = channel
    return prof


def _find_message(db: DbcCatalog, name: str, sensor: int, base_id: int):
    """Message `<name>_S<s>`, else `<name>` (sensor 0's, shifted by 0x10 * s), else by id
    (the 11-bit one: the protocol's ids are 11-bit). The id is a FrameBatch id; the last
    item says whether it was shifted."""
    names = db.by_name
    per_sensor = f"{name}_S{sensor}"
    if per_sensor in names:
        m = names[per_sensor]
        return message_key(m), m, False
    if name in names:
        m = names[name]
        key = shifted_key(message_key(m), 0x10 * sensor)
        return None if key is None else (key, m, sensor != 0)
    m = db.by_frame_id(base_id + 0x10 * sensor)
    if m is None:
        return None
    return message_key(m), m, False


def _canonical_layout(msg: DbcMessage, wanted: tuple[str, ...]) -> MessageLayout:
    """The message's layout keyed by our signal names (accepting Conti's `Obj_` prefix)."""
    full = msg.layout()
    fields = {}
    for s in wanted:
        for candidate in (s, f"Obj_{s}"):
            if candidate in full.fields:
                fields[s] = full.fields[candidate]
                break
    return MessageLayout(full.name, full.frame_id, full.length, fields, full.extended)


def _db_keys(db: DbcCatalog) -> dict[int, str]:
    return {message_key(m): m.name for m in db.messages}


def _collision(ctx: _Ctx, what: str, key: int, dbc_keys: dict[int, str], dbc_path: Path, fix):
    other = dbc_keys.get(key)
    if other is not None:
        ext = " (29-bit)" if key & CAN_EFF_FLAG else ""
        raise ctx.bad(
            f"{what} on id 0x{format_key(key)}{ext}, which is {other} in {dbc_path.name}: {fix}"
        )


def _load_conti(
    ctx: _Ctx, dbc_path: Path, sensor_ids: tuple[int, ...], options: dict
) -> RadarProfile:
    db = ctx.load_dbc(dbc_path)
    dbc_keys = _db_keys(db)
    if any(s > 7 for s in sensor_ids):
        raise ctx.bad(f"profile '{CONTI}' has sensor ids 0..7, not {max(sensor_ids)}")
    conti: dict[int, dict[int, tuple[int, MessageLayout]]] = {}
    for s in range(8):
        per: dict[int, tuple[int, MessageLayout]] = {}
        for kind, (name, base_id, wanted) in CONTI_MESSAGES.items():
            found = _find_message(db, name, s, base_id)
            if found is None:
                continue
            cid, msg, shifted = found
            if shifted and s in sensor_ids:
                _collision(
                    ctx,
                    f"sensor {s}'s {msg.name} (id + 0x10 * {s}) is",
                    cid,
                    dbc_keys,
                    dbc_path,
                    f"the DBC needs the message {name}_S{s} of its own",
                )
            lay = _canonical_layout(msg, wanted)
            missing = [x for x in _REQUIRED[kind] if x not in lay]
            if missing:
                raise InputError(dbc_path, f"{msg.name} lacks signal(s) {', '.join(missing)}")
            per[kind] = (cid, lay)
        if s in sensor_ids and (KIND_STATUS not in per or KIND_GENERAL not in per):
            raise InputError(dbc_path, f"no Obj_0_Status / Obj_1_General for sensor {s}")
        if KIND_STATUS in per and KIND_GENERAL in per:
            conti[s] = per
    return RadarProfile(
        name=CONTI,
        kind=CONTI,
        sensor_ids=sensor_ids,
        dbc=db,
        dbc_path=dbc_path,
        cycle_timeout_s=_positive(ctx, options, "cycle_timeout_s", 0.5),
        conti={s: conti[s] for s in sensor_ids},
    )


def _str_option(ctx: _Ctx, options: dict, key: str) -> str | None:
    v = options.get(key)
    if v is None:
        return None
    if not isinstance(v, str) or not v:
        raise ctx.bad(f"'{key}' must be a signal name, not {v!r}")
    return v


def _int_list(ctx: _Ctx, options: dict, key: str) -> tuple[int, ...] | None:
    v = options.get(key)
    if v is None:
        return None
    if isinstance(v, int) and not isinstance(v, bool):
        v = [v]
    if not isinstance(v, list) or not all(
        isinstance(x, int) and not isinstance(x, bool) for x in v
    ):
        raise ctx.bad(f"'{key}' must be a list of integers, not {v!r}")
    return tuple(v)


def _messages(ctx: _Ctx, db: DbcCatalog, dbc_path: Path, options: dict, key: str, required: bool):
    """The messages an option names: a list of names, or a regex (sorted by CAN id)."""
    spec = options.get(key)
    by_name = {m.name: m for m in db.messages}
    if spec is None and not required:
        return None
    if isinstance(spec, str):
        try:
            rx = re.compile(spec)
        except re.error as e:
            raise ctx.bad(f"{key} is not a valid regular expression: {e}") from None
        msgs = sorted((m for m in db.messages if rx.fullmatch(m.name)), key=lambda m: m.frame_id)
        if not msgs:
            sample = ", ".join(sorted(by_name)[:6])
            raise ctx.bad(
                f"no message of {dbc_path.name} matches {key} '{spec}' (its messages: "
                f"{sample}{', ...' if len(by_name) > 6 else ''})"
            )
        return msgs
    if isinstance(spec, list) and spec and all(isinstance(x, str) for x in spec):
        missing = [x for x in spec if x not in by_name]
        if missing:
            raise ctx.bad(f"{key} not in {dbc_path.name}: {', '.join(missing)}")
        return [by_name[x] for x in spec]
    raise ctx.bad(f"'{key}' (a list of message names or a regex) is required")


def _sensor_map(ctx: _Ctx, options: dict, sensor_ids: tuple[int, ...]) -> dict[str, int] | None:
    """sensor_of_message for this bus: message name -> the bus's sensor that sends it."""
    of_msg = options.get("sensor_of_message")
    if of_msg is None:
        return None
    if not isinstance(of_msg, dict):
        raise ctx.bad("sensor_of_message must be a table {MESSAGE = sensor id (or [ids])}")
    out: dict[str, int] = {}
    for name, v in of_msg.items():
        ids = v if isinstance(v, list) else [v]
        if not ids or not all(isinstance(x, int) and not isinstance(x, bool) for x in ids):
            raise ctx.bad(f"sensor_of_message: {name} = {v!r} is not a sensor id (or a list)")
        mine = [x for x in ids if x in sensor_ids]
        if len(mine) > 1:
            raise ctx.bad(
                f"sensor_of_message: sensors {mine[0]} and {mine[1]} on one bus both send "
                f"{name}; give each its own [[radar.sensors]] channel"
            )
        if mine:
            out[name] = mine[0]
    return out


def _load_generic(
    ctx: _Ctx, dbc_path: Path, sensor_ids: tuple[int, ...], options: dict
) -> RadarProfile:
    db = ctx.load_dbc(dbc_path)
    dbc_keys = _db_keys(db)
    msgs = _messages(ctx, db, dbc_path, options, "object_messages", required=True)
    qmsgs = _messages(ctx, db, dbc_path, options, "quality_messages", required=False)
    if qmsgs is not None and len(qmsgs) != len(msgs):
        raise ctx.bad(
            f"quality_messages names {len(qmsgs)} messages but object_messages {len(msgs)}: "
            "one quality message per object slot"
        )

    x, y = _str_option(ctx, options, "x_signal"), _str_option(ctx, options, "y_signal")
    rng, az = _str_option(ctx, options, "range_signal"), _str_option(ctx, options, "azimuth_signal")
    if (x is None) != (y is None) or (rng is None) != (az is None) or (x is None) == (rng is None):
        raise ctx.bad("give x_signal and y_signal, or range_signal and azimuth_signal")
    side = options.get("y_positive", "left")
    if side not in ("left", "right"):
        raise ctx.bad(f'y_positive must be "left" or "right", not {side!r}')
    unit = options.get("azimuth_unit", "deg")
    if unit not in ("deg", "rad"):
        raise ctx.bad(f'azimuth_unit must be "deg" or "rad", not {unit!r}')
    velocity = {
        k: _str_option(ctx, options, k)
        for k in ("vx_signal", "vy_signal", "range_rate_signal", "lat_rate_signal")
    }
    if sum(v is not None for v in velocity.values()) > 2:
        raise ctx.bad(
            "give at most two of vx_signal, vy_signal, range_rate_signal, lat_rate_signal "
            "(two components fix the velocity)"
        )
    prob = _str_option(ctx, options, "prob_exist_signal")
    if (prob is None) != (qmsgs is None):
        raise ctx.bad("quality_messages and prob_exist_signal go together")
    sig = GenericSignals(
        x=x,
        y=y,
        range=rng,
        azimuth=az,
        y_sign=1.0 if side == "left" else -1.0,
        vx=velocity["vx_signal"],
        vy=velocity["vy_signal"],
        range_rate=velocity["range_rate_signal"],
        lat_rate=velocity["lat_rate_signal"],
        rcs=_str_option(ctx, options, "rcs_signal"),
        id=_str_option(ctx, options, "id_signal"),
        valid=_str_option(ctx, options, "valid_signal"),
        valid_values=_int_list(ctx, options, "valid_values"),
        invalid_values=_int_list(ctx, options, "invalid_values"),
        azimuth_rad=unit == "rad",
        prob_exist=prob,
        prob_exist_max=_positive(ctx, options, "prob_exist_max", 100.0),
    )
    if sig.valid is not None and sig.valid_values is None and sig.invalid_values is None:
        sig = replace(sig, valid_values=(1,))
    needed = [
        s for s in (x, y, rng, az, *velocity.values(), sig.rcs, sig.id, sig.valid) if s is not None
    ]
    layouts = []
    for m in msgs:
        lay = ctx.layout(m)
        missing = [s for s in needed if s not in lay]
        if missing:
            raise InputError(dbc_path, f"{m.name} lacks signal(s) {', '.join(missing)}")
        layouts.append(lay)
    qlayouts: list[MessageLayout | None] = [None] * len(msgs)
    if qmsgs is not None:
        for i, m in enumerate(qmsgs):
            lay = ctx.layout(m)
            if prob not in lay:
                raise InputError(dbc_path, f"{m.name} lacks signal {prob}")
            qlayouts[i] = lay

    of_msg = _sensor_map(ctx, options, sensor_ids)
    stray = sorted(set(options.get("sensor_of_message") or {}) - {m.name for m in msgs})
    if stray:
        raise ctx.bad(f"sensor_of_message names {stray[0]}, which is not in object_messages")
    shift = options.get("sensor_id_shift")
    if of_msg is not None and shift is not None:
        raise ctx.bad("give sensor_of_message or sensor_id_shift, not both")
    # (sensor, slot, shift in ids) of every object message this bus carries
    plan: list[tuple[int, int, int]] = []
    if of_msg is not None:
        named = set(options.get("sensor_of_message") or {})
        for slot, m in enumerate(msgs):
            s = of_msg.get(m.name, sensor_ids[0] if len(sensor_ids) == 1 else None)
            if s is None and m.name not in named:
                raise ctx.bad(
                    f"sensor_of_message does not name {m.name}: with sensors "
                    f"{', '.join(map(str, sensor_ids))} on one bus, say which sends it"
                )
            if s is not None:
                plan.append((s, slot, 0))
        silent = [s for s in sensor_ids if s not in {p[0] for p in plan}]
        if silent:
            raise ctx.bad(
                f"sensor {silent[0]} sends none of the object messages: name it in "
                "sensor_of_message"
            )
    elif shift is not None:
        if isinstance(shift, bool) or not isinstance(shift, int) or shift <= 0:
            raise ctx.bad("sensor_id_shift must be a positive integer (16 for 0x10)")
        plan = [(s, slot, shift * s) for s in sensor_ids for slot in range(len(msgs))]
    elif len(sensor_ids) == 1:
        plan = [(sensor_ids[0], slot, 0) for slot in range(len(msgs))]
    else:
        raise ctx.bad(
            f"sensors {', '.join(map(str, sensor_ids))} on one bus: if they are on separate "
            "buses, name each one's channel in [[radar.sensors]]; else say which sends what "
            "(sensor_of_message or sensor_id_shift)"
        )
    objects: list[GenericMessage] = []
    fix = "give each sensor its own channel ([[radar.sensors]] channel), or sensor_of_message"
    for s, slot, dk in plan:
        m, lay = msgs[slot], layouts[slot]
        key = shifted_key(message_key(m), dk)
        if key is None:
            raise ctx.bad(f"sensor_id_shift: {m.name} of sensor {s} is past the CAN ids")
        if dk:
            what = f"sensor_id_shift = {shift} puts sensor {s}'s {m.name}"
            _collision(ctx, what, key, dbc_keys, dbc_path, fix)
        qid = None
        if qmsgs is not None:
            qid = shifted_key(message_key(qmsgs[slot]), dk)
            if qid is None:
                raise ctx.bad(f"sensor_id_shift: {qmsgs[slot].name} of sensor {s} is past the ids")
            if dk:
                what = f"sensor_id_shift = {shift} puts sensor {s}'s {qmsgs[slot].name}"
                _collision(ctx, what, qid, dbc_keys, dbc_path, fix)
        objects.append(GenericMessage(key, int(s), slot, lay, qid, qlayouts[slot]))
    ids = [o.can_id for o in objects] + [o.quality_id for o in objects if o.quality_id]
    if len(set(ids)) != len(ids):
        raise ctx.bad("two object (or quality) messages share a CAN id: check sensor_id_shift")
    return RadarProfile(
        name=GENERIC,
        kind=GENERIC,
        sensor_ids=sensor_ids,
        dbc=db,
        dbc_path=dbc_path,
        objects=tuple(objects),
        generic=sig,
        cycle_gap_s=_positive(ctx, options, "cycle_gap_s", 0.02),
    )


_POINTS_NAME = re.compile(r"RADAR_POINTS_0x([0-9a-fA-F]+)")


def _load_points(
    ctx: _Ctx, dbc_path: Path, sensor_ids: tuple[int, ...], options: dict
) -> RadarProfile:
    db = ctx.load_dbc(dbc_path)
    by_key = {message_key(m): m for m in db.messages}
    groups = []  # (points message, meta, crc)
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        if not _POINTS_NAME.fullmatch(m.name):
            continue
        key = message_key(m)
        meta, crc = by_key.get(shifted_key(key, -1) or -1), by_key.get(shifted_key(key, 3) or -1)
        if meta is None or crc is None:
            raise InputError(
                dbc_path,
                f"{m.name} has no metadata message at its id - 1 or no checksum message at "
                "its id + 3",
            )
        groups.append((m, meta, crc))
    if not groups:
        raise InputError(dbc_path, "no RADAR_POINTS_0x<id> message (the Mando corner radar's)")
    wanted = ["MESSAGE_ID"] + [
        f"POINT_{k}_{s}" for k in range(1, POINTS_PER_FRAME + 1) for s in POINT_SIGNALS
    ]
    of_msg = _sensor_map(ctx, options, sensor_ids)
    if of_msg is not None:
        unknown = [n for n in of_msg if n not in {g[0].name for g in groups}]
        if unknown:
            raise ctx.bad(
                f"sensor_of_message names {unknown[0]}, not a points message of "
                f"{dbc_path.name} ({', '.join(g[0].name for g in groups)})"
            )
        chosen = [(of_msg[g[0].name], g) for g in groups if g[0].name in of_msg]
    else:
        if len(sensor_ids) > len(groups):
            raise ctx.bad(
                f"{len(sensor_ids)} sensors on one bus but {dbc_path.name} has {len(groups)} "
                "point groups: give the sensors their channels"
            )
        chosen = list(zip(sensor_ids, groups, strict=False))
    silent = sorted(set(sensor_ids) - {s for s, _ in chosen})
    if silent:
        raise ctx.bad(f"sensor {silent[0]} sends no points message: name it in sensor_of_message")
    out = []
    for s, (pm, meta, crc) in chosen:
        pl, ml, cl = pm.layout(), meta.layout(), crc.layout()
        missing = [w for w in wanted if w not in pl]
        if missing:
            raise InputError(dbc_path, f"{pm.name} lacks signal(s) {', '.join(missing[:4])}")
        if "RADAR_POINT_COUNT" not in ml:
            raise InputError(dbc_path, f"{meta.name} lacks signal RADAR_POINT_COUNT")
        if "CRC16" not in cl:
            raise InputError(dbc_path, f"{crc.name} lacks signal CRC16")
        out.append(
            PointGroup(int(s), message_key(meta), message_key(pm), message_key(crc), ml, pl, cl,
                       pm.name)
        )  # fmt: skip
    side = options.get("y_positive", "left")
    if side not in ("left", "right"):
        raise ctx.bad(f'y_positive must be "left" or "right", not {side!r}')
    return RadarProfile(
        name=POINTS,
        kind=POINTS,
        sensor_ids=sensor_ids,
        dbc=db,
        dbc_path=dbc_path,
        cycle_timeout_s=_positive(ctx, options, "cycle_timeout_s", POINTS_TIMEOUT_S),
        points=tuple(sorted(out, key=lambda g: g.sensor)),
        y_sign=1.0 if side == "left" else -1.0,
    )
