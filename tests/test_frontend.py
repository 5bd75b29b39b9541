"""FrontEnd's hold on closed segments: released by the radar's watermark, or by the call a
live source makes when the radar went quiet."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.car.can_frames import FrameBatch
from agent.car.io.nmealog import read_nmea_log
from agent.car.pipeline import FrontEnd
from agent.car.replay import fixes_time_key
from agent.lab.harness.files import radar_frames
from agent.model.errors import SkipCounter
from agent.model.vehicle import load_vehicle

LOT = Path(__file__).resolve().parents[1] / "replay_logs" / "lot"


class Feed:
    """Radar in one-second chunks with the GPS one second ahead, as the replay does."""

    def __init__(self):
        self.front = FrontEnd(load_vehicle(LOT / "vehicle.toml"))
        frames = radar_frames(LOT / "radar.log")
        edges = np.searchsorted(frames.t, np.arange(frames.t[0], frames.t[-1] + 1.0, 1.0))
        self.chunks = [frames.take(slice(a, b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]
        self.fixes = read_nmea_log(LOT / "gps.nmea", SkipCounter())
        self.key = fixes_time_key(self.fixes)
        self.pushed = 0

    def gps_until(self, t: float) -> list:
        end = int(np.searchsorted(self.key, t, side="right"))
        out = self.front.push_fixes(self.fixes.take(slice(self.pushed, end)))
        self.pushed = max(self.pushed, end)
        return out

    def step(self, k: int) -> list:
        c = self.chunks[k]
        return self.gps_until(float(c.t[-1]) + 1.0) + self.front.push_frames(c)


def test_a_quiet_radar_releases_the_segment_it_holds():
    full = Feed()
    k_out, released = next((k, r) for k in range(len(full.chunks)) if (r := full.step(k)))
    assert k_out > 5 and sum(len(s.points) for s in released) > 1000

    # The radar goes quiet one second before the frames that released that segment; the
    # GPS goes on.
    held = Feed()
    for k in range(k_out - 1):
        assert held.step(k) == []
    last_t = float(held.chunks[k_out - 2].t[-1])
    assert held.gps_until(last_t + 20.0) == []
    assert held.front.push_frames(FrameBatch.empty()) == []  # frames may still be in flight
    assert held.front.radar_quiet_until(last_t) == []  # nothing new said
    out = held.front.radar_quiet_until(last_t + 20.0)
    # The held segment comes out (and any that the GPS closed after it, in order)...
    assert [s.index for s in out[: len(released)]] == [s.index for s in released]
    assert [s.index for s in out] == sorted(s.index for s in out)
    # ...with the points it had, less the last second the radar never sent.
    n_out = sum(len(s.points) for s in out[: len(released)])
    n_full = sum(len(s.points) for s in released)
    assert 0.8 * n_full < n_out < n_full


def test_quiet_before_any_frame_changes_nothing():
    front = FrontEnd(load_vehicle(LOT / "vehicle.toml"))
    before = front._watermark()
    assert front.radar_quiet_until(2e9) == []
    assert front._watermark() == before  # a radar never heard from says nothing of itself
