"""FrontEnd's hold on closed segments: released by the radar's watermark, or, when the
radar went quiet, by the driver's quiet-radar rule (agent.car.driver)."""

from __future__ import annotations

from pathlib import Path

from agent.car.driver import DRAIN_EVERY_S, RADAR_IDLE_S, Driver
from agent.car.io.canlog import read_can_log
from agent.car.pipeline import RADAR_SETTLE_S, FrontEnd
from agent.car.replay import drive, trip_events
from agent.model.errors import SkipCounter
from agent.model.vehicle import load_vehicle

LOT = Path(__file__).resolve().parents[1] / "replay_logs" / "lot"


def lot_events() -> list:
    skips = SkipCounter()
    return list(
        trip_events(read_can_log(LOT / "radar.log", skips, fast=True), LOT / "gps.nmea", skips)
    )


def new_driver() -> Driver:
    return Driver(FrontEnd(load_vehicle(LOT / "vehicle.toml")))


def test_a_quiet_radar_releases_the_segment_it_holds():
    events = lot_events()
    full = new_driver()
    k_out, released = next((k, r) for k, e in enumerate(events) if (r := drive(full, e)))
    assert k_out > 100 and sum(len(s.points) for s in released) > 1000
    t_end_host = released[0].t_end + full.front.clock.offset_s

    # The radar goes quiet a second before the end of that segment; the GPS goes on.
    t_quiet = t_end_host - 1.0
    held = new_driver()
    out = []
    for e in events:
        if e.kind == "frames" and e.t > t_quiet:
            continue
        if e.t > t_quiet + 20.0:
            break
        got = drive(held, e)
        if got and not out:
            t_out = e.t
        out += got
    assert out, "the held segment never came out"
    # Not before the radar had been quiet for RADAR_IDLE_S (its frames might still come),
    # and once the quiet radar's watermark has passed the segment's end, at the next check.
    settled = t_end_host + RADAR_SETTLE_S + RADAR_IDLE_S
    assert t_quiet + RADAR_IDLE_S <= t_out <= settled + DRAIN_EVERY_S + 0.2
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
