import io
import json
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest

from agent.car.message import build_message
from agent.car.points import Poses, ProjectedPoints, Segment
from agent.model.errors import InputError
from agent.model.messages import MessageWriter, iter_messages, read_messages
from agent.model.projection import UtmProjection


@dataclass
class J:
    id: str
    occupied: bool
    p_occupied: float


@dataclass
class G:
    start_xy: tuple
    end_xy: tuple
    length_m: float
    free_spaces: int


@dataclass
class C:
    center_xy: tuple
    points: int


@dataclass
class R:
    stalls: list
    gaps: list
    clusters: list


PROJ = UtmProjection.for_point(42.2931, -83.7161)
X0, Y0 = (float(v) for v in PROJ.forward(42.2931, -83.7161))


def segment(heading_rad: float) -> Segment:
    t = np.arange(0, 10, 0.1) + 1.7e9
    n = t.size
    poses = Poses(t, X0 + np.zeros(n), Y0 + np.zeros(n), np.full(n, heading_rad), np.ones(n))
    z = np.zeros(5)
    pts = ProjectedPoints(z, z, z, z, z, np.zeros(5, np.int16), np.ones(5, np.int8), z, z, z)
    return Segment(0, pts, poses, "end")


def result() -> R:
    return R(
        stalls=[J("A-001", True, 0.93), J("A-002", False, 0.1)],
        gaps=[G((X0, Y0), (X0 + 7.9, Y0), 7.9, 2)],
        clusters=[C((X0 + 1, Y0 + 1), 152)],
    )


def test_message_fields_follow_interfaces():
    msg = build_message("probe-01", 3, segment(0.0), result(), PROJ)
    assert msg["schema"] == "parkagent.occupancy/1"
    assert msg["segment"]["id"] == "probe-01-000003"
    assert msg["segment"]["points"] == 5
    # Heading east on the grid, seen from true north: 90 + convergence (about -1.8 here).
    assert msg["segment"]["heading_deg"] == pytest.approx(90 - 1.83, abs=0.05)
    lon, lat = msg["gaps"][0]["start"]
    assert lon == pytest.approx(-83.7161, abs=1e-6) and lat == pytest.approx(42.2931, abs=1e-6)
    # 7.9 m east along the grid is about 7.9 m on the ground.
    elon = msg["gaps"][0]["end"][0]
    assert (elon - lon) * 111320 * np.cos(np.radians(42.2931)) == pytest.approx(7.9, rel=0.01)
    assert msg["stalls"][0] == {"id": "A-001", "occupied": True, "p_occupied": 0.93}


@pytest.mark.parametrize("fmt", ["msgpack", "jsonl"])
def test_stream_round_trip(tmp_path, fmt):
    buf = io.BytesIO()
    w = MessageWriter(buf, fmt)
    msgs = [build_message("probe-01", s, segment(1.0), result(), PROJ) for s in (1, 2, 3)]
    for m in msgs:
        w.write(m)
    p = tmp_path / f"m.{fmt}"
    p.write_bytes(buf.getvalue())
    back = read_messages(p)
    assert [m["seq"] for m in back] == [1, 2, 3]
    assert back == json.loads(json.dumps(msgs))
    if fmt == "msgpack":
        # A plain msgpack reader (another program) reads the same stream.
        assert list(msgpack.Unpacker(io.BytesIO(buf.getvalue())))[2]["seq"] == 3


def test_broken_streams_name_the_file_and_line(tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"seq": 1}\n{"seq": \n')
    with pytest.raises(InputError) as e:
        read_messages(bad)
    assert e.value.line == 2 and str(bad) in str(e.value)
    with pytest.raises(InputError):
        list(iter_messages(msgpack.packb([1, 2]), "x"))
    with pytest.raises(InputError, match="no such file"):
        read_messages(tmp_path / "missing.msgpack")
