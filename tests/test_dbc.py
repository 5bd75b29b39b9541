"""The project's DBC against docs/formats.md §1 (CAN protocol) and the real ARS408 recording."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import cantools
import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"
CORPUS_LOG = DATA / "ars408" / "candump.log"
DBC = REPO / "dbc" / "conti_ars_srr.dbc"

# docs/formats.md §1 (CAN protocol), copied by hand:
# name -> (start, length, scale, offset, min, max, unit)
SPEC = {
    (0x60A, "Obj_0_Status", 4): {
        "NofObjects": (7, 8, 1, 0, None, None, ""),
        "MeasCounter": (15, 16, 1, 0, None, None, ""),
        "InterfaceVersion": (31, 4, 1, 0, None, None, ""),
    },
    (0x60B, "Obj_1_General", 8): {
        "ID": (7, 8, 1, 0, None, None, ""),
        "DistLong": (15, 13, 0.2, -500, -500, 1138.2, "m"),
        "DistLat": (18, 11, 0.2, -204.6, -204.6, 204.8, "m"),
        "VrelLong": (39, 10, 0.25, -128, None, None, "m/s"),
        "VrelLat": (45, 9, 0.25, -64, None, None, "m/s"),
        "DynProp": (50, 3, 1, 0, None, None, ""),
        "RCS": (63, 8, 0.5, -64, None, None, None),
    },
    (0x60C, "Obj_2_Quality", 7): {
        "ID": (7, 8, 1, 0, None, None, ""),
        "DistLong_rms": (15, 5, 1, 0, None, None, ""),
        "DistLat_rms": (10, 5, 1, 0, None, None, ""),
        "VrelLong_rms": (21, 5, 1, 0, None, None, ""),
        "VrelLat_rms": (16, 5, 1, 0, None, None, ""),
        "ArelLong_rms": (27, 5, 1, 0, None, None, ""),
        "Orientation_rms": (33, 5, 1, 0, None, None, ""),
        "ArelLat_rms": (38, 5, 1, 0, None, None, ""),
        "MeasState": (52, 3, 1, 0, None, None, ""),
        "ProbOfExist": (55, 3, 1, 0, None, None, ""),
    },
    (0x60D, "Obj_3_Extended", 8): {
        "ID": (7, 8, 1, 0, None, None, ""),
        "ArelLong": (15, 11, 0.01, -10, None, None, "m/s2"),
        "ArelLat": (20, 9, 0.01, -2.5, None, None, "m/s2"),
        "Class": (26, 3, 1, 0, None, None, ""),
        "OrientationAngle": (39, 10, 0.4, -180, None, None, "deg"),
        "Length": (55, 8, 0.2, 0, None, None, "m"),
        "Width": (63, 8, 0.2, 0, None, None, "m"),
    },
}


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC), strict=True)


def test_generated_file_is_up_to_date():
    spec = importlib.util.spec_from_file_location("generate_dbc", REPO / "dbc" / "generate_dbc.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["generate_dbc"] = mod  # dataclasses look their module up there
    try:
        spec.loader.exec_module(mod)
    finally:
        del sys.modules["generate_dbc"]
    assert DBC.read_text(encoding="ascii") == mod.render()


@pytest.mark.parametrize("sensor", range(8))
def test_object_messages_follow_the_documented_layout(db, sensor):
    for (base, name, dlc), sigs in SPEC.items():
        m = db.get_message_by_name(f"{name}_S{sensor}")
        assert m.frame_id == base + 0x10 * sensor
        assert m.length == dlc
        assert {s.name for s in m.signals} == set(sigs)
        for sname, (start, length, scale, offset, lo, hi, unit) in sigs.items():
            s = m.get_signal_by_name(sname)
            assert (s.start, s.length) == (start, length), sname
            assert s.byte_order == "big_endian" and not s.is_signed, sname
            assert s.scale == pytest.approx(scale) and s.offset == pytest.approx(offset), sname
            if lo is not None:
                assert (s.minimum, s.maximum) == (pytest.approx(lo), pytest.approx(hi)), sname
            if unit:
                assert s.unit == unit, sname


def test_other_message_ids(db):
    for name, fid in [
        ("Obj_1_General_S3", 0x63B),
        ("RadarState_S1", 0x211),
        ("SpeedInformation_S0", 0x300),
        ("YawRateInformation_S0", 0x301),
        ("RadarCfg_S0", 0x200),
        ("Obj_4_Warning_S0", 0x60E),
        ("Cluster_0_Status_S0", 0x600),
        ("Cluster_1_General_S0", 0x701),
        ("VersionID_S0", 0x700),
        ("VersionID_S7", 0x770),
    ]:
        assert db.get_message_by_name(name).frame_id == fid
    rs = db.get_message_by_name("RadarState_S0").get_signal_by_name("SensorID")
    assert (rs.start, rs.length) == (34, 3)
    ids = [m.frame_id for m in db.messages]
    assert len(ids) == len(set(ids))  # the 0x10 shift never makes two messages collide


def test_value_tables(db):
    g = db.get_message_by_name("Obj_1_General_S0").get_signal_by_name("DynProp")
    assert {int(k): str(v) for k, v in g.choices.items()} == {
        0: "moving",
        1: "stationary",
        2: "oncoming",
        3: "stationary candidate",
        4: "unknown",
        5: "crossing stationary",
        6: "crossing moving",
        7: "stopped",
    }
    q = db.get_message_by_name("Obj_2_Quality_S2")
    assert str(q.get_signal_by_name("ProbOfExist").choices[0]) == "invalid"
    assert len(q.get_signal_by_name("ProbOfExist").choices) == 8
    assert str(q.get_signal_by_name("MeasState").choices[2]) == "measured"
    c = db.get_message_by_name("Obj_3_Extended_S0").get_signal_by_name("Class")
    assert [str(c.choices[i]) for i in range(7)] == [
        "point",
        "car",
        "truck",
        "pedestrian",
        "motorcycle",
        "bicycle",
        "wide",
    ]


def test_decodes_the_real_recording(db):
    seen: dict[str, int] = {}
    first: dict[str, dict] = {}
    for line in CORPUS_LOG.read_text().splitlines():
        frame = line.split()[2]
        cid, hexdata = frame.split("#")
        m = db.get_message_by_frame_id(int(cid, 16))
        v = m.decode(bytes.fromhex(hexdata), decode_choices=False)
        seen[m.name] = seen.get(m.name, 0) + 1
        first.setdefault(m.name, v)
    assert seen == {
        "Obj_0_Status_S0": 2001,
        "Obj_1_General_S0": 5609,
        "Obj_2_Quality_S0": 5609,
        "Obj_3_Extended_S0": 5609,
        "RadarState_S0": 144,
        "SpeedInformation_S0": 2881,
        "YawRateInformation_S0": 2881,
        "VersionID_S0": 144,
    }
    # 60B#5F5F2BCC80200193, the first object of the recording.
    g = first["Obj_1_General_S0"]
    assert g["ID"] == 95 and g["DynProp"] == 1
    assert g["DistLong"] == pytest.approx(109.0) and g["DistLat"] == pytest.approx(-10.2)
    assert g["RCS"] == pytest.approx(9.5)
    # The radar's state: factory max distance 250 m, sensor id 0, object output, with the
    # quality and extended frames enabled (which the recording indeed carries).
    rs = first["RadarState_S0"]
    assert (rs["MaxDistanceCfg"], rs["SensorID"], rs["OutputTypeCfg"]) == (250, 0, 1)
    assert rs["SendQualityCfg"] == 1 and rs["SendExtInfoCfg"] == 1
    v = first["VersionID_S0"]
    assert (v["MajorRelease"], v["MinorRelease"], v["PatchLevel"]) == (4, 30, 1)
    q = first["Obj_2_Quality_S0"]
    assert q["ID"] == 95 and q["ProbOfExist"] == 7 and q["MeasState"] == 2
    assert first["Obj_3_Extended_S0"]["Class"] == 1  # a car
