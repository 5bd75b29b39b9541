"""Cuts the stream of poses and projected points into segments (pure, incremental).

The seed paper cuts a trip where the probe's heading has turned by more than 90 degrees,
so that each segment is one pass along a row: "adjacent along the row" and the gap
lengths only mean something on a roughly straight pass. We cut there too, and wherever a
cut is needed anyway:

- a GPS outage: without poses the detections cannot be placed, and the car may be
  anywhere when the fixes come back (a gap beyond ``time_jump_s``, or a pose not after
  the previous one, is counted as a time jump);
- a position jump: a step longer than the car can drive in its time (a fix thousands of
  km off, with valid checksums). The cut comes *before* the jumping pose, as for an
  outage, so no segment spans the jump (its path would be thousands of km long), and it
  is counted;
- a maximum length or duration: bounds the memory and the latency of a segment;
- the end of the input.

The reference heading of a segment is taken once the car has travelled ``settle_m`` into
it, not at its first pose: a segment that is born in the middle of a U-turn (the first
half of the turn closed the previous one) would otherwise be cut again as the turn
completes, leaving a stub of a few metres.

Points arrive later than the poses that bracket them (a detection is projected only once
the GPS has covered its time), so a segment whose end is known is held back until the
caller's watermark says that every point before its end has been delivered.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.car.points import Poses, ProjectedPoints, Segment
from agent.model.errors import SkipCounter

# No fix for this long is a GPS outage: the car may be anywhere when the fixes come back,
# so the open segment ends (here on the GPS clock; agent.car.driver cuts on the host clock).
GPS_LOSS_S = 3.0
R_POSITION_JUMP = "gps: position jump (segment cut)"
R_TIME_FORWARD = "gps: time jumped forward (segment cut)"


@dataclass(frozen=True)
class SegmenterParams:
    max_turn_deg: float = 90.0
    settle_m: float = 10.0
    max_gap_s: float = GPS_LOSS_S
    max_length_m: float = 600.0
    max_duration_s: float = 300.0
    # A step between poses longer than a car can drive in the time (250 km/h, plus the
    # fixes' noise and multipath) is a fix in the wrong place, not motion.
    max_speed_mps: float = 70.0
    jump_slack_m: float = 20.0
    # A gap longer than the longest segment is counted as a time jump, not an outage.
    time_jump_s: float = 300.0


class Segmenter:
    def __init__(self, params: SegmenterParams | None = None):
        self.params = params or SegmenterParams()
        self._index = 0
        self._poses: list[Poses] = []  # poses of the open segment
        self._points: list[ProjectedPoints] = []  # points not yet handed to a segment
        self._start_t: float | None = None
        self._last: tuple[float, float, float] | None = None  # t, x, y of the last pose
        self._dist_m = 0.0
        self._ref_heading: float | None = None
        self._pending: list[tuple[int, Poses, str]] = []  # closed, waiting for points
        self.segments_closed = 0
        self.skips = SkipCounter()  # the jumps that cut a segment

    # -- input -------------------------------------------------------------------------

    def push_points(self, points: ProjectedPoints) -> None:
        if len(points):
            self._points.append(points)

    def push_poses(self, poses: Poses) -> None:
        """Feeds new poses (in time order); cuts are decided here."""
        n = len(poses)
        i = 0
        while i < n:
            i = self._consume(poses, i)

    def _consume(self, poses: Poses, i: int) -> int:
        """Adds poses[i:] up to the first cut; returns the index to go on from."""
        p = self.params
        t = poses.t[i:]
        x = poses.x_m[i:]
        y = poses.y_m[i:]
        h = poses.heading_rad[i:]
        if self._last is None:
            self._start_new(float(t[0]), float(x[0]), float(y[0]))
        lt, lx, ly = self._last
        prev_t = np.concatenate([[lt], t[:-1]])
        step = np.hypot(np.diff(np.concatenate([[lx], x])), np.diff(np.concatenate([[ly], y])))
        dist = self._dist_m + np.cumsum(step)
        dt = t - prev_t
        jump = step > p.max_speed_mps * np.maximum(dt, 0.0) + p.jump_slack_m
        gap = (dt > p.max_gap_s) | (dt < 0.0) | jump
        too_long = (dist > p.max_length_m) | ((t - self._start_t) > p.max_duration_s)
        # The reference heading: the first pose at or beyond settle_m, unless already set.
        ref = self._ref_heading
        if ref is None:
            settled = np.nonzero(dist >= p.settle_m)[0]
            ref_at = int(settled[0]) if settled.size else None
            ref_arr = np.full(t.shape, np.nan)
            if ref_at is not None:
                ref_arr[ref_at:] = h[ref_at]
        else:
            ref_arr = np.full(t.shape, ref)
        with np.errstate(invalid="ignore"):
            turned = np.abs(_wrap(h - ref_arr)) > np.radians(p.max_turn_deg)
        cut = gap | too_long | turned
        hits = np.nonzero(cut)[0]
        k = int(hits[0]) if hits.size else len(t)
        # Poses before the cut join the open segment.
        if k > 0:
            self._poses.append(poses.take(slice(i, i + k)))
            self._last = (float(t[k - 1]), float(x[k - 1]), float(y[k - 1]))
            self._dist_m = float(dist[k - 1])
            if self._ref_heading is None and not np.isnan(ref_arr[k - 1]):
                self._ref_heading = float(ref_arr[k - 1])
        if k == len(t):
            return i + k
        if gap[k]:
            reason = "gps_outage"
            if jump[k]:
                reason = "position_jump"
                self.skips.skip(R_POSITION_JUMP)
            elif dt[k] > p.time_jump_s:
                self.skips.skip(R_TIME_FORWARD)
            self._close(reason)
            self._start_new(float(t[k]), float(x[k]), float(y[k]))
            return i + k
        reason = (
            "heading"
            if turned[k]
            else "max_length"
            if dist[k] > p.max_length_m
            else ("max_duration")
        )
        # The cut pose ends this segment and starts the next one, so no time is lost.
        self._poses.append(poses.take(slice(i + k, i + k + 1)))
        self._close(reason)
        self._start_new(float(t[k]), float(x[k]), float(y[k]))
        self._poses.append(poses.take(slice(i + k, i + k + 1)))
        return i + k + 1

    def _start_new(self, t: float, x: float, y: float) -> None:
        self._start_t = t
        self._last = (t, x, y)
        self._dist_m = 0.0
        self._ref_heading = None

    def _close(self, reason: str) -> None:
        poses = Poses.concat(self._poses)
        self._poses = []
        if len(poses) >= 2:
            self._pending.append((self._index, poses, reason))
            self._index += 1

    # -- output ------------------------------------------------------------------------

    def pop_ready(self, watermark_t: float) -> list[Segment]:
        """Closed segments whose points have all arrived (every point with t <= end has
        been pushed once the caller's watermark has passed the segment's end)."""
        out = []
        while self._pending and self._pending[0][1].t[-1] <= watermark_t:
            index, poses, reason = self._pending.pop(0)
            out.append(self._make(index, poses, reason))
        self._drop_points_before(self._oldest_needed_t())
        return out

    def close(self) -> list[Segment]:
        """End of input: the open segment closes and everything pending is handed out."""
        if self._poses:
            self._close("end")
        self._last = None
        out = self.pop_ready(np.inf)
        self._points = []
        return out

    def open_span(self) -> tuple[float, float] | None:
        """The open segment's time span, for status reports."""
        if not self._poses:
            return None
        return float(self._poses[0].t[0]), float(self._poses[-1].t[-1])

    def buffered_points(self) -> int:
        return sum(len(p) for p in self._points)

    def _make(self, index: int, poses: Poses, reason: str) -> Segment:
        t0, t1 = float(poses.t[0]), float(poses.t[-1])
        pts = ProjectedPoints.concat(self._points)
        self._points = [pts] if len(pts) else []
        sel = (pts.t >= t0) & (pts.t <= t1) if len(pts) else np.zeros(0, bool)
        self.segments_closed += 1
        return Segment(index=index, points=pts.take(sel), poses=poses, close_reason=reason)

    def _oldest_needed_t(self) -> float:
        if self._pending:
            return float(self._pending[0][1].t[0])
        if self._poses:
            return float(self._poses[0].t[0])
        if self._last is not None:
            return self._last[0]
        return -np.inf

    def _drop_points_before(self, t: float) -> None:
        """Points older than every segment still to be built belong to none (they fell in
        a GPS outage): dropping them keeps memory bounded."""
        if not self._points or not np.isfinite(t) or self._points[0].t.min() >= t:
            return
        pts = ProjectedPoints.concat(self._points)
        keep = pts.t >= t
        self._points = [pts.take(keep)] if keep.any() else []


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi
