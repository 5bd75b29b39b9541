"""The one driver of the car's front end: what the live daemon and the offline replay both run.

A source hands it what it received, in the order it received it: CAN frame batches (each
frame stamped with its host receive time), NMEA lines (parsed here, by the front end's
parser: the one place NMEA is parsed) or fixes from gpsd, and, when nothing arrives, the
current time. The driver decides what goes into the ``FrontEnd`` and when, and hands back
the closed segments. It is pure (no sockets, files, threads, nor a clock of its own, as
openpilot's radard): the daemon gives it the wall clock its readers stamp with, the replay
the log's receive times, so a trip and its replay go through the same steps.

The rules, all on that host clock:

- The GPS goes ahead of the radar: frames wait in steps of ``STEP_S`` (counted from the
  first frame), and a step goes in once the GPS has been heard ``GPS_LEAD_S`` past its last
  frame, right after the fixes up to there. A detection is placed once the fix after it is
  in, and every detection is projected with the host-to-GPS clock as the fixes up to a
  second after its step left it, live or replayed.
- GPS loss: no fix for ``gps_loss_s`` closes the open segment at once, so that its message
  is not held back by an outage of unknown length; while the GPS stays away the frames go
  in without waiting, and the detections that can never be placed are dropped (and
  counted) every ``DRAIN_EVERY_S`` instead of piling up.
- A quiet radar: after ``RADAR_IDLE_S`` without a frame nothing older is still coming, so
  the segments the GPS closed are no longer held for it, and the fixes stop waiting for
  frames.
- A stall of the process itself (``stalled``) is not time without fixes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np

from agent.car.can_frames import FrameBatch, FrameBuffer
from agent.car.gps.fixes import Fixes
from agent.car.pipeline import FrontEnd
from agent.car.points import Segment
from agent.car.segmenter import GPS_LOSS_S

# Frames go in by the second: the fixes are pushed in one go ahead of each second of
# frames, and a detection is projected when the fixes after its second arrive.
STEP_S = 1.0
# A detection needs the fix after it to be interpolated; a live receiver delivers that fix
# within ~0.1 s, so a second of GPS ahead of the radar covers every detection of a step.
GPS_LEAD_S = 1.0
# No frame for this long: the radar is not about to deliver old ones (link down, sensor off).
RADAR_IDLE_S = 2.0
# While the GPS is away, unplaceable detections are dropped this often (not one by one).
DRAIN_EVERY_S = 1.0


def fixes_time_key(fixes: Fixes) -> np.ndarray:
    """When each fix was received: its host time, else (a log without host prefixes, whose
    radar clock is UTC) its own UTC time."""
    return np.where(np.isnan(fixes.t_host), fixes.t_utc, fixes.t_host)


class Driver:
    """Source events in, closed segments out; see the module docstring for the rules.

    ``on_event`` is told "gps_lost" and "gps_back" as they happen (the daemon logs them)."""

    def __init__(
        self,
        front: FrontEnd,
        gps_loss_s: float = GPS_LOSS_S,
        on_event: Callable[[str], None] | None = None,
    ):
        self.front = front
        self.gps_loss_s = float(gps_loss_s)
        self.on_event = on_event or (lambda kind: None)
        self.gps_lost = False
        self.fix_span_utc: tuple[float, float] | None = None  # first and last fix seen
        self._now = -math.inf
        self._frames = FrameBuffer()  # received, waiting for the GPS to go ahead
        # Where the STEP_S steps of the held frames begin (indices into them, the first
        # excepted), found once as frames come in: a replay releases thousands of times.
        self._cuts = np.empty(0, np.int64)
        self._scanned = 0  # frames held whose step is known
        self._t0: float | None = None  # the step grid's origin: the first frame
        self._newest_frame_t = -math.inf
        self._newest_step = -math.inf  # step of the newest frame received
        self._fixes = Fixes.empty()  # parsed, waiting for their step of frames
        self._keys = np.empty(0)
        self._heard = -math.inf  # receive time of the newest fix parsed
        self._last_fix_t: float | None = None  # when the newest fix was received
        self._rx_later = np.empty(0)  # when fixes parsed ahead of time count as received
        self._frames_since: float | None = None  # first frame after the newest fix
        self._credit = 0.0  # stalls of the process since the newest fix
        self._next_drain = -math.inf
        self._next_idle = -math.inf
        self._closed = False

    # -- what sources push -------------------------------------------------------------

    def nmea(
        self,
        lines: Iterable[str],
        now: float | None = None,
        where_prefix: str = "",
        first_line: int = 1,
    ) -> list[Segment]:
        """NMEA lines as received (with the ``(host time)`` prefix a reader stamps)."""
        fixes = self.front.nmea.feed(lines, where_prefix=where_prefix, first_line=first_line)
        return self.fixes(fixes, now)

    def fixes(self, fixes: Fixes, now: float | None = None) -> list[Segment]:
        """Fixes as received (gpsd, or what ``nmea`` parsed)."""
        self._advance(now)
        if len(fixes):
            key = fixes_time_key(fixes)
            # A fix counts as received when the driver has it (the line that closed its
            # epoch), or at its own time when that is later (a log without host times
            # parsed ahead).
            rx = np.maximum(key, self._now)
            self._rx_later = np.concatenate([self._rx_later, rx[rx > self._now]])
            if (rx <= self._now).any():
                self._fix_received(self._now)
            self._fixes = Fixes.concat([self._fixes, fixes])
            self._keys = np.concatenate([self._keys, key])
            self._heard = max(self._heard, float(np.nanmax(key)))
            lo, hi = float(fixes.t_utc[0]), float(fixes.t_utc[-1])
            span = self.fix_span_utc
            self.fix_span_utc = (lo, hi) if span is None else (span[0], hi)
        return self._update()

    def frames(self, batch: FrameBatch, now: float | None = None) -> list[Segment]:
        """A batch of frames as received; its receive times move the clock on."""
        if len(batch):
            t_max = float(batch.t.max())
            self._advance(t_max if now is None else max(now, t_max))
            if self._t0 is None:
                self._t0 = float(batch.t[0])
            self._frames.append(batch)
            self._newest_frame_t = max(self._newest_frame_t, t_max)
            self._newest_step = self._step(float(batch.t[-1]))
            if self._frames_since is None:
                self._frames_since = float(batch.t[0])
        else:
            self._advance(now)
        return self._update()

    def tick(self, now: float) -> list[Segment]:
        """Time has passed with nothing received (the GPS-loss and quiet-radar rules)."""
        self._advance(now)
        return self._update()

    def stalled(self, seconds: float) -> None:
        """The process did not run for this long (the readers neither): not time without
        fixes, so the GPS-loss clock is moved on by it."""
        self._credit += max(0.0, float(seconds))

    def close(self) -> list[Segment]:
        """End of input: everything waiting goes in, and the open segment closes."""
        if self._closed:
            return []
        self._closed = True
        out = self.fixes(self.front.nmea.flush())  # the parser's open epoch, in its place
        out += self._release(free=True, final=True)
        return out + self.front.close()

    # -- state for status reports -------------------------------------------------------

    @property
    def held_frames(self) -> int:
        return len(self._frames)

    @property
    def fix_age_s(self) -> float | None:
        """Time since the newest fix on the driver's clock, stalls discounted."""
        if self._last_fix_t is None:
            return None
        return max(0.0, self._now - self._last_fix_t - self._credit)

    # -- the rules ----------------------------------------------------------------------

    def _advance(self, now: float | None) -> None:
        if now is not None and now > self._now:
            self._now = float(now)

    def _update(self) -> list[Segment]:
        now = self._now
        out: list[Segment] = []
        if self._rx_later.size:
            due = self._rx_later <= now
            if due.any():
                self._fix_received(float(self._rx_later[due].max()))
                self._rx_later = self._rx_later[~due]
        silent = self._silent()
        if silent and self._last_fix_t is not None and not self.gps_lost:
            self.gps_lost = True
            self.on_event("gps_lost")
            out += self._release(free=True)
            out += self.front.close_segment()
            self._next_drain = now + DRAIN_EVERY_S
        elif (
            silent
            and self._frames_since is not None
            and now - self._frames_since - self._credit > self.gps_loss_s
            and now >= self._next_drain
        ):
            # No GPS (lost, not yet found, or no receiver): what waits for a fix never
            # gets one.
            out += self._release(free=True)
            out += self.front.drop_unplaceable(now - GPS_LEAD_S)
            self._next_drain = now + DRAIN_EVERY_S
        out += self._release(free=silent)
        if (
            not self._frames
            and math.isfinite(self._newest_frame_t)
            and now - self._newest_frame_t >= RADAR_IDLE_S
            and now >= self._next_idle
        ):
            self._next_idle = now + DRAIN_EVERY_S
            out += self.front.radar_quiet_until(now - RADAR_IDLE_S)
        return out

    def _fix_received(self, t: float) -> None:
        if self._last_fix_t is not None and t <= self._last_fix_t:
            return
        self._last_fix_t = t
        self._frames_since = None
        self._credit = 0.0
        if self.gps_lost:
            self.gps_lost = False
            self.on_event("gps_back")

    def _silent(self) -> bool:
        """No fix for gps_loss_s (or none yet while frames have been coming that long)."""
        ref = self._last_fix_t if self._last_fix_t is not None else self._frames_since
        return ref is not None and self._now - ref - self._credit > self.gps_loss_s

    def _step(self, t: float) -> int:
        return math.floor((t - self._t0) / STEP_S)

    def _radar_idle(self) -> bool:
        return self._now - self._newest_frame_t >= RADAR_IDLE_S

    def _scan_steps(self) -> None:
        """The step starts among the frames that came in since the last release."""
        n, s = len(self._frames), self._scanned
        if s < n:
            lo = max(s - 1, 0)
            step = np.floor((self._frames.times()[lo:n] - self._t0) / STEP_S)
            new = np.flatnonzero(step[1:] != step[:-1]) + 1 + lo
            self._cuts = np.concatenate([self._cuts, new]) if self._cuts.size else new
            self._scanned = n

    def _release(self, free: bool, final: bool = False) -> list[Segment]:
        """Pushes the steps of frames that are due, each after the fixes that go ahead of
        it; ``free``: the GPS is not waited for (lost, or the end)."""
        out: list[Segment] = []
        held = self._frames
        n = len(held)
        if n:
            self._scan_steps()
            idle = self._radar_idle()
            t, cuts = held.times(), self._cuts
            done = i = 0
            while done < n:
                end = int(cuts[i]) if i < len(cuts) else n
                if not (free or idle) and (
                    end == n or self._step(float(t[done])) == self._newest_step
                ):
                    break  # the newest step is still being received
                t_last = float(t[end - 1])
                if not free and self._heard <= t_last + GPS_LEAD_S:
                    break  # its GPS is not in yet
                out += self._push_fixes_until(t_last + GPS_LEAD_S)
                out += self.front.push_frames(held.view(done, end))
                done, i = end, i + 1
            if done:
                held.drop(done)
                self._cuts = cuts[i:] - done
                self._scanned -= done
        if not self._frames and (final or free or self._radar_idle()):
            # No frame waits for these fixes.
            out += self._push_fixes_until(math.inf if final else self._now)
        return out

    def _push_fixes_until(self, t: float) -> list[Segment]:
        """The fixes received up to ``t``, in receive order, into the front end."""
        if not self._keys.size:
            return []
        take = self._keys <= t
        if not take.any():
            return []
        idx = np.flatnonzero(take)
        idx = idx[np.argsort(self._keys[idx], kind="stable")]
        part = self._fixes.take(idx)
        keep = ~take
        self._fixes = self._fixes.take(keep)
        self._keys = self._keys[keep]
        return self.front.push_fixes(part)
