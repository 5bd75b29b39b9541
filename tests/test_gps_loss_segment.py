"""A GPS outage closes the open segment at once (the driver's GPS-loss rule, on the host
clock of the inputs); the last fix before the silence still sits in the NMEA parser's open
epoch and must close with that segment, not start the next one when the fixes come back."""

from __future__ import annotations

from pathlib import Path

from agent.car.driver import Driver
from agent.car.gps.nmea import host_time
from agent.car.pipeline import FrontEnd
from agent.model.vehicle import load_vehicle

PILOT = Path(__file__).resolve().parents[1] / "replay_logs" / "pilot"


def _rmc_s(text: str) -> float:
    """A $GNRMC sentence's time, seconds of the day."""
    hhmmss = text.split(",")[1]
    return int(hhmmss[:2]) * 3600 + int(hhmmss[2:4]) * 60 + float(hhmmss[4:])


def test_last_fix_before_loss_closes_with_its_segment():
    lines = [x for x in (PILOT / "gps.nmea").read_text().splitlines() if x.strip()]
    texts = [x[x.index(") ") + 2 :] for x in lines]
    front = FrontEnd(load_vehicle(PILOT / "vehicle.toml"))
    events = []
    driver = Driver(front, gps_loss_s=1.0, on_event=events.append)
    # Moving: a stretch well into the trip, then 2.5 s of silence (shorter than the
    # segmenter's own gap cut, as when a receiver is replugged quickly), then more.
    cut, back = 600, 600 + 2 * 25  # 2 sentences an epoch: 25 epochs = 2.5 s at 10 Hz
    before = texts[300:cut]
    after = texts[back : back + 200]
    for line in lines[300:cut]:
        assert driver.nmea([line], host_time(line)) == []
    t_silent = host_time(lines[cut - 1])
    assert driver.tick(t_silent + 0.8) == [] and events == []  # not yet lost
    closed = driver.tick(t_silent + 1.1)
    assert events == ["gps_lost"]
    assert len(closed) == 1
    first = closed[0]
    last_rmc = [t for t in before if t.startswith("$GNRMC")][-1]
    first_after = [t for t in after if t.startswith("$GNRMC")][0]
    # the last epoch before the silence is the closed segment's end ...
    rest = []
    for line in lines[back : back + 200]:
        rest += driver.nmea([line], host_time(line))
    assert events == ["gps_lost", "gps_back"]
    rest += driver.close()
    assert len(rest) == 1
    second = rest[0]
    day = first.t_end - (first.t_end % 86400)
    t_last = day + _rmc_s(last_rmc)
    t_back = day + _rmc_s(first_after)
    assert abs(first.t_end - t_last) < 1e-6, (first.t_end, t_last)
    # ... and the next segment starts with the first fix after it, not with that epoch.
    assert abs(second.t_start - t_back) < 1e-6, (second.t_start, t_back, t_last)
    assert second.t_start - first.t_end > 2.0
