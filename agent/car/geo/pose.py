"""GPS fixes -> the vehicle's pose on the GPS clock, and interpolation at detection times.

A pose is the vehicle's *reference point* (its centroid, docs/formats.md §4 (vehicle file)) in the
trip's UTM plane, with the heading counter-clockwise from grid east, unwrapped (continuous
across +-pi, so that linear interpolation between two poses never spins the wrong way).

- Position: the fix is where the antenna is. The reference point is
  ``antenna_utm - R(heading) (antenna_x, antenna_y)``.
- Heading, in order of preference:
  1. HDT/THS true heading (a dual-antenna receiver): valid even standing still.
  2. The course over ground (RMC/VTG), when the speed is at least ``min_speed_mps``. A
     course is clockwise from *true* north; the UTM grid's north differs from it by the
     meridian convergence, which is taken out (``course_to_grid_heading_rad``).
  3. Without any course (a GGA-only receiver): the direction of the chord from the
     position where the heading was last set, once that chord is ``heading_baseline_m``
     long and was driven in at most baseline / ``min_speed_mps`` seconds.
  4. Creeping (below ``min_speed_mps``): the course comes from the Doppler velocity, whose
     few cm/s are a few degrees of course at 0.5 m/s and anything at standstill; some
     receivers track it down to walking pace, others freeze it or let it wander. So it
     is taken when the probe moves at ``creep_course_speed_mps`` or faster and the
     courses of the last ``creep_course_window`` fixes agree (their circular spread within
     ``creep_course_spread_deg``); else the direction of the fixes' chord once it is
     ``slow_start_baseline_m`` long, and otherwise the last good heading is held (the
     displacement between two fixes is noise: their 0.3-1 m of jitter is more than the
     distance moved). A heading held through a whole slow pass would turn its U-turn into
     a straight line, and every detection after it with it. Holding is right for a
     standing car: it cannot turn on the spot, its heading changes only as it moves, by at
     most distance / minimum turning radius.
  5. A probe that creeps from the start (below ``min_speed_mps`` before any good heading:
     a 1 mph search along a lot) would have nothing to hold and place no detection at all.
     Its first heading is the chord of the fixes once it is ``slow_start_baseline_m`` long
     (5 m: the fixes' noise of a few decimetres at both ends is then a few degrees),
     driven at ``slow_start_min_speed_mps`` or faster (a chord that took longer is the
     bias's drift and the noise of a standing receiver, not motion); then it is held.
  Before the first good heading a fix gives no pose (there is no way to place a detection
  without the heading); such fixes are counted in ``skips``.
- Speed: the fix's speed over ground, else the displacement between consecutive fixes.
- Poses must increase in time; a fix not after the previous one is dropped and counted.
  A fix more than ``MAX_TIME_BACK_S`` before the previous one is the clock going back
  (one epoch dated 30 years ahead and then the right time again, or a week rollover): the
  caller restarts the track there (``time_jumps``, ``restart``), so that one bad date
  does not make every later fix "not after the previous one".

Interpolation is linear between the two fixes that bracket a time (heading on the
unwrapped angle). It is trusted (``ok``) only when a fix lies within ``tolerance_s`` of
the time and the two bracketing fixes are at most ``max_gap_s`` apart (a GPS outage is not
bridged by a straight line). A time just outside the track (within the tolerance) is
extrapolated along the heading at the speed of the end pose.

``tolerance_s``: 0.1 s for a 10 Hz receiver, as in the seed paper. For a slower receiver
a fixed 0.1 s would reject most detections, so the default is
``max(0.1, 0.6 * median fix interval)``: more than half an interval, so every instant
between two consecutive fixes is within tolerance of one of them (with margin for jitter),
but less than a whole one, so the middle of a missing fix is not.

The fix times given to the track are GPS times (``Fixes.t_utc``). Memory is bounded by
``trim``.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from agent.car.geo.transform import course_to_grid_heading_rad
from agent.car.gps.fixes import Fixes
from agent.car.points import Poses
from agent.model.errors import SkipCounter
from agent.model.projection import UtmProjection

R_NOT_INCREASING = "gps: fix time not after the previous fix"
R_NO_HEADING = "gps: fix before the first heading (standing still or no course)"
R_NO_POSITION = "gps: fix outside the trip's projection"
R_TIME_BACK = "gps: time jumped back (segment cut)"
# A receiver repeats an epoch a second or two late at most; a fix further back than this
# is the clock going back (a bad date, a rollover): the track restarts from it.
MAX_TIME_BACK_S = 10.0

_T, _X, _Y, _H, _V = range(5)


def _wrap(a: float) -> float:
    """Angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class PoseTrack:
    def __init__(
        self,
        projection: UtmProjection | None = None,
        antenna_x_m: float = 0.0,
        antenna_y_m: float = 0.0,
        tolerance_s: float | None = None,
        max_gap_s: float = 1.0,
        min_speed_mps: float = 1.0,
        heading_baseline_m: float = 2.0,
        slow_start_baseline_m: float = 5.0,
        slow_start_min_speed_mps: float = 0.2,
        creep_course_speed_mps: float = 0.3,
        creep_course_window: int = 10,
        creep_course_spread_deg: float = 15.0,
    ):
        self.projection = projection
        self.antenna_x_m = float(antenna_x_m)
        self.antenna_y_m = float(antenna_y_m)
        self._tolerance_fixed = tolerance_s
        self.max_gap_s = max_gap_s
        self.min_speed_mps = min_speed_mps
        self.heading_baseline_m = heading_baseline_m
        self.slow_start_baseline_m = slow_start_baseline_m
        self.slow_start_min_speed_mps = slow_start_min_speed_mps
        self.creep_course_speed_mps = creep_course_speed_mps
        # circular spread s <-> mean resultant length R = exp(-s^2 / 2)
        self._creep_min_r = math.exp(-0.5 * math.radians(creep_course_spread_deg) ** 2)
        self._courses: deque[complex] = deque(maxlen=max(int(creep_course_window), 1))
        self.skips = SkipCounter()
        # Retained poses: rows t, x, y, heading, speed in a growable buffer, [start, end).
        self._buf = np.empty((5, 1024))
        self._start = 0
        self._end = 0
        self._intervals: deque[float] = deque(maxlen=64)  # recent fix intervals, s
        # State of the last accepted fix (whether or not it gave a pose).
        self._last_t = -math.inf
        self._last_xa = math.nan  # antenna position
        self._last_ya = math.nan
        self._last_h = math.nan  # unwrapped heading, nan until the first good one
        self._anchor: tuple[float, float, float] | None = None  # t, xa, ya

    # -- properties ----------------------------------------------------------------------

    @property
    def tolerance_s(self) -> float:
        if self._tolerance_fixed is not None:
            return float(self._tolerance_fixed)
        if not self._intervals:
            return 0.1
        return max(0.1, 0.6 * float(np.median(np.fromiter(self._intervals, float))))

    @property
    def covered_until(self) -> float:
        """The time of the newest pose (-inf before any): the track can answer for a time
        t once t + tolerance_s <= covered_until, or once the input has ended."""
        return float(self._buf[_T, self._end - 1]) if self._end > self._start else -math.inf

    @property
    def poses(self) -> Poses:
        """The retained window (a copy)."""
        b = self._buf[:, self._start : self._end].copy()
        return Poses(t=b[_T], x_m=b[_X], y_m=b[_Y], heading_rad=b[_H], speed_mps=b[_V])

    def __len__(self) -> int:
        return self._end - self._start

    # -- input ---------------------------------------------------------------------------

    def time_jumps(self, t_utc: np.ndarray) -> np.ndarray:
        """Indices of the fixes (GPS times, in the order given) that lie more than
        MAX_TIME_BACK_S before the fix just before them (the track's last fix for the
        first): where the caller restarts the track."""
        t = np.asarray(t_utc, float)
        if not t.size:
            return np.zeros(0, np.int64)
        prev = np.concatenate([[self._last_t], t[:-1]])
        with np.errstate(invalid="ignore"):
            return np.flatnonzero(t < prev - MAX_TIME_BACK_S)

    def restart(self) -> None:
        """Forgets the retained poses and the last fix: the next fix starts a new track
        (its clock went back). The projection and the fix intervals stay."""
        self._start = self._end = 0
        self._last_t = -math.inf
        self._last_xa = self._last_ya = self._last_h = math.nan
        self._anchor = None
        self.skips.skip(R_TIME_BACK)

    def extend(self, fixes: Fixes) -> Poses:
        """Adds fixes (in time order, GPS times); returns the poses they gave."""
        if not len(fixes):
            return Poses.empty()
        t = np.asarray(fixes.t_utc, float)
        lat = np.asarray(fixes.lat_deg, float)
        lon = np.asarray(fixes.lon_deg, float)
        if self.projection is None:
            # The zone of the first fix, kept for the whole trip (and its map).
            self.projection = UtmProjection.for_point(float(lat[0]), float(lon[0]))
        xa, ya = self.projection.forward(lat, lon)
        conv = self.projection.convergence_deg(lat, lon)
        h_course = course_to_grid_heading_rad(fixes.course_deg, conv)
        h_true = course_to_grid_heading_rad(fixes.heading_deg, conv)
        speed = np.asarray(fixes.speed_mps, float)

        rows: list[tuple[float, float, float, float, float]] = []
        for i in range(len(t)):
            ti = float(t[i])
            if not ti > self._last_t:  # also refuses nan
                self.skips.skip(R_NOT_INCREASING)
                continue
            x, y = float(xa[i]), float(ya[i])
            if not (math.isfinite(x) and math.isfinite(y)):
                self.skips.skip(R_NO_POSITION)
                continue
            dt = ti - self._last_t
            moved = math.hypot(x - self._last_xa, y - self._last_ya)  # nan for the first
            v = float(speed[i])
            if math.isnan(v) and dt <= self.max_gap_s:
                v = moved / dt
            if dt <= 10.0 * self.max_gap_s and math.isfinite(dt):
                self._intervals.append(dt)
            h = self._heading(ti, x, y, float(h_true[i]), float(h_course[i]), v)
            self._last_t, self._last_xa, self._last_ya = ti, x, y
            if math.isnan(h):
                self.skips.skip(R_NO_HEADING)
                continue
            # Continuous with the previous heading; the first one in [-pi, pi).
            h = _wrap(h) if math.isnan(self._last_h) else self._last_h + _wrap(h - self._last_h)
            self._last_h = h
            c, s = math.cos(h), math.sin(h)
            ax, ay = self.antenna_x_m, self.antenna_y_m
            rows.append((ti, x - (c * ax - s * ay), y - (s * ax + c * ay), h, v))
        if not rows:
            return Poses.empty()
        new = np.array(rows, float).T
        self._append(new)
        return Poses(t=new[_T], x_m=new[_X], y_m=new[_Y], heading_rad=new[_H], speed_mps=new[_V])

    def _heading(self, t: float, x: float, y: float, h_true: float, h_course: float, v: float):
        """The heading for this fix (not yet unwrapped), or nan when none is known."""
        if not math.isnan(h_true):
            self._anchor = (t, x, y)
            return h_true
        fast = v >= self.min_speed_mps  # False for nan
        if math.isnan(h_course):
            self._courses.clear()
        else:
            self._courses.append(complex(math.cos(h_course), math.sin(h_course)))
            if fast:
                self._anchor = (t, x, y)
                return h_course
            # creeping (see 4.): the course where the last ones agree
            agree = len(self._courses) == self._courses.maxlen and (
                abs(sum(self._courses)) / len(self._courses) >= self._creep_min_r
            )
            if v >= self.creep_course_speed_mps and agree:
                self._anchor = (t, x, y)
                return h_course
            # else the chord (from the start too, see 5.), as long as a slow start's: the
            # fixes' jitter at both ends of a 2 m chord is ten degrees
            return self._chord(t, x, y, self.slow_start_baseline_m, self.slow_start_min_speed_mps)
        # No course at all: the chord from the anchor, once long enough.
        return self._chord(t, x, y, self.heading_baseline_m, self.min_speed_mps)

    def _chord(self, t: float, x: float, y: float, baseline_m: float, min_speed_mps: float):
        """The direction from the anchor fix once the chord is ``baseline_m`` long and was
        driven at ``min_speed_mps`` or faster (else the held heading, maybe nan)."""
        if self._anchor is None:
            self._anchor = (t, x, y)
            return self._last_h
        t0, x0, y0 = self._anchor
        if t - t0 > baseline_m / min_speed_mps:
            # Too slow for a chord (or a gap in the fixes): start a new one from here.
            self._anchor = (t, x, y)
            return self._last_h
        if math.hypot(x - x0, y - y0) >= baseline_m:
            self._anchor = (t, x, y)
            return math.atan2(y - y0, x - x0)
        return self._last_h

    def _append(self, new: np.ndarray) -> None:
        k = new.shape[1]
        n = self._end - self._start
        if self._end + k > self._buf.shape[1]:
            cap = self._buf.shape[1]
            while n + k > cap // 2:
                cap *= 2
            buf = np.empty((5, cap))
            buf[:, :n] = self._buf[:, self._start : self._end]
            self._buf, self._start, self._end = buf, 0, n
        self._buf[:, self._end : self._end + k] = new
        self._end += k

    def trim(self, before_t: float) -> None:
        """Forgets poses older than before_t, keeping the last one at or before it so that
        a time >= before_t can still be interpolated."""
        t = self._buf[_T, self._start : self._end]
        k = int(np.searchsorted(t, before_t, side="right")) - 1
        if k > 0:
            self._start += k

    # -- queries -------------------------------------------------------------------------

    def interpolate(
        self, t_gps
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x_m, y_m, heading_rad, speed_mps, ok) at each GPS time; nan where not ok."""
        shape = np.shape(t_gps)
        tq = np.asarray(t_gps, float).ravel()
        n = self._end - self._start
        if n == 0:
            nan = np.full(shape, np.nan)
            return nan, nan.copy(), nan.copy(), nan.copy(), np.zeros(shape, bool)
        T, X, Y, H, V = self._buf[:, self._start : self._end]
        tol = self.tolerance_s
        idx = np.searchsorted(T, tq, side="right")
        i0 = np.clip(idx - 1, 0, n - 1)
        i1 = np.clip(idx, 0, n - 1)
        t0, t1 = T[i0], T[i1]
        inside = i0 != i1
        span = np.where(inside, t1 - t0, 1.0)
        w = np.where(inside, (tq - t0) / span, 0.0)
        h = H[i0] + w * (H[i1] - H[i0])
        v = V[i0] + w * (V[i1] - V[i0])
        x = X[i0] + w * (X[i1] - X[i0])
        y = Y[i0] + w * (Y[i1] - Y[i0])
        # Outside the track (before the first or after the last pose): dead-reckon along
        # the end pose for the (at most tolerance_s) distance.
        dt = np.where(inside, 0.0, tq - t0)
        step = np.where(np.isfinite(v), v, 0.0) * dt
        x = x + step * np.cos(h)
        y = y + step * np.sin(h)
        near = np.where(inside, np.minimum(tq - t0, t1 - tq), np.abs(dt))
        ok = (near <= tol) & np.isfinite(tq)
        ok &= ~inside | (span <= self.max_gap_s + 1e-6)
        ok &= np.isfinite(x) & np.isfinite(y) & np.isfinite(h)
        bad = ~ok
        out = []
        for a in (x, y, h, v):
            a[bad] = np.nan
            out.append(a.reshape(shape))
        return out[0], out[1], out[2], out[3], ok.reshape(shape)
