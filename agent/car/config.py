"""The daemon's configuration file (/etc/parkagent/agent.toml; keys documented in
systemd/parkagent.toml.example). Command-line flags override it.

A mistake in the file (an unknown section or key, a wrong type, a value out of range)
stops the agent at start with one line naming the file and the key (exit status 2),
rather than running with a silently ignored setting: a typo in ``[gps] device`` would
otherwise look like a dead receiver. The ``[sinks]`` table is checked by
``agent.car.sinks.sinks_from_config``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from agent.car.segmenter import GPS_LOSS_S
from agent.car.sinks import SINK_KEYS
from agent.model.bounds import parse_toml
from agent.model.errors import InputError
from agent.model.tomlkeys import check_tables


@dataclass
class AgentConfig:
    vehicle_file: Path | None = None
    map_file: Path | None = None
    state_dir: Path | None = None
    can_interface: str = "socketcan"
    can_channel: str = "can0"
    # The interface that carries each channel the vehicle file's sensors name (default: the
    # interface of that name).
    can_channels: dict[str, str] = field(default_factory=dict)
    can_bitrate: int | None = None
    gps_source: str = "serial"  # serial | gpsd | none
    gps_device: str = "/dev/ttyUSB0"
    gps_baud: int = 9600
    gpsd_host: str = "127.0.0.1"
    gpsd_port: int = 2947
    gps_loss_s: float = GPS_LOSS_S  # agent.car.segmenter says why
    key_file: Path | None = None  # the vehicle's HMAC key (agent.model.auth's key file)
    calibration_file: Path | None = None  # measured error rates: the car keeps its own map
    own_map: str = "own_map.geojson"  # relative to the state directory
    sinks: dict = field(default_factory=lambda: {"spool": True})
    where: str = "<defaults>"


# section -> key -> (attribute, accepted types, check or None)
def _rate(v) -> bool:
    return 0 < v <= 100_000_000  # bit/s and baud: no bus or serial line is faster


def _seconds(v) -> bool:
    return 0 < v <= 86400.0  # finite, and less than a day (a float of 400 digits is not)


def _port(v) -> bool:
    return 0 < v < 65536


def _nonempty(v) -> bool:
    return bool(v.strip())


def _interface_map(v) -> bool:
    return all(
        isinstance(x, str) and x.strip() and not any(c.isspace() for c in x) for x in v.values()
    )


_KEYS: dict[str, dict[str, tuple[str, tuple, object]]] = {
    "vehicle": {"file": ("vehicle_file", (str,), _nonempty)},
    "map": {"file": ("map_file", (str,), None)},
    "state": {"dir": ("state_dir", (str,), None)},
    "can": {
        "interface": ("can_interface", (str,), _nonempty),
        "channel": ("can_channel", (str,), _nonempty),
        "bitrate": ("can_bitrate", (int,), _rate),
        "channels": ("can_channels", (dict,), _interface_map),
    },
    "gps": {
        "source": ("gps_source", (str,), lambda v: v in ("serial", "gpsd", "none")),
        "device": ("gps_device", (str,), _nonempty),
        "baud": ("gps_baud", (int,), _rate),
        "host": ("gpsd_host", (str,), _nonempty),
        "port": ("gpsd_port", (int,), _port),
        "loss_s": ("gps_loss_s", (int, float), _seconds),
    },
    "auth": {"key_file": ("key_file", (str,), None)},
    "fusion": {
        "calibration": ("calibration_file", (str,), None),
        "own_map": ("own_map", (str,), _nonempty),
    },
}
_WANT = {
    "source": "serial, gpsd or none",
    "bitrate": "a positive integer (bit/s, at most 100,000,000)",
    "baud": "a positive integer (at most 100,000,000)",
    "port": "a port number 1..65535",
    "loss_s": "a positive number of seconds (at most a day)",
    "channels": 'a table {CHANNEL = "IFACE"} of interface names',
}


def load_config(path: str | Path) -> AgentConfig:
    path = Path(path)
    text = ""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, not a config file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
    return parse_config(parse_toml(text, path), path, text)


def parse_config(doc: dict, path: str | Path, text: str = "") -> AgentConfig:
    """``text``: the file's text, for the line of an unknown key."""
    path = Path(path)
    where = str(path)
    cfg = AgentConfig(where=where)
    base = path.parent

    def rel(p: str) -> Path:
        q = Path(p)
        return q if q.is_absolute() else base / q

    for section in (*_KEYS, "sinks"):
        if not isinstance(doc.get(section, {}), dict):
            raise InputError(path, f"{section} must be a table ([{section}])")
    check_tables(doc, {**_KEYS, "sinks": {k: "" for k in SINK_KEYS}}, path, text)
    for section, keys in _KEYS.items():
        table = doc.get(section, {})
        for key, (attr, types, check) in keys.items():
            if key not in table:
                continue
            v = table[key]
            if isinstance(v, bool) or not isinstance(v, types):
                want = " or ".join(t.__name__ for t in types)
                raise InputError(
                    path, f"[{section}] {key} must be {want}, not {type(v).__name__} {v!r}"
                )
            if check is not None and not check(v):
                raise InputError(
                    path,
                    f"[{section}] {key} must be {_WANT.get(key, 'non-empty')}, not {str(v)[:40]!r}",
                )
            if attr in ("vehicle_file", "map_file", "key_file", "calibration_file"):
                v = rel(v) if v else None
            elif attr == "state_dir":
                v = Path(v) if v else None
            elif attr == "gps_loss_s":
                v = float(v)
            setattr(cfg, attr, v)
    if "sinks" in doc:
        if not isinstance(doc["sinks"], dict):
            raise InputError(path, "sinks must be a table ([sinks])")
        cfg.sinks = dict(doc["sinks"])
    return cfg
