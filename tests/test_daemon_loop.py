"""The daemon's main loop, driven through its own handlers with a fake clock:

- memory stays bounded when the GPS does not come: radar frames wait in the driver and
  detections in the front end for a fix after them, and without the driver's drain they
  would pile up for as long as the outage lasts (hours, in a garage); the worker queue is
  bounded too;
- the inbox pump merges frame batches, keeps the order and loses nothing;
- a stall of the process itself is not taken for a GPS loss.
"""

from __future__ import annotations

import queue
import types
from pathlib import Path

import numpy as np

import agent.car.daemon as daemon_mod
from agent.car.can_frames import FrameBatch
from agent.car.daemon import Daemon, DaemonParts
from agent.car.gps.fixes import Fixes
from agent.car.pipeline import FrontEnd
from agent.lab.harness.files import radar_frames
from agent.model.vehicle import load_vehicle

PILOT = Path(__file__).resolve().parents[1] / "replay_logs" / "pilot"


class Quiet:
    def __getattr__(self, name):
        return lambda *a, **k: None


def test_no_gps_for_ten_minutes_keeps_the_backlog_bounded(monkeypatch):
    clock = {"t": 1000.0}
    fake_time = types.SimpleNamespace(
        monotonic=lambda: clock["t"], time=lambda: clock["t"], sleep=lambda s: None
    )
    monkeypatch.setattr(daemon_mod, "time", fake_time)
    front = FrontEnd(load_vehicle(PILOT / "vehicle.toml"))
    parts = DaemonParts(front, Quiet(), Quiet(), Quiet(), [], queue.Queue())
    d = Daemon(parts, gps_loss_s=3.0, log=lambda s: None)
    frames = radar_frames(PILOT / "radar.log")
    span = float(frames.t[-1] - frames.t[0]) + 0.1
    backlog = []
    held = []
    t_start = 1700000000.0
    for lap in range(13):  # 13 x 47 s: ten minutes of radar, never a fix
        t = frames.t - frames.t[0] + t_start + lap * span
        for s in range(int(span)):
            sel = (t >= t_start + lap * span + s) & (t < t_start + lap * span + s + 1)
            batch = FrameBatch(t[sel], frames.can_id[sel], frames.dlc[sel], frames.data[sel])
            clock["t"] += 1.0
            d._handle(("frames", batch))
            backlog.append(sum(len(x) for x in front._pending))
            held.append(d.driver.held_frames)
    assert front.stats.detections > 30000
    # Never more than a few seconds of detections wait (gps_loss_s plus one drain period),
    # the rest were dropped and counted.
    per_s = front.stats.detections / len(backlog)
    assert max(backlog) < 6 * per_s, (max(backlog), per_s)
    assert np.mean(backlog[-100:]) < 3 * per_s
    # The driver holds the frames of a second or two, not more.
    assert max(held) < 3 * len(frames) / span, (max(held), len(frames) / span)
    dropped = front.stats.skips.counts["detection with no GPS fix within tolerance"]
    assert dropped + backlog[-1] == front.stats.detections


def test_worker_queue_is_bounded_and_drops_are_counted(monkeypatch):
    front = FrontEnd(load_vehicle(PILOT / "vehicle.toml"))
    parts = DaemonParts(front, Quiet(), Quiet(), Quiet(), [], queue.Queue())
    logged = []
    d = Daemon(parts, log=logged.append)
    seg = types.SimpleNamespace(index=7)
    d._queue([seg] * (daemon_mod.WORK_SEGMENTS + 3))  # the worker thread is not running
    assert d._work.qsize() == daemon_mod.WORK_SEGMENTS
    assert d.counts["segments_dropped_worker_busy"] == 3
    assert any("worker is behind" in x for x in logged)


class RecordingDriver:
    """Stands in for the driver: records what the daemon hands it, in order."""

    def __init__(self):
        self.calls: list = []

    def frames(self, batch):
        self.calls.append(("frames", batch.t.tolist()))
        return []

    def nmea(self, lines):
        self.calls.append(("nmea", lines))
        return []


def test_pump_merges_what_waits_keeps_order_and_loses_nothing():
    front = FrontEnd(load_vehicle(PILOT / "vehicle.toml"))
    inbox: queue.Queue = queue.Queue()
    parts = DaemonParts(front, Quiet(), Quiet(), Quiet(), [], inbox)
    d = Daemon(parts, log=lambda s: None)
    d.driver = front = RecordingDriver()
    one = radar_frames(PILOT / "radar.log").take(slice(0, 1))
    n = 3 * daemon_mod.PUMP_ITEMS + 17  # more than one turn of the main loop may take
    for i in range(n):
        if i % 10 == 9:
            inbox.put(("nmea", [f"line {i}"]))
        else:
            inbox.put(("frames", FrameBatch(np.array([float(i)]), one.can_id, one.dlc, one.data)))
    turns = 0
    while not inbox.empty():
        d._pump(timeout=0.01)
        turns += 1
    assert turns >= 3
    # Every frame and every line, each in its own order.
    seen_t = [t for kind, x in front.calls if kind == "frames" for t in x]
    assert seen_t == [float(i) for i in range(n) if i % 10 != 9]
    seen_lines = [int(x.split()[1]) for kind, xs in front.calls if kind == "nmea" for x in xs]
    assert seen_lines == [i for i in range(n) if i % 10 == 9]
    # A turn pushes its lines, then its frames: a line never comes after a frame that
    # arrived after it (the GPS goes ahead of the radar, as in the offline replay).
    pushed_frames = 0
    for kind, x in front.calls:
        if kind == "frames":
            pushed_frames += len(x)
        else:
            first = int(x[0].split()[1])
            assert pushed_frames <= first - first // 10
    # One NMEA push and one frame push per turn, not one per item.
    assert len(front.calls) <= 2 * turns


def test_a_stall_of_the_process_is_not_a_gps_loss(monkeypatch):
    clock = {"t": 500.0}
    fake_time = types.SimpleNamespace(
        monotonic=lambda: clock["t"], time=lambda: clock["t"], sleep=lambda s: None
    )
    monkeypatch.setattr(daemon_mod, "time", fake_time)
    front = FrontEnd(load_vehicle(PILOT / "vehicle.toml"))
    parts = DaemonParts(front, Quiet(), Quiet(), Quiet(), [], queue.Queue())
    d = Daemon(parts, gps_loss_s=3.0, log=lambda s: None)
    one = np.array([500.0])
    fix = Fixes(one, one, one * 0 + 42.3, one * 0 - 83.7, one * 0 + 5, one * 0 + 90,
                one * np.nan, np.array([1], np.int8), one * 0 + 1)  # fmt: skip
    d._handle(("fixes", fix))  # a fix at t = 500
    clock["t"] += 2.0
    d._discount_stall(0.1)  # an ordinary turn
    d._queue(d.driver.tick(clock["t"]))
    clock["t"] += 4.0  # then one turn that took 4 s: the process did not run
    d._discount_stall(4.0)
    d._queue(d.driver.tick(clock["t"]))
    assert d.counts["gps_lost"] == 0 and d.counts["main_loop_stalls"] == 1
    clock["t"] += 1.5  # 2 + 1.5 s of running time without a fix: lost
    d._discount_stall(0.1)
    d._queue(d.driver.tick(clock["t"]))
    assert d.counts["gps_lost"] == 1
