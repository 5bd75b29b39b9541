#!/usr/bin/env python3
"""Generates dbc/conti_ars_srr.dbc: the Continental ARS408-21 / ARS404 / SRR308-21 CAN protocol.

Run `python dbc/generate_dbc.py` (writes the DBC beside this script) or
`python dbc/generate_dbc.py OUT.dbc`. The DBC is checked in; this script is kept so that it can
be regenerated instead of hand-edited.

Layout as given in docs/formats.md §1 (CAN protocol; it wins over every other source): classic CAN,
11-bit ids, every signal big-endian (Motorola, `@0` with the DBC's Motorola start bit, i.e. the
bit number of the signal's most significant bit) and unsigned. Each sensor id s in 0..7 shifts
every message id by 0x10 * s, so one DBC carries all eight sensors as `<Name>_S<s>`.

The messages that docs/formats.md does not spell out (radar configuration and state, vehicle
inputs, version, cluster list, object warning) follow the layout of the ARS408 technical
documentation as the public drivers decode it; cross-checked against the real recording in
tests/data/ars408/ where those messages occur (0x201, 0x300, 0x301, 0x700).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

N_SENSORS = 8


@dataclass(frozen=True)
class Sig:
    name: str
    start: int  # DBC Motorola start bit (the MSB)
    length: int
    scale: float = 1.0
    offset: float = 0.0
    minimum: float | None = None  # default: the raw range mapped through scale/offset
    maximum: float | None = None
    unit: str = ""
    values: tuple[tuple[int, str], ...] = ()
    comment: str = ""


@dataclass(frozen=True)
class Msg:
    name: str
    base_id: int
    dlc: int
    sender: str
    signals: tuple[Sig, ...]
    comment: str = ""
    cycle_ms: int = 0


DYNPROP = (
    (0, "moving"),
    (1, "stationary"),
    (2, "oncoming"),
    (3, "stationary candidate"),
    (4, "unknown"),
    (5, "crossing stationary"),
    (6, "crossing moving"),
    (7, "stopped"),
)
PROB_OF_EXIST = (
    (0, "invalid"),
    (1, "<25%"),
    (2, "<50%"),
    (3, "<75%"),
    (4, "<90%"),
    (5, "<99%"),
    (6, "<99.9%"),
    (7, "<=100%"),
)
MEAS_STATE = (
    (0, "deleted"),
    (1, "new"),
    (2, "measured"),
    (3, "predicted"),
    (4, "deleted for merge"),
    (5, "new from merge"),
)
CLASS = (
    (0, "point"),
    (1, "car"),
    (2, "truck"),
    (3, "pedestrian"),
    (4, "motorcycle"),
    (5, "bicycle"),
    (6, "wide"),
    (7, "reserved"),
)
VALID = ((0, "invalid"), (1, "valid"))
OFF_ON = ((0, "inactive"), (1, "active"))
RMS = "coded standard deviation (index into the sensor manual's table)"

MESSAGES: tuple[Msg, ...] = (
    # --- configuration and state -------------------------------------------------------------
    Msg(
        "RadarCfg",
        0x200,
        8,
        "Vehicle",
        (
            Sig("MaxDistance_valid", 0, 1, values=VALID),
            Sig("SensorID_valid", 1, 1, values=VALID),
            Sig("RadarPower_valid", 2, 1, values=VALID),
            Sig("OutputType_valid", 3, 1, values=VALID),
            Sig("SendQuality_valid", 4, 1, values=VALID),
            Sig("SendExtInfo_valid", 5, 1, values=VALID),
            Sig("SortIndex_valid", 6, 1, values=VALID),
            Sig("StoreInNVM_valid", 7, 1, values=VALID),
            Sig("MaxDistance", 15, 10, 2, 0, 0, 2046, "m"),
            Sig("SensorID", 34, 3, maximum=7),
            Sig("OutputType", 36, 2, values=((0, "none"), (1, "objects"), (2, "clusters"))),
            Sig(
                "RadarPower",
                39,
                3,
                values=((0, "standard"), (1, "-3dB gain"), (2, "-6dB gain"), (3, "-9dB gain")),
            ),
            Sig("CtrlRelay_valid", 40, 1, values=VALID),
            Sig("CtrlRelay", 41, 1, values=OFF_ON),
            Sig("SendQuality", 42, 1, values=OFF_ON),
            Sig("SendExtInfo", 43, 1, values=OFF_ON),
            Sig(
                "SortIndex",
                46,
                3,
                values=((0, "no sorting"), (1, "sorted by range"), (2, "sorted by RCS")),
            ),
            Sig("StoreInNVM", 47, 1, values=OFF_ON),
            Sig("RCS_Threshold_valid", 48, 1, values=VALID),
            Sig("RCS_Threshold", 51, 3, values=((0, "standard"), (1, "high sensitivity"))),
        ),
        "Sensor configuration, sent by the vehicle (or a configuration tool) to the radar.",
    ),
    Msg(
        "RadarState",
        0x201,
        8,
        "Radar",
        (
            Sig("NVMwriteStatus", 7, 1, values=((0, "failed"), (1, "successful"))),
            Sig("NVMReadStatus", 6, 1, values=((0, "failed"), (1, "successful"))),
            Sig("MaxDistanceCfg", 15, 10, 2, 0, 0, 2046, "m"),
            Sig("PersistentError", 21, 1, values=((0, "no error"), (1, "error active"))),
            Sig("Interference", 20, 1, values=((0, "no interference"), (1, "interference"))),
            Sig("TemperatureError", 19, 1, values=((0, "no error"), (1, "error active"))),
            Sig("TemporaryError", 18, 1, values=((0, "no error"), (1, "error active"))),
            Sig("VoltageError", 17, 1, values=((0, "no error"), (1, "error active"))),
            Sig("RadarPowerCfg", 25, 3),
            Sig("SensorID", 34, 3, maximum=7),
            Sig("SortIndex", 38, 3),
            Sig("CtrlRelayCfg", 41, 1, values=OFF_ON),
            Sig("OutputTypeCfg", 43, 2, values=((0, "none"), (1, "objects"), (2, "clusters"))),
            Sig("SendQualityCfg", 44, 1, values=OFF_ON),
            Sig("SendExtInfoCfg", 45, 1, values=OFF_ON),
            Sig(
                "MotionRxState",
                47,
                2,
                values=(
                    (0, "input ok"),
                    (1, "speed missing"),
                    (2, "yaw rate missing"),
                    (3, "speed and yaw rate missing"),
                ),
            ),
            # Same bits (58..60) as the Intel 58|3 some DBCs give it; kept Motorola like the rest.
            Sig("RCS_Threshold", 60, 3, values=((0, "standard"), (1, "high sensitivity"))),
        ),
        "Sensor health and active configuration.",
        1000,
    ),
    # --- vehicle inputs to the radar -----------------------------------------------------------
    Msg(
        "SpeedInformation",
        0x300,
        2,
        "Vehicle",
        (
            Sig(
                "SpeedDirection",
                7,
                2,
                values=((0, "standstill"), (1, "forward"), (2, "backward"), (3, "reserved")),
            ),
            Sig("Speed", 4, 13, 0.02, 0, 0, 163.8, "m/s"),
        ),
        "Vehicle speed, sent by the vehicle to the radar.",
    ),
    Msg(
        "YawRateInformation",
        0x301,
        2,
        "Vehicle",
        (Sig("YawRate", 7, 16, 0.01, -327.68, -327.68, 327.68, "deg/s"),),
        "Vehicle yaw rate (counter-clockwise positive), sent by the vehicle to the radar.",
    ),
    # --- cluster list ------------------------------------------------------------------------
    Msg(
        "Cluster_0_Status",
        0x600,
        5,
        "Radar",
        (
            Sig("NofClustersNear", 7, 8, maximum=255),
            Sig("NofClustersFar", 15, 8, maximum=255),
            Sig("MeasCounter", 23, 16, maximum=65535),
            Sig("InterfaceVersion", 39, 4, maximum=15),
        ),
        "Start of a cluster-list cycle (cluster output mode).",
    ),
    Msg(
        "Cluster_1_General",
        0x701,
        8,
        "Radar",
        (
            Sig("ID", 7, 8, maximum=255),
            Sig("DistLong", 15, 13, 0.2, -500, -500, 1138.2, "m"),
            Sig("DistLat", 17, 10, 0.2, -102.3, -102.3, 102.3, "m"),
            Sig("VrelLong", 39, 10, 0.25, -128, -128, 127.75, "m/s"),
            Sig("VrelLat", 45, 9, 0.25, -64, -64, 63.75, "m/s"),
            Sig("DynProp", 50, 3, values=DYNPROP),
            Sig("RCS", 63, 8, 0.5, -64, -64, 63.5, "dBm2"),
        ),
        "One cluster (raw reflection) of the cluster list.",
    ),
    Msg(
        "Cluster_2_Quality",
        0x702,
        5,
        "Radar",
        (
            Sig("ID", 7, 8, maximum=255),
            Sig("DistLong_rms", 15, 5, comment=RMS),
            Sig("DistLat_rms", 10, 5, comment=RMS),
            Sig("VrelLong_rms", 21, 5, comment=RMS),
            Sig("VrelLat_rms", 16, 5, comment=RMS),
            Sig("Pdh0", 26, 3, comment="false alarm probability class"),
            Sig("InvalidState", 39, 5),
            Sig("AmbigState", 34, 3),
        ),
        "Quality of one cluster.",
    ),
    # --- object list (docs/formats.md §1, CAN protocol) ------------------------------------------
    Msg(
        "Obj_0_Status",
        0x60A,
        4,
        "Radar",
        (
            Sig("NofObjects", 7, 8, maximum=255, comment="Obj_1_General frames that follow"),
            Sig("MeasCounter", 15, 16, maximum=65535),
            Sig("InterfaceVersion", 31, 4, maximum=15),
        ),
        "Start of an object-list measurement cycle.",
    ),
    Msg(
        "Obj_1_General",
        0x60B,
        8,
        "Radar",
        (
            Sig("ID", 7, 8, maximum=255),
            Sig("DistLong", 15, 13, 0.2, -500, -500, 1138.2, "m", comment="forward"),
            Sig("DistLat", 18, 11, 0.2, -204.6, -204.6, 204.8, "m", comment="left positive"),
            Sig("VrelLong", 39, 10, 0.25, -128, -128, 127.75, "m/s"),
            Sig("VrelLat", 45, 9, 0.25, -64, -64, 63.75, "m/s"),
            Sig("DynProp", 50, 3, values=DYNPROP),
            Sig("RCS", 63, 8, 0.5, -64, -64, 63.5, "dBm2"),
        ),
        "Position and velocity of one object.",
    ),
    Msg(
        "Obj_2_Quality",
        0x60C,
        7,
        "Radar",
        (
            Sig("ID", 7, 8, maximum=255),
            Sig("DistLong_rms", 15, 5, comment=RMS),
            Sig("DistLat_rms", 10, 5, comment=RMS),
            Sig("VrelLong_rms", 21, 5, comment=RMS),
            Sig("VrelLat_rms", 16, 5, comment=RMS),
            Sig("ArelLong_rms", 27, 5, comment=RMS),
            Sig("Orientation_rms", 33, 5, comment=RMS),
            Sig("ArelLat_rms", 38, 5, comment=RMS),
            Sig("MeasState", 52, 3, values=MEAS_STATE),
            Sig("ProbOfExist", 55, 3, values=PROB_OF_EXIST),
        ),
        "Quality of one object (sent when RadarCfg SendQuality is on).",
    ),
    Msg(
        "Obj_3_Extended",
        0x60D,
        8,
        "Radar",
        (
            Sig("ID", 7, 8, maximum=255),
            Sig("ArelLong", 15, 11, 0.01, -10, -10, 10.47, "m/s2"),
            Sig("ArelLat", 20, 9, 0.01, -2.5, -2.5, 2.61, "m/s2"),
            Sig("Class", 26, 3, values=CLASS),
            Sig("OrientationAngle", 39, 10, 0.4, -180, -180, 229.2, "deg"),
            Sig("Length", 55, 8, 0.2, 0, 0, 51, "m"),
            Sig("Width", 63, 8, 0.2, 0, 0, 51, "m"),
        ),
        "Extended information of one object (sent when RadarCfg SendExtInfo is on).",
    ),
    Msg(
        "Obj_4_Warning",
        0x60E,
        4,
        "Radar",
        (
            Sig("ID", 7, 8, maximum=255),
            Sig("CollDetRegionBitfield", 15, 8, maximum=255),
        ),
        "Collision-detection warning for one object (collision detection enabled).",
    ),
    Msg(
        "VersionID",
        0x700,
        4,
        "Radar",
        (
            Sig("MajorRelease", 7, 8, maximum=255),
            Sig("MinorRelease", 15, 8, maximum=255),
            Sig("PatchLevel", 23, 8, maximum=255),
            Sig("ExtendedRange", 25, 1, values=((0, "standard range"), (1, "extended range"))),
            Sig("CountryCode", 24, 1, values=((0, "international"), (1, "restricted"))),
        ),
        "Software version of the sensor.",
    ),
)


def _num(x: float) -> str:
    """A DBC number: integers without a decimal point, others in the shortest exact form."""
    if float(x).is_integer():
        return str(int(x))
    return repr(float(x))


def _range(s: Sig) -> tuple[float, float]:
    lo = s.offset
    hi = s.offset + s.scale * ((1 << s.length) - 1)
    return (lo if s.minimum is None else s.minimum, hi if s.maximum is None else s.maximum)


def render() -> str:
    out = [
        'VERSION "parkagent conti_ars_srr 1"',
        "",
        "NS_ :",
        "    CM_",
        "    BA_DEF_",
        "    BA_",
        "    VAL_",
        "",
        "BS_:",
        "",
        "BU_: Radar Vehicle",
        "",
    ]
    comments: list[str] = []
    values: list[str] = []
    attrs: list[str] = []
    for s_id in range(N_SENSORS):
        for m in MESSAGES:
            can_id = m.base_id + 0x10 * s_id
            name = f"{m.name}_S{s_id}"
            receiver = "Vehicle" if m.sender == "Radar" else "Radar"
            out.append(f"BO_ {can_id} {name}: {m.dlc} {m.sender}")
            for s in m.signals:
                lo, hi = _range(s)
                out.append(
                    f" SG_ {s.name} : {s.start}|{s.length}@0+ ({_num(s.scale)},{_num(s.offset)})"
                    f' [{_num(lo)}|{_num(hi)}] "{s.unit}" {receiver}'
                )
                if s.values:
                    vals = " ".join(f'{v} "{t}"' for v, t in s.values)
                    values.append(f"VAL_ {can_id} {s.name} {vals} ;")
                if s.comment:
                    comments.append(f'CM_ SG_ {can_id} {s.name} "{s.comment}";')
            out.append("")
            if m.comment:
                comments.append(f'CM_ BO_ {can_id} "{m.comment} Sensor id {s_id}.";')
            if m.cycle_ms:
                attrs.append(f'BA_ "GenMsgCycleTime" BO_ {can_id} {m.cycle_ms};')
    out.append(
        'CM_ "Continental ARS408-21 / ARS404 / SRR308-21 object and cluster list protocol, '
        'sensor ids 0..7 (MsgId = MsgId_0 + 0x10 * s). Generated by dbc/generate_dbc.py.";'
    )
    out += comments
    out.append('BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;')
    out.append('BA_DEF_DEF_ "GenMsgCycleTime" 0;')
    out += attrs
    out += values
    return "\n".join(out) + "\n"


def main(argv: list[str]) -> int:
    path = Path(argv[1]) if len(argv) > 1 else Path(__file__).resolve().parent / "conti_ars_srr.dbc"
    path.write_text(render(), encoding="ascii")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
