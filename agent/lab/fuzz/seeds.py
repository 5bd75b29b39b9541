"""Real inputs to mutate: what the car's sources and the fleet really send.

Everything is made here, deterministically, from the project's own encoders (the radar
profile encodes object cycles as the sensor sends them, python-can writes the log
formats, the message builder's field layout), so the fuzzer needs no file beside the
package. Where the repository's recorded trips are at hand (replay_logs/), their first
lines are added: a real receiver's NMEA and a real bus's frames.
"""

from __future__ import annotations

import functools
import io
import tempfile
from pathlib import Path

import msgpack
import numpy as np

from agent.car.io.candump import format_candump
from agent.car.radar.profile import load_profile
from agent.model.auth import sign
from agent.model.vehicle import RadarProfileConfig

KEY = b"k" * 32  # the fuzz fleet's one vehicle key
VEHICLE_ID = "probe-01"
T0 = 1_715_695_200.0
_REPO_LOGS = Path(__file__).resolve().parents[2] / "replay_logs" / "pilot"

# A generic-profile DBC: Toyota-style object tracks (like opendbc's toyota_adas.dbc).
GENERIC_DBC = """VERSION ""
BU_: RADAR
BO_ 528 TRACK_A_0: 8 RADAR
 SG_ LONG_DIST : 7|13@0+ (0.04,0) [0|327.64] "m" XXX
 SG_ LAT_DIST : 10|11@0- (0.04,0) [-40.96|40.92] "m" XXX
 SG_ REL_SPEED : 40|16@1- (0.025,0) [-819.2|819.175] "m/s" XXX
 SG_ VALID : 63|1@0+ (1,0) [0|1] "" XXX
BO_ 529 TRACK_A_1: 8 RADAR
 SG_ LONG_DIST : 7|13@0+ (0.04,0) [0|327.64] "m" XXX
 SG_ LAT_DIST : 10|11@0- (0.04,0) [-40.96|40.92] "m" XXX
 SG_ REL_SPEED : 40|16@1- (0.025,0) [-819.2|819.175] "m/s" XXX
 SG_ VALID : 63|1@0+ (1,0) [0|1] "" XXX
"""
GENERIC_OPTIONS = {
    "object_messages": "TRACK_A_\\d+",
    "x_signal": "LONG_DIST",
    "y_signal": "LAT_DIST",
    "y_positive": "right",
    "vx_signal": "REL_SPEED",
    "vy_signal": "REL_SPEED",
    "valid_signal": "VALID",
}


def _repo_lines(name: str, n: int) -> list[str]:
    p = _REPO_LOGS / name
    if not p.is_file():
        return []
    with open(p, encoding="ascii", errors="replace") as f:
        return [next(f, "").rstrip("\n") for _ in range(n)]


@functools.cache
def workdir() -> Path:
    """A directory of the process's own for files the targets need (a DBC, databases)."""
    return Path(tempfile.mkdtemp(prefix="parkagent-fuzz-"))


@functools.cache
def profiles() -> dict:
    """name -> RadarProfile: the shipped Conti ARS/SRR one and a generic one."""
    dbc = workdir() / "generic.dbc"
    dbc.write_text(GENERIC_DBC)
    return {
        "conti": load_profile(RadarProfileConfig(), [0, 1, 2, 3]),
        "generic": load_profile(RadarProfileConfig("generic", str(dbc), GENERIC_OPTIONS), [2]),
    }


@functools.cache
def radar_frames(profile: str) -> tuple[tuple[float, int, bytes], ...]:
    """A few cycles of real protocol frames: (t, FrameBatch can_id, payload)."""
    prof = profiles()[profile]
    sensors = [0, 1] if profile == "conti" else [2]
    rng = np.random.default_rng(7)
    out = []
    t = T0
    for cycle in range(3):
        for s in sensors:
            k = int(rng.integers(0, 4 if profile == "conti" else 3))
            x, y = rng.uniform(0.5, 9.0, k), rng.uniform(-5.0, 5.0, k)
            objs = {"dist_long_m": x, "dist_lat_m": y, "rcs_dbsm": rng.uniform(-5, 20, k)}
            if profile == "generic":
                objs = {"x_m": x, "y_m": y}
            for can_id, payload in prof.encode_cycle(s, cycle, objs):
                out.append((round(t, 6), int(can_id), bytes(payload)))
                t += 0.0007
        t += 0.07
    return tuple(out)


@functools.cache
def candump_text() -> bytes:
    fr = radar_frames("conti")
    text = format_candump(
        np.array([f[0] for f in fr]), np.array([f[1] for f in fr]), [f[2] for f in fr]
    )
    extra = _repo_lines("radar.log", 40)
    return text + ("\n".join(extra) + "\n").encode() if extra else text


@functools.cache
def log_file(fmt: str) -> bytes:
    """The seed frames as python-can writes .asc, .blf or .trc."""
    import can

    path = workdir() / f"seed.{fmt}"
    writer = can.Logger(str(path))
    try:
        for t, cid, payload in radar_frames("conti")[:40]:
            writer.on_message_received(
                can.Message(
                    timestamp=t,
                    arbitration_id=cid & 0x1FFFFFFF,
                    is_extended_id=bool(cid & 0x80000000),
                    data=payload,
                )
            )
    finally:
        writer.stop()
    return path.read_bytes()


def _nmea(body: str) -> str:
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"${body}*{c:02X}"


@functools.cache
def nmea_lines() -> tuple[str, ...]:
    """An epoch-by-epoch drive as a receiver prints it, with host-time prefixes, and the
    other sentences the parser takes (HDT, THS, VTG, ZDA) and ignores (GSA, GSV)."""
    lines = []
    for i in range(12):
        t = 140000.0 + 0.1 * i
        hms = f"{int(t // 10000):02d}{int(t // 100 % 100):02d}{t % 100:05.2f}"
        lat = f"4218.{1914 + 3 * i:05d}"
        host = f"({T0 + 0.1 * i + 0.012:.6f}) "
        lines.append(host + _nmea(f"GNRMC,{hms},A,{lat},N,08342.30050,W,4.1,77.3,140524,,,A"))
        lines.append(host + _nmea(f"GNGGA,{hms},{lat},N,08342.30050,W,1,11,0.73,262.6,M,-34.5,M,,"))
    lines += [
        _nmea("GPHDT,77.5,T"),
        _nmea("GPTHS,77.5,A"),
        _nmea("GPVTG,77.3,T,,M,8.0,N,14.8,K,A"),
        _nmea("GPZDA,140001.00,14,05,2024,00,00"),
        _nmea("GNGSA,A,3,05,12,15,18,20,24,25,29,,,,,1.16,0.73,0.95"),
        "!AIVDM,1,1,,A,15MgK45P3@G?fl0E`JbR0OwT0@MS,0*4E",
    ]
    return tuple(lines + _repo_lines("gps.nmea", 30))


GPSD_LINES = (
    b'{"class":"VERSION","release":"3.22","rev":"3.22","proto_major":3,"proto_minor":14}',
    b'{"class":"TPV","device":"/dev/ttyUSB0","mode":3,"time":"2024-05-14T14:00:00.000Z",'
    b'"lat":42.30031900,"lon":-83.70500833,"alt":262.600,"track":77.3000,"speed":2.108}',
    b'{"class":"TPV","device":"/dev/ttyUSB0","mode":2,"time":"2024-05-14T14:00:00.100Z",'
    b'"lat":42.30032,"lon":-83.70499,"track":77.31,"speed":2.11}',
    b'{"class":"SKY","device":"/dev/ttyUSB0","satellites":[{"PRN":5,"el":43,"az":62,"ss":38,'
    b'"used":true}]}',
    b'{"class":"TPV","mode":1}',
)

VEHICLE_TOML = """\
[vehicle]
id = "probe-01"

[gps]
antenna_x = -0.3
antenna_y = 0.0

[radar]
profile = "conti-ars-srr"
cycle_timeout_s = 0.5

[[radar.sensors]]
id = 0
x = 2.25
y = 0.76
yaw_deg = 45.0
fov_deg = 80.0
range_m = 10.0

[[radar.sensors]]
id = 1
x = 2.25
y = -0.76
yaw_deg = -45.0
"""

CONFIG_TOML = """\
[vehicle]
file = "vehicle.toml"

[map]
file = "map.geojson"

[can]
interface = "socketcan"
channel = "can0"
bitrate = 500000

[gps]
source = "serial"
device = "/dev/ttyUSB0"
baud = 115200
loss_s = 3.0

[sinks]
spool = true
"""


def stall_map_text() -> str:
    import json

    feats = []
    for i in range(4):
        x0 = -83.7047 + 3e-5 * i
        ring = [[x0, 42.3003], [x0 + 3e-5, 42.30031], [x0 + 3e-5, 42.30036], [x0, 42.30035]]
        feats.append(
            {
                "type": "Feature",
                "properties": {"id": f"P-{i + 1:03d}", "kind": "perpendicular"},
                "geometry": {"type": "Polygon", "coordinates": [[*ring, ring[0]]]},
            }
        )
    feats.append(
        {
            "type": "Feature",
            "id": 4242,
            "properties": {"amenity": "parking_space", "type": "way", "orientation": "diagonal"},
            "geometry": {
                "type": "Polygon",
                "coordinates": [
                    [[-83.7, 42.3], [-83.69995, 42.3], [-83.69995, 42.30002], [-83.7, 42.3]]
                ],
            },
        }
    )
    return json.dumps({"type": "FeatureCollection", "features": feats})


TRUTH_JSON = (
    '{"stalls": [{"id": "P-001", "occupied": true}, {"id": "P-002", "occupied": false}],'
    ' "intervals": [{"id": "P-003", "occupied": [[1715695200.0, 1715695230.0]]}],'
    ' "passed": ["P-001", "P-002", "P-003"]}'
)


def message(seq: int = 1, t_end: float = T0 + 30.0) -> dict:
    """An occupancy message as agent.model.messages.build_message writes it."""
    return {
        "schema": "parkagent.occupancy/1",
        "vehicle_id": VEHICLE_ID,
        "seq": seq,
        "segment": {
            "id": f"{VEHICLE_ID}-{seq:06d}",
            "t_start": t_end - 30.0,
            "t_end": t_end,
            "points": 812,
            "heading_deg": 77.3,
        },
        "stalls": [
            {"id": "P-001", "occupied": True, "p_occupied": 0.93},
            {"id": "P-002", "occupied": False, "p_occupied": 0.08},
        ],
        "gaps": [
            {
                "start": [-83.7046529, 42.3003076],
                "end": [-83.7046217, 42.3003133],
                "length_m": 2.61,
                "free_spaces": 1,
            }
        ],
        "clusters": [{"center": [-83.7046841, 42.3003019], "points": 210}],
    }


def signed(msg: dict) -> dict:
    return sign(msg, KEY)


def message_stream(n: int = 3) -> bytes:
    buf = io.BytesIO()
    for i in range(1, n + 1):
        buf.write(msgpack.packb(signed(message(i, T0 + 30.0 * i)), use_bin_type=True))
    return buf.getvalue()
