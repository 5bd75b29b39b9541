"""The vehicle file (docs/formats.md §4 (vehicle file)): who the car is and where its sensors
sit."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from agent.model.bounds import parse_toml
from agent.model.errors import InputError, read_text_file
from agent.model.tomlkeys import check_tables

DEFAULT_PROFILE = "conti-ars-srr"
# Sensor ids index lookup tables (agent.car.pipeline) and are a few bits in the radars' CAN
# ids (0..7 on the ARS/SRR family): a byte is plenty, and 10**9 would be an 8 GB table.
MAX_SENSOR_ID = 255
MAX_SENSORS = 32  # a car carries 4-8 corner and side radars

# The vehicle file's tables and their keys (docs/formats.md §4 (vehicle file)). A key not
# listed is an error naming its line and the nearest known key (agent.model.tomlkeys), so a
# typo is never silently ignored: a new key is one line here, and read in parse_vehicle.
# [radar]'s keys besides these are its profile's options, checked by agent.car.radar.profile
# against that profile's own list.
VEHICLE_KEYS: dict[str, dict[str, str] | None] = {
    "vehicle": {"id": "the vehicle's id, in every message"},
    "gps": {
        "antenna_x": "m forward of the reference point",
        "antenna_y": "m to the left",
    },
    "radar": None,
    "radar.sensors": {
        "id": "the sensor id in the CAN ids",
        "x": "m forward of the reference point",
        "y": "m to the left",
        "yaw_deg": "boresight, counter-clockwise from forward",
        "fov_deg": "field of view",
        "range_m": "range",
        "channel": "the CAN bus it is on",
    },
}


@dataclass(frozen=True)
class SensorMount:
    id: int
    x_m: float  # forward of the reference point (the vehicle's centroid)
    y_m: float  # to the left
    yaw_deg: float  # boresight, counter-clockwise from forward
    fov_deg: float = 80.0
    range_m: float = 10.0
    # The CAN bus it is on (candump -L's interface name in a log, the python-can channel
    # live); None: the one bus of a vehicle whose sensors name none.
    channel: str | None = None


@dataclass(frozen=True)
class RadarProfileConfig:
    """What the vehicle file says about the radar protocol; see agent.car.radar.profile."""

    name: str = DEFAULT_PROFILE
    dbc: str | None = None  # path to another DBC (resolved against the vehicle file's folder)
    options: dict = field(default_factory=dict)  # the profile's message and signal names
    source: str | None = None  # the vehicle file, for error messages about [radar]


@dataclass(frozen=True)
class VehicleConfig:
    vehicle_id: str
    antenna_x_m: float
    antenna_y_m: float
    radar: RadarProfileConfig
    sensors: tuple[SensorMount, ...]
    source: str | None = None  # the file it was read from, for error messages

    def sensor(self, sensor_id: int) -> SensorMount | None:
        for s in self.sensors:
            if s.id == sensor_id:
                return s
        return None


def _num(path: Path, table: dict, key: str, default: float | None = None) -> float:
    if key not in table:
        if default is None:
            raise InputError(path, f"missing key '{key}'")
        return default
    v = table[key]
    try:
        ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
    except OverflowError:  # an integer of hundreds of digits
        ok = False
    if not ok:
        raise InputError(path, f"'{key}' must be a number, not {str(v)[:40]!r}")
    return float(v)


def parse_vehicle(text: str, path: Path | str = "<vehicle>") -> VehicleConfig:
    path = Path(path)
    # tomllib's message ends with "(at line L, column C)": kept, it is the location.
    doc = parse_toml(text, path)
    check_tables(doc, VEHICLE_KEYS, path, text)
    veh = doc.get("vehicle", {})
    gps = doc.get("gps", {})
    radar = doc.get("radar", {})
    if not isinstance(veh, dict) or not isinstance(gps, dict) or not isinstance(radar, dict):
        raise InputError(path, "[vehicle], [gps] and [radar] must be tables")
    vehicle_id = str(veh.get("id", "probe"))
    sensors_raw = radar.get("sensors", [])
    if not isinstance(sensors_raw, list) or not sensors_raw:
        raise InputError(path, "no [[radar.sensors]] given")
    if len(sensors_raw) > MAX_SENSORS:
        raise InputError(path, f"radar.sensors: more than {MAX_SENSORS} sensors")
    sensors = []
    seen: set[int] = set()
    for i, s in enumerate(sensors_raw):
        if not isinstance(s, dict):
            raise InputError(path, f"radar.sensors[{i}] must be a table")
        sid = s.get("id")
        if isinstance(sid, bool) or not isinstance(sid, int) or not 0 <= sid <= MAX_SENSOR_ID:
            raise InputError(
                path, f"radar.sensors[{i}].id must be an integer in 0..{MAX_SENSOR_ID}"
            )
        if sid in seen:
            raise InputError(path, f"radar.sensors: sensor id {sid} given twice")
        seen.add(sid)
        fov = _num(path, s, "fov_deg", 80.0)
        rng = _num(path, s, "range_m", 10.0)
        if not (0 < fov <= 360) or rng <= 0:
            raise InputError(path, f"radar.sensors[{i}]: fov_deg in (0, 360] and range_m > 0")
        channel = s.get("channel")
        if channel is not None and (
            not isinstance(channel, str) or not channel or any(c.isspace() for c in channel)
        ):
            raise InputError(
                path, f"radar.sensors[{i}].channel must be a CAN interface name, not {channel!r}"
            )
        sensors.append(
            SensorMount(
                id=sid,
                x_m=_num(path, s, "x", 0.0),
                y_m=_num(path, s, "y", 0.0),
                yaw_deg=_num(path, s, "yaw_deg", 0.0),
                fov_deg=fov,
                range_m=rng,
                channel=channel,
            )
        )
    named = [s for s in sensors if s.channel is not None]
    if named and len(named) != len(sensors):
        blind = next(s for s in sensors if s.channel is None)
        raise InputError(
            path,
            f"radar.sensors: sensor {blind.id} names no channel but sensor {named[0].id} names "
            f"'{named[0].channel}': name the CAN channel of every sensor, or of none",
        )
    dbc = radar.get("dbc")
    if dbc is not None:
        dbc_path = Path(str(dbc))
        if not dbc_path.is_absolute():
            dbc_path = path.parent / dbc_path
        dbc = str(dbc_path)
    options = {k: v for k, v in radar.items() if k not in ("profile", "dbc", "sensors")}
    profile = RadarProfileConfig(
        name=str(radar.get("profile", DEFAULT_PROFILE)), dbc=dbc, options=options, source=str(path)
    )
    return VehicleConfig(
        vehicle_id=vehicle_id,
        antenna_x_m=_num(path, gps, "antenna_x", 0.0),
        antenna_y_m=_num(path, gps, "antenna_y", 0.0),
        radar=profile,
        sensors=tuple(sensors),
        source=str(path),
    )


def load_vehicle(path: str | Path) -> VehicleConfig:
    path = Path(path)
    text = read_text_file(path)
    return parse_vehicle(text, path)


def vehicle_to_toml(v: VehicleConfig) -> str:
    """Writes the vehicle file back (the simulator and `parkagent record` use it)."""
    lines = [
        "[vehicle]",
        f'id = "{v.vehicle_id}"',
        "",
        "[gps]",
        f"antenna_x = {v.antenna_x_m!r}",
        f"antenna_y = {v.antenna_y_m!r}",
        "",
        "[radar]",
        f'profile = "{v.radar.name}"',
    ]
    if v.radar.dbc:
        lines.append(f"dbc = {_toml_value(v.radar.dbc)}")
    for key, value in (v.radar.options or {}).items():
        lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    for s in v.sensors:
        lines += [
            "",
            "[[radar.sensors]]",
            f"id = {s.id}",
            f"x = {s.x_m!r}",
            f"y = {s.y_m!r}",
            f"yaw_deg = {s.yaw_deg!r}",
            f"fov_deg = {s.fov_deg!r}",
            f"range_m = {s.range_m!r}",
        ]
        if s.channel is not None:
            lines.append(f"channel = {_toml_value(s.channel)}")
    return "\n".join(lines) + "\n"


def _toml_key(key: str) -> str:
    return key if key and all(c.isalnum() or c in "_-" for c in key) else _toml_value(key)


def _toml_value(v) -> str:
    """A profile option's value in TOML (strings, numbers, booleans, lists, tables)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ValueError(f"cannot write {v!r} to a vehicle file")
