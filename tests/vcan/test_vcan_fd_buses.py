"""CAN FD and several buses on real SocketCAN.

The Mando corner radars of docs/vehicles/mando-corner.toml (six sensors, two a bus, CAN FD
64-byte point frames) simulated through opendbc's DBC, the log played with canplayer onto
three vcan interfaces brought up as CAN FD (MTU 72), each bus read by its own CanReader
(CAN_RAW_FD_FRAMES, the recvmmsg loop, the kernel filters) decode to the same points as the
file; python-can's own recv path sees the same frames with is_fd; a classic socket sees
none of them. Then the bench harness plays the whole trip through the live daemon (three
readers, `--channel can0=vcanfd0 ...`) and gets the offline replay's stalls."""

from __future__ import annotations

import os
import queue
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from agent.car.interfaces.socketcan import CAN_MTU, CANFD_MTU, CanReader, mtu_of
from agent.car.io.canlog import read_can_log
from agent.car.radar.decoder import BusDecoders
from agent.car.radar.detections import Detections
from agent.car.radar.profile import load_radars
from agent.model.errors import SkipCounter
from agent.model.vehicle import load_vehicle

pytestmark = pytest.mark.vcan
ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "docs" / "vehicles" / "mando-corner.toml"
FIRST_S = 12.0  # of the trip, for the reader test
BUSES = {"can0": "vcanfd0", "can1": "vcanfd1", "can2": "vcanfd2"}
FIELDS = ("sensor", "obj_id", "dist_long_m", "dist_lat_m", "range_rate_mps")


def _fd(make_vcan, name: str) -> str:
    iface = make_vcan(name)
    for args in (["down"], ["mtu", str(CANFD_MTU)], ["up"]):
        r = subprocess.run(["ip", "link", "set", iface, *args], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    assert mtu_of(iface) == CANFD_MTU
    return iface


@pytest.fixture(scope="module")
def mando_trip(tmp_path_factory) -> Path:
    from agent.lab.sim.scenes import SceneOptions
    from agent.lab.sim.trip import simulate_to_dir

    out = tmp_path_factory.mktemp("mando") / "trip"
    simulate_to_dir("pilot", out, SceneOptions(seed=1), vehicle_file=EXAMPLE)
    return out


def _decode(setup, batches) -> tuple[Detections, BusDecoders]:
    dec = BusDecoders(setup)
    parts = [dec.push(b) for b in batches] + [dec.flush()]
    return Detections.concat(parts), dec


def _drain(q: queue.Queue) -> list:
    out = []
    while not q.empty():
        kind, b = q.get_nowait()
        assert kind == "frames"
        out.append(b)
    return out


def test_fd_frames_on_three_buses_decode_like_the_file(make_vcan, can_utils, mando_trip, tmp_path):
    for name in BUSES.values():
        _fd(make_vcan, name)
    veh = load_vehicle(mando_trip / "vehicle.toml")
    setup = load_radars(veh.radar, veh.sensors)
    # The trip's first seconds, as canplayer will play them.
    lines = (mando_trip / "radar.log").read_text().splitlines()
    t0 = float(lines[0].split()[0][1:-1])
    played = tmp_path / "first.log"
    played.write_text(
        "\n".join(x for x in lines if float(x.split()[0][1:-1]) < t0 + FIRST_S) + "\n"
    )
    assert "##" in played.read_text()
    file_batches = list(read_can_log(played, SkipCounter(), fast=True))
    want, want_dec = _decode(setup, file_batches)
    n_frames = sum(len(b) for b in file_batches)
    assert len(want) > 100 and want_dec.skips.total() == 0

    q: queue.Queue = queue.Queue()
    readers = [
        CanReader(iface, setup.can_ids(name), q, fd=True, label=name)
        for name, iface in BUSES.items()
    ]
    pq: queue.Queue = queue.Queue()  # python-can's recv (Message.is_fd) on the first bus
    pycan = CanReader(BUSES["can0"], None, pq, fd=True, label="can0", raw=False)
    classic_q: queue.Queue = queue.Queue()  # a socket without CAN_RAW_FD_FRAMES
    classic = CanReader(BUSES["can0"], None, classic_q, fd=False)
    every = [*readers, pycan, classic]
    for r in every:
        r.start()
    try:
        for r in every:
            assert r.connected.wait(60), r.last_error
        maps = [f"{iface}={name}" for name, iface in BUSES.items()]
        r = subprocess.run(["canplayer", "-I", str(played), *maps], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        deadline = time.monotonic() + 120
        while sum(x.counts["frames"] for x in readers) < n_frames and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)  # python-can's reader, a frame at a time, a little behind
    finally:
        for r in every:
            r.stop()
        for r in every:
            r.join(10)
    for r in readers:
        assert r.counts["socket_drops"] == 0 and r.counts["odd_size_frames"] == 0
    assert sum(r.counts["frames"] for r in readers) == n_frames
    got, got_dec = _decode(setup, _drain(q))
    assert got_dec.skips.total() == 0 and got_dec.cycles == want_dec.cycles
    assert len(got) == len(want)
    order_w = np.lexsort((want.obj_id, want.t, want.sensor))
    order_g = np.lexsort((got.obj_id, got.t, got.sensor))
    for name in FIELDS:
        np.testing.assert_array_equal(
            getattr(got, name)[order_g], getattr(want, name)[order_w], err_msg=name
        )
    # python-can's path: every can0 frame, CAN FD, the same bytes.
    file_all = file_batches[0] if len(file_batches) == 1 else None
    assert file_all is not None
    on0 = file_all.take(file_all.channel_names() == "can0")
    py = _drain(pq)
    from agent.car.can_frames import FrameBatch

    py_all = FrameBatch.concat(py)
    assert len(py_all) == len(on0) and py_all.fd.all()
    np.testing.assert_array_equal(py_all.data[:, : on0.width], on0.data)
    # A classic socket on a CAN FD bus sees none of its FD frames.
    assert classic.counts["frames"] == 0


def test_a_classic_mtu_interface_carries_no_fd_frame(make_vcan, can_utils):
    """What the daemon warns about (mtu_of): an interface brought up for classic CAN only
    refuses CAN FD frames, so a CAN FD radar's would never arrive."""
    iface = make_vcan("vcanclassic")
    for args in (["down"], ["mtu", str(CAN_MTU)], ["up"]):
        r = subprocess.run(["ip", "link", "set", iface, *args], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    assert mtu_of(iface) == CAN_MTU
    fd = subprocess.run(["cansend", iface, "101##1" + "00" * 64], capture_output=True, text=True)
    assert fd.returncode != 0
    classic = subprocess.run(["cansend", iface, "123#0102"], capture_output=True, text=True)
    assert classic.returncode == 0, classic.stderr


def test_harness_plays_fd_buses_through_the_daemon(make_vcan, can_utils, mando_trip, tmp_path):
    from agent.lab.harness.trip_mode import run_trip

    if shutil.which("ip") is None:
        pytest.fail("no ip command")
    rate = float(os.environ.get("PARKAGENT_HARNESS_RATE", "1.0"))
    for name in BUSES.values():
        make_vcan(name)  # the harness sets their MTU
    report = run_trip(
        mando_trip, rate=rate, channel="vcanfd0", work=tmp_path / "work", timeout_s=900
    )
    print(report.text)
    d = report.data
    assert report.passed, report.text
    assert d["daemon_exit"] == 0
    assert d["frames_received"] == d["frames_expected"] > 5000
    assert d["socket_drops"] == 0 and d["queue_drops"] == 0
    assert d["messages_live"] == d["messages_offline"] >= 1
    assert set(d["differ"]) <= set(d["allowed"])
