"""The live daemon (`parkagent run` on vcan0, GPS through a pty) riding out faults, on real
SocketCAN. One daemon for the module (starting one costs a minute and more in the VM), and
the tests are its phases, in file order. Every phase waits for what the daemon reports, with
a generous limit, never for a time into the trip: in the VM on a loaded machine the daemon
may run tens of seconds behind the bus.

0. a load burst (no GPS yet): every frame received, none dropped;
1. vcan0 taken down and up under traffic (the pilot's radar frames, no GPS): the daemon
   keeps running, counts it, receives again;
2. vcan0 deleted and re-created: the old socket is deaf for good, so the reader reopens;
3. error frames (bus-off, controller RX overflow, restarted) injected: counted, in STATUS;
4. the pilot trip with its GPS (played at half its pace, PARKAGENT_FAULTS_RATE), once the
   daemon has caught up; the GPS unplugged (pty closed) once the first segment has points,
   and plugged back (a new pty behind the same path) once the daemon said it was lost: the
   loss closes the open segment (message 1), the reader reopens the device;
5. SIGTERM once the second segment has points: exit 0, its message is in the spool, the
   faults are reported on exit.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from agent.car.io.nmealog import read_nmea_log
from agent.car.pipeline import FrontEnd
from agent.car.sinks.spool import read_spool
from agent.car.trip import find_trip
from agent.lab.harness.daemon import DaemonProcess, daemon_argv
from agent.lab.harness.files import gps_schedule, radar_frames, stretch_trip
from agent.lab.harness.gps import GpsPlayer, PtyGps
from agent.lab.harness.load_gen import LoadDrive, RawSender, load_frames
from agent.lab.harness.players import SocketCanPlayer
from agent.model.errors import SkipCounter
from agent.model.vehicle import load_vehicle

pytestmark = pytest.mark.vcan
REPO = Path(__file__).resolve().parents[2]
PILOT = REPO / "replay_logs" / "pilot"
GPS_LOSS_S = 1.5
# Limits on what the daemon reports, generous for a loaded machine's VM: the daemon judges
# GPS loss only once it has caught up with its input, which may take tens of seconds there.
REPORT_S = 90.0
TRIP_RATE = float(os.environ.get("PARKAGENT_FAULTS_RATE", "0.5"))
CATCH_UP_S = 180.0
BUSOFF = "20000040#0000000000000000"
RX_OVERFLOW = "20000004#0001000000000000"
RESTARTED = "20000100#0000000000000000"


def ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, f"ip {' '.join(args)}: {r.stderr}"


def wait_for(cond, timeout_s: float, what: str, daemon: DaemonProcess):
    deadline = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            s = daemon.stats() or {}
            pytest.fail(f"timed out waiting for {what}; status: {s.get('status')}\n{daemon.tail()}")
        assert daemon.alive(), f"the daemon died:\n{daemon.tail()}"
        time.sleep(0.1)


class Scenario:
    def __init__(self, vcan: str, tmp: Path):
        self.vcan = vcan
        self.tmp = tmp
        self.pty = PtyGps(tmp / "gps")
        self.state = tmp / "state"
        # The trip time-stretched (the harness's --rate): the daemon must keep up with the
        # bus for the GPS-loss rule to be judged at all (it holds off while behind), and in
        # the VM on a loaded host it does not at the recorded pace.
        trip = find_trip(PILOT)
        if TRIP_RATE != 1.0:
            trip = stretch_trip(trip, TRIP_RATE, tmp / "trip")
        self.frames = radar_frames(trip.radar)
        self.schedule = gps_schedule(trip.gps, float(self.frames.t[0]))
        self.fixes = read_nmea_log(trip.gps, SkipCounter())
        argv = daemon_argv(
            vcan, self.pty.link, self.state, PILOT / "vehicle.toml", PILOT / "map.geojson",
            tmp / "stats.json", extra=["--gps-loss", str(GPS_LOSS_S), "--status-interval", "0.5"],
        )  # fmt: skip
        self.daemon = DaemonProcess(argv, echo=True).start()
        self.player: SocketCanPlayer | None = None
        self.background: SocketCanPlayer | None = None
        self.gps: GpsPlayer | None = None
        self.marks: dict[str, float] = {}

    def stats(self) -> dict:
        return self.daemon.stats() or {}

    def can_counts(self) -> dict:
        readers = self.stats().get("readers", [])
        return readers[0]["counts"] if readers else {}

    def start_background(self) -> None:
        """The pilot's radar frames at their recorded pace, no GPS: traffic for the link
        phases (detections with no fix are dropped by the daemon, as before a first fix)."""
        if self.background is None:
            self.background = SocketCanPlayer(self.frames, self.vcan)
            self.background.start()
            assert self.background.first.wait(30)

    def start_trip(self) -> None:
        if self.background is not None:
            self.background.stop()
            self.background.join(10)
        # The daemon first works off what the earlier phases left in its queues, so that
        # the trip's GPS is not judged against a backlog.
        wait_for(lambda: self.stats().get("inbox", 1) == 0, CATCH_UP_S, "the backlog", self.daemon)
        self.player = SocketCanPlayer(self.frames, self.vcan)
        self.gps = GpsPlayer(self.pty, self.schedule, self.player.wait_t0)
        self.gps.start()
        self.player.start()
        assert self.player.first.wait(30)

    def trip_running(self, what: str) -> None:
        if not self.player.is_alive():
            pytest.fail(
                f"the trip ({47 / TRIP_RATE:.0f} s) ended before {what}: the daemon ran too far "
                f"behind the bus (by {self.stats().get('radar_lag_s')} s at the end; "
                f"PARKAGENT_FAULTS_RATE={TRIP_RATE:g} plays it slower)\n"
                f"{self.daemon.tail()}"
            )

    def mark(self, name: str) -> None:
        self.marks[name] = time.time() - self.player.t0

    def close(self) -> None:
        for t in (self.background, self.player, self.gps):
            if t is not None:
                t.stop()
        self.daemon.kill()
        self.pty.close()


_PRESTARTED: dict[str, Scenario] = {}


def prestart() -> None:
    """Called by conftest.py after collection: the daemon loads (a minute and more in the
    VM) while the tests before this module run. It only reads vcan0 (frames of other tests
    are decoded and, with no GPS yet, dropped; test 0 counts from its own start)."""
    sc = Scenario(
        os.environ.get("PARKAGENT_VCAN", "vcan0"), Path(tempfile.mkdtemp(prefix="pa-faults-"))
    )
    atexit.register(sc.close)
    _PRESTARTED["scenario"] = sc


@pytest.fixture(scope="module")
def live(vcan_iface, can_utils, tmp_path_factory):
    sc = _PRESTARTED.pop("scenario", None)
    if sc is None or sc.vcan != vcan_iface:
        if sc is not None:
            sc.close()
        sc = Scenario(vcan_iface, tmp_path_factory.mktemp("faults"))
    try:
        assert sc.daemon.wait_ready(400), sc.daemon.tail()
        yield sc
    finally:
        sc.close()


def test_load_burst_before_the_trip_loses_nothing(live):
    vehicle = load_vehicle(PILOT / "vehicle.toml")
    profile = FrontEnd(vehicle).profile
    t_rel, ids, payloads = load_frames(profile, vehicle, LoadDrive(), seconds=4.0, fps=2000.0)
    before = live.stats().get("frames", 0)
    sender = RawSender(live.vcan, t_rel, ids, payloads)
    sender.start()
    sender.join(60)
    assert sender.sent == len(t_rel) > 7000 and sender.send_errors == 0
    wait_for(
        lambda: live.stats().get("frames", 0) - before >= sender.sent, 60, "the burst", live.daemon
    )
    c = live.can_counts()
    assert live.stats()["frames"] - before == sender.sent
    assert c.get("socket_drops", 0) == 0 and c.get("frames_dropped_queue_full", 0) == 0
    # No fix yet: the decoded detections could not be placed and were dropped, not kept.
    assert live.stats()["points"] == 0 and live.stats()["detections"] > 1000


def test_link_down_and_up_mid_run(live):
    live.start_background()
    wait_for(lambda: live.stats().get("frames", 0) > 200, REPORT_S, "traffic", live.daemon)
    ip("link", "set", live.vcan, "down")
    wait_for(lambda: live.can_counts().get("link_down", 0) >= 1, REPORT_S, "link_down", live.daemon)
    time.sleep(1.5)  # frames sent meanwhile are lost on the bus (asserted below)
    frames_down = live.stats()["frames"]
    ip("link", "set", live.vcan, "up")
    wait_for(lambda: live.can_counts().get("link_up", 0) >= 1, REPORT_S, "link_up", live.daemon)
    wait_for(
        lambda: live.stats()["frames"] > frames_down + 200, REPORT_S, "frames after up", live.daemon
    )
    assert live.background.lost > 0  # the frames sent while down were lost on the bus
    assert live.daemon.alive()
    wait_for(lambda: " up:" in live.stats()["status"], REPORT_S, "status: link up", live.daemon)
    assert "link_down 1" in live.stats()["status"]


def test_link_deleted_and_recreated(live):
    live.start_background()
    before = live.can_counts()
    ip("link", "del", "dev", live.vcan)
    ip("link", "add", "dev", live.vcan, "type", "vcan")
    ip("link", "set", "up", live.vcan)
    wait_for(
        lambda: live.can_counts().get("reconnects", 0) > before.get("reconnects", 0),
        REPORT_S,
        "the reader to reopen",
        live.daemon,
    )
    frames = live.stats()["frames"]
    wait_for(lambda: live.stats()["frames"] > frames + 200, REPORT_S, "frames after", live.daemon)
    c = live.can_counts()
    assert c["opened"] >= 2
    assert c.get("interface_gone", 0) + c.get("recv_failed", 0) >= 1


def test_error_frames_counted_and_in_status(live, can_utils):
    for frame in (BUSOFF, RX_OVERFLOW, RESTARTED):
        r = subprocess.run([can_utils["cansend"], live.vcan, frame], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    wait_for(
        lambda: live.can_counts().get("error_frame_restarted", 0) >= 1,
        REPORT_S,
        "errors",
        live.daemon,
    )
    c = live.can_counts()
    assert c["error_frame_bus_off"] == 1 and c["error_frame_rx_overflow"] == 1
    status = live.stats()["status"]
    assert "error_frame_bus_off 1" in status and "error_frame_rx_overflow 1" in status
    assert live.daemon.alive()


def test_gps_pty_closed_and_reopened(live):
    live.start_trip()
    # driving, with a segment open: the daemon has placed points of this trip
    wait_for(lambda: live.stats()["points"] > 300, REPORT_S, "points placed", live.daemon)
    live.trip_running("the GPS was unplugged")
    live.pty.unplug()
    live.mark("unplug")
    assert live.daemon.wait_for_line("GPS lost: closing the open segment", REPORT_S), (
        live.daemon.tail()
    )
    live.trip_running("the GPS was plugged back")
    live.pty.replug()
    live.mark("replug")
    assert live.daemon.wait_for_line("GPS back", REPORT_S), live.daemon.tail()
    wait_for(lambda: live.stats()["gps_back"] == 1, REPORT_S, "stats: gps_back", live.daemon)
    gps = live.stats()["readers"][1]["counts"]
    assert gps["opened"] == 2 and gps["reconnects"] >= 1 and gps.get("read_failed", 0) >= 1
    assert live.stats()["gps_lost"] == 1 and live.stats()["gps_back"] == 1
    live.marks["points_back"] = live.stats()["points"]


def test_sigterm_mid_segment_loses_nothing(live):
    # the second segment has points (the first one's were counted before the loss)
    back = live.marks.get("points_back", 0)
    wait_for(lambda: live.stats()["points"] > back + 300, REPORT_S, "points after", live.daemon)
    live.trip_running("SIGTERM")
    live.mark("term")
    t_term = live.marks["term"]
    rc = live.daemon.terminate(400)
    assert rc == 0, live.daemon.tail()
    msgs = read_spool(live.state / "spool")
    assert [m["seq"] for m in msgs] == [1, 2], msgs
    rel_host = live.fixes.t_host - live.frames.t[0]
    last_before_unplug = live.fixes.t_utc[rel_host < live.marks["unplug"]].max()
    last_before_term = live.fixes.t_utc[rel_host < t_term - 0.3].max()
    first, second = msgs[0]["segment"], msgs[1]["segment"]
    # Message 1: the stretch up to the GPS loss. Message 2: from the replug up to the very
    # last fix before SIGTERM, processed during shutdown.
    assert abs(first["t_end"] - last_before_unplug) < 0.5
    assert second["t_start"] > last_before_unplug + 1.0
    assert second["t_end"] >= last_before_term - 0.3, (second, last_before_term)
    assert second["points"] > 100 and msgs[1]["stalls"]
    faults = live.daemon.wait_for_line("parkagent: faults:", 5)
    # link_down: the down/up of test 1, and once more as the interface was deleted.
    for word in ("link_down", "interface_gone 1", "error_frame_bus_off 1",
                 "error_frame_rx_overflow 1", "gps_lost 1"):  # fmt: skip
        assert word in faults, faults
    final = live.stats()
    assert final["state"] == "stopped" and final["messages"] == 2
