"""Sensors by channel: several buses carrying the same ids are several sensors (a candump log
of two Toyota radars on can0 and can1, through both log readers); what is refused and how it
is said (the vehicle file named, what to change); the live side's channel mapping."""

from __future__ import annotations

import queue
import shutil
from pathlib import Path

import numpy as np
import pytest

from agent.car.can_frames import FrameBatch
from agent.car.config import parse_config
from agent.car.io.candump import write_frames
from agent.car.io.canlog import read_can_log
from agent.car.radar import decoder as dec
from agent.car.radar.decoder import BusDecoders
from agent.car.radar.detections import Detections
from agent.car.radar.profile import load_radars
from agent.model.errors import InputError, SkipCounter
from agent.model.vehicle import load_vehicle, parse_vehicle

OPENDBC = Path(__file__).resolve().parent / "data" / "opendbc"

TOYOTA = """
[radar]
profile = "generic"
dbc = "toyota_adas.dbc"
object_messages = "TRACK_A_\\\\d+"
x_signal = "LONG_DIST"
y_signal = "LAT_DIST"
y_positive = "right"
vx_signal = "REL_SPEED"
valid_signal = "VALID"
{extra}
[[radar.sensors]]
id = 0
yaw_deg = 90.0
{ch0}
[[radar.sensors]]
id = 1
yaw_deg = -90.0
{ch1}
"""


def _vehicle(tmp_path: Path, extra: str = "", ch0='channel = "can0"', ch1='channel = "can1"'):
    shutil.copyfile(OPENDBC / "toyota_adas.dbc", tmp_path / "toyota_adas.dbc")
    path = tmp_path / "vehicle.toml"
    path.write_text(TOYOTA.format(extra=extra, ch0=ch0, ch1=ch1))
    return path


def _two_buses(tmp_path: Path) -> tuple[Path, dict]:
    """A log of two radars with the same ids, each on its bus: 20 cycles at 20 Hz."""
    veh = load_vehicle(_vehicle(tmp_path))
    setup = load_radars(veh.radar, veh.sensors)
    t, ids, payloads, chans = [], [], [], []
    truth = {0: [], 1: []}
    for k in range(20):
        for s, bus in ((0, setup.buses[0]), (1, setup.buses[1])):
            x = np.array([3.0 + k * 0.1, 6.0])
            y = np.array([1.0, -2.0 + s])
            truth[s].append((x, y))
            frames = bus.encode_cycle(s, k, {"x_m": x, "y_m": y, "vx_mps": [-5.0, -5.0]})
            for i, (cid, data) in enumerate(frames):
                t.append(100.0 + 0.05 * k + 0.002 * s + 0.0002 * i)
                ids.append(cid)
                payloads.append(data)
                chans.append(bus.channel)
    order = np.argsort(t, kind="stable")
    batch = FrameBatch.from_lists(
        [t[i] for i in order], [ids[i] for i in order], [payloads[i] for i in order],
        [chans[i] for i in order],
    )  # fmt: skip
    log = tmp_path / "radar.log"
    write_frames(log, batch)
    return log, truth


@pytest.mark.parametrize("fast", [True, False])
def test_two_buses_with_the_same_ids_are_two_sensors(tmp_path, fast):
    log, truth = _two_buses(tmp_path)
    text = log.read_text()
    assert " can0 210#" in text and " can1 210#" in text  # TRACK_A_0 on both buses
    veh = load_vehicle(tmp_path / "vehicle.toml")
    d = BusDecoders(load_radars(veh.radar, veh.sensors))
    got = Detections.concat([d.push(b) for b in read_can_log(log, SkipCounter(), fast=fast)])
    got = Detections.concat([got, d.flush()])
    assert d.skips.total() == 0
    assert d.cycles == 40
    for s in (0, 1):
        mine = got.take(got.sensor == s)
        assert len(mine) == 40  # 20 cycles x 2 objects: none of the other bus's
        want_x = np.concatenate([x for x, _ in truth[s]])
        want_y = np.concatenate([y for _, y in truth[s]])
        assert mine.dist_long_m == pytest.approx(want_x, abs=0.01)
        assert mine.dist_lat_m == pytest.approx(want_y, abs=0.04)
        assert mine.vrel_long_mps == pytest.approx(np.full(40, -5.0))
        assert np.isnan(mine.vrel_lat_mps).all()  # longitudinal only


def test_one_bus_configured_for_two_logged_buses_says_so(tmp_path):
    log, _ = _two_buses(tmp_path)
    # The two radars described without channels: refused, saying what to change.
    other = tmp_path / "nochannels"
    other.mkdir()
    path = _vehicle(other, ch0="", ch1="")
    v = load_vehicle(path)
    with pytest.raises(InputError, match="sensors 0, 1 on one bus") as e:
        load_radars(v.radar, v.sensors)
    assert str(e.value).startswith(str(path)) and "channel" in str(e.value)
    # One radar and no channel, on a log of two buses: both buses' frames would merge into
    # its cycles; the decoder counts the second bus's frames under a reason that says so.
    text = TOYOTA.format(extra="", ch0="", ch1="")
    one = parse_vehicle(text.split("[[radar.sensors]]\nid = 1")[0], path)
    assert len(one.sensors) == 1
    d = BusDecoders(load_radars(one.radar, one.sensors))
    for b in read_can_log(log, SkipCounter(), fast=True):
        d.push(b)
    d.flush()
    n_can1 = sum(1 for x in log.read_text().splitlines() if " can1 " in x)
    assert d.skips.counts[dec.R_MERGED] == n_can1


def test_frames_of_a_bus_no_sensor_names_are_counted(tmp_path):
    log, _ = _two_buses(tmp_path)
    path = _vehicle(tmp_path, ch1='channel = "can7"')
    v = load_vehicle(path)
    d = BusDecoders(load_radars(v.radar, v.sensors))
    out = [d.push(b) for b in read_can_log(log, SkipCounter(), fast=True)] + [d.flush()]
    got = Detections.concat(out)
    assert set(got.sensor.tolist()) == {0}
    assert d.skips.counts[dec.R_CHANNEL] == sum(1 for x in log.read_text().splitlines()
                                                if " can1 " in x)  # fmt: skip


def test_each_sensor_is_timed_by_its_own_bus(tmp_path):
    """Live, each bus has its reader: a batch may hold bus B's frames older than bus A's last
    ones. They must not cut A's cycle (a frame of any id more than cycle_gap_s from the
    sensor's last frame ends its cycle, but only a frame of its own bus)."""
    log, _ = _two_buses(tmp_path)
    batch = FrameBatch.concat(list(read_can_log(log, SkipCounter(), fast=True)))
    v = load_vehicle(tmp_path / "vehicle.toml")
    setup = load_radars(v.radar, v.sensors)
    ref = BusDecoders(setup)
    want = Detections.concat([ref.push(batch), ref.flush()])
    # Readers' batches of 0.3 s, bus 1's handed over first: out of time order across buses.
    on = batch.channel_names()
    parts = []
    for t0 in np.arange(batch.t[0], batch.t[-1] + 0.3, 0.3):
        w = (batch.t >= t0) & (batch.t < t0 + 0.3)
        parts += [batch.take(w & (on == "can1")), batch.take(w & (on == "can0"))]
    d = BusDecoders(setup)
    got = Detections.concat([d.push(p) for p in parts] + [d.flush()])
    assert d.cycles == ref.cycles == 40
    for s in (0, 1):
        a, b = want.take(want.sensor == s), got.take(got.sensor == s)
        assert a.t.tolist() == b.t.tolist()
        assert a.dist_long_m.tolist() == b.dist_long_m.tolist()


def test_a_shift_onto_another_message_is_refused_naming_the_file(tmp_path):
    path = _vehicle(tmp_path, extra="sensor_id_shift = 16", ch0="", ch1="")
    v = load_vehicle(path)
    with pytest.raises(InputError) as e:
        load_radars(v.radar, v.sensors)
    msg = str(e.value)
    assert msg.startswith(f"{path}: [radar]")
    assert "TRACK_A_0" in msg and "TRACK_B_0" in msg and "0x220" in msg
    assert "channel" in msg  # what to change


def test_radar_errors_name_the_vehicle_file(tmp_path):
    path = _vehicle(tmp_path, extra='x_sigal = "LONG_DIST"')
    v = load_vehicle(path)
    with pytest.raises(InputError) as e:
        load_radars(v.radar, v.sensors)
    assert str(e.value).startswith(f"{path}: [radar]")
    assert "x_sigal" in str(e.value) and "x_signal" in str(e.value)  # the known ones listed
    bad = _vehicle(tmp_path, extra='vx_signal_x = 1\nrange_rate_signal = "REL_SPEED"')
    with pytest.raises(InputError, match=str(bad)):
        v = load_vehicle(bad)
        load_radars(v.radar, v.sensors)


def test_channels_for_every_sensor_or_none(tmp_path):
    path = _vehicle(tmp_path, ch1="")
    with pytest.raises(InputError, match="name the CAN channel of every sensor") as e:
        load_vehicle(path)
    assert str(e.value).startswith(str(path))
    with pytest.raises(InputError, match="channel must be a CAN interface name"):
        load_vehicle(_vehicle(tmp_path, ch1='channel = "can 1"'))


def test_the_live_readers_follow_the_channels(tmp_path):
    from agent.car.config import AgentConfig
    from agent.cli.run import can_readers

    v = load_vehicle(_vehicle(tmp_path))
    setup = load_radars(v.radar, v.sensors)
    cfg = AgentConfig(can_channels={"can1": "vcan7"})
    readers = can_readers(cfg, setup, queue.Queue(), "veh")
    assert [(r.channel, r.label, r.fd) for r in readers] == [
        ("can0", "can0", False),
        ("vcan7", "can1", False),
    ]
    assert readers[1].filters and all(not f["extended"] for f in readers[1].filters)
    with pytest.raises(InputError, match="can9"):
        can_readers(AgentConfig(can_channels={"can9": "vcan0"}), setup, queue.Queue(), "veh")
    cfg = parse_config({"can": {"channels": {"can0": "vcan0"}}}, "/x/agent.toml")
    assert cfg.can_channels == {"can0": "vcan0"}
    with pytest.raises(InputError, match="channels"):
        parse_config({"can": {"channels": {"can0": ""}}}, "/x/agent.toml")


def test_sensor_of_message_is_checked(tmp_path):
    path = _vehicle(tmp_path, extra="sensor_of_message = { TRACK_A_0 = 0, TRACK_A_1 = 3 }",
                    ch0="", ch1="")  # fmt: skip
    v = load_vehicle(path)
    with pytest.raises(InputError, match="sensor 3 is not in"):
        load_radars(v.radar, v.sensors)
    path = _vehicle(tmp_path, extra="sensor_of_message = { TRACK_A_0 = 0, TRACK_Z_1 = 1 }",
                    ch0="", ch1="")  # fmt: skip
    v = load_vehicle(path)
    with pytest.raises(InputError, match="TRACK_Z_1, which is not in object_messages"):
        load_radars(v.radar, v.sensors)
    # Two sensors on one bus and slots that no one is said to send: which sensor's are they?
    path = _vehicle(tmp_path, extra="sensor_of_message = { TRACK_A_0 = 0, TRACK_A_1 = 1 }",
                    ch0="", ch1="")  # fmt: skip
    v = load_vehicle(path)
    with pytest.raises(InputError, match="sensor_of_message does not name TRACK_A_2"):
        load_radars(v.radar, v.sensors)
