"""The one driver (agent.car.driver) that the replay and the daemon both run: the GPS a
second ahead of each second of frames, the same pushes whether a trip is replayed or
received live, the GPS-loss cut on the host clock, stalls not counted as silence."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.car.driver import GPS_LEAD_S, STEP_S, Driver, fixes_time_key
from agent.car.gps.fixes import Fixes
from agent.car.gps.nmea import host_time
from agent.car.io.canlog import read_can_log
from agent.car.pipeline import FrontEnd
from agent.car.replay import drive, trip_events
from agent.lab.harness.files import radar_frames
from agent.model.errors import SkipCounter
from agent.model.vehicle import load_vehicle

LOT = Path(__file__).resolve().parents[1] / "replay_logs" / "lot"


class RecordingFront(FrontEnd):
    """The real front end, recording what the driver pushes into it, in order."""

    def __init__(self, vehicle):
        super().__init__(vehicle)
        self.calls: list[tuple] = []

    def push_fixes(self, fixes):
        self.calls.append(("fixes", fixes_time_key(fixes).tolist()))
        return super().push_fixes(fixes)

    def push_frames(self, batch):
        self.calls.append(("frames", batch.t.tolist()))
        return super().push_frames(batch)


def replayed() -> tuple[RecordingFront, list]:
    front = RecordingFront(load_vehicle(LOT / "vehicle.toml"))
    driver = Driver(front)
    skips = SkipCounter()
    segments = []
    for event in trip_events(
        read_can_log(LOT / "radar.log", skips, fast=True), LOT / "gps.nmea", skips
    ):
        segments += drive(driver, event)
    return front, segments + driver.close()


def test_the_gps_goes_a_second_ahead_of_each_second_of_frames():
    front, segments = replayed()
    assert len(segments) == 3
    frames = [t for kind, t in front.calls if kind == "frames"]
    assert sum(len(t) for t in frames) == len(radar_frames(LOT / "radar.log"))
    t0 = frames[0][0]
    pushed: list[float] = []
    all_keys = sorted(k for kind, ks in front.calls if kind == "fixes" for k in ks)
    for kind, t in front.calls:
        if kind == "fixes":
            pushed += t
            continue
        # One step of frames at a time ...
        assert len(set(np.floor((np.array(t) - t0) / STEP_S))) == 1
        # ... after every fix received up to GPS_LEAD_S past its last frame, and no later one.
        ahead = t[-1] + GPS_LEAD_S
        assert pushed == [k for k in all_keys if k <= ahead]
    assert pushed == all_keys  # every fix went in, in receive order


def test_a_live_feed_makes_the_same_pushes_as_the_replay():
    """The trip fed as the daemon's readers hand it over (20 ms batches of frames, the
    serial reader's lines as they came, the wall clock in between): the same pushes."""
    replay_front, replay_segments = replayed()
    front = RecordingFront(load_vehicle(LOT / "vehicle.toml"))
    driver = Driver(front)
    frames = radar_frames(LOT / "radar.log")
    lines = [x for x in (LOT / "gps.nmea").read_text().splitlines()]
    line_t = np.array([host_time(x) for x in lines])
    segments = []
    t = float(min(frames.t[0], line_t[0]))
    a = b = 0
    while a < len(frames) or b < len(lines):
        t += 0.02
        a2 = int(np.searchsorted(frames.t, t, side="right"))
        b2 = int(np.searchsorted(line_t, t, side="right"))
        if b2 > b:  # the daemon's pump: the turn's lines first, then its frames
            segments += driver.nmea(lines[b:b2])
        if a2 > a:
            segments += driver.frames(frames.take(slice(a, a2)))
        segments += driver.tick(t)
        a, b = a2, b2
    segments += driver.close()
    assert front.calls == replay_front.calls
    assert [(s.t_start, s.t_end, len(s.points)) for s in segments] == [
        (s.t_start, s.t_end, len(s.points)) for s in replay_segments
    ]


def _fix(t: float) -> Fixes:
    one = np.array([t])
    return Fixes(one - 0.05, one, one * 0 + 42.3, one * 0 - 83.7, one * 0 + 5, one * 0 + 90,
                 one * np.nan, np.array([1], np.int8), one * 0 + 1)  # fmt: skip


def test_gps_loss_on_the_host_clock_and_stalls_are_not_silence():
    events = []
    driver = Driver(FrontEnd(load_vehicle(LOT / "vehicle.toml")), 3.0, on_event=events.append)
    driver.fixes(_fix(500.0), now=500.0)
    driver.tick(502.0)
    driver.stalled(4.0)  # the process did not run for 4 s: the readers neither
    driver.tick(506.0)
    assert events == [] and not driver.gps_lost
    driver.tick(507.1)  # 2 + 1.1 s of running time without a fix: lost
    assert events == ["gps_lost"] and driver.gps_lost
    driver.fixes(_fix(508.0), now=508.0)
    assert events == ["gps_lost", "gps_back"] and not driver.gps_lost
    assert driver.fix_age_s == 0.0
