"""Host receive time -> GPS time ("GPS as the clock", docs/formats.md §2 (NMEA) and §4
(vehicle file)).

The GPS fix's own time (``t_utc``, from the sentence) is the time base of the trip: it is
what the poses are stamped with. Radar frames only carry the host's receive time, and so
does the NMEA log's prefix. For one NMEA epoch

    t_host = t_utc + clock_offset + latency,

where ``clock_offset`` is the host clock's error against GPS (unknown, slowly drifting,
occasionally stepped by NTP) and ``latency`` >= 0 is the receiver's output delay (the
time to compute the fix and clock the sentence out over the serial line: tens of ms,
jittery, never negative). The samples ``d = t_host - t_utc`` therefore scatter *above*
``clock_offset`` and their lower edge is ``clock_offset + latency_min``. A mean would be
pulled up by every slow sentence; the lower edge is stable. We take a low quantile (not
the bare minimum, so that one sample with a bad receiver time cannot drag it down) over a
sliding window of a minute (so that drift of the host clock is followed: an undisciplined
crystal drifts 20-100 ppm, at most 6 ms over the window), and

    to_gps(t_host) = t_host - offset,  offset = low_quantile(d) - latency_floor_s.

``latency_floor_s`` is the receiver's known minimum output latency (0 by default): it
cannot be learnt from NMEA alone (only a PPS could), so what is left is a constant shift
of at most that minimum, the same for every detection.

A step of the host clock (NTP setting it) shows as every new sample far from the
estimate; after ``step_samples`` of them in a row the window restarts from the new ones
instead of waiting for the old samples to age out.

Without a host prefix in the NMEA log there is nothing to synchronise: the radar log's
clock is taken to be UTC already (offset 0), which is what a recorder that stamps frames
with a GPS-disciplined clock produces.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from agent.gps.fixes import Fixes


class ClockSync:
    def __init__(
        self,
        window_s: float = 60.0,
        quantile: float = 0.05,
        latency_floor_s: float = 0.0,
        step_s: float = 1.0,
        step_samples: int = 5,
    ):
        self.window_s = window_s
        self.quantile = quantile
        self.latency_floor_s = latency_floor_s
        self.step_s = step_s
        self.step_samples = step_samples
        self._t: deque[float] = deque()  # host time of each sample in the window
        self._d: deque[float] = deque()  # t_host - t_utc of each sample
        self._estimate = np.nan  # low quantile of the window (before the latency floor)
        self._outliers: list[tuple[float, float]] = []  # consecutive samples far off
        self.samples = 0  # samples used, all time
        self.steps = 0  # host clock steps detected

    @property
    def has_host_time(self) -> bool:
        """True once a fix with a host receive time has been seen."""
        return self.samples > 0

    @property
    def offset_s(self) -> float:
        """t_host - t_gps; 0 while no host-stamped fix has been seen."""
        if np.isnan(self._estimate):
            return 0.0
        return float(self._estimate - self.latency_floor_s)

    def update(self, fixes: Fixes) -> None:
        """Takes the (t_host, t_utc) pairs of new fixes; fixes without a host time are
        ignored."""
        if not len(fixes):
            return
        th = np.asarray(fixes.t_host, float)
        tu = np.asarray(fixes.t_utc, float)
        keep = np.isfinite(th) & np.isfinite(tu)
        if not keep.any():
            return
        for t, d in zip(th[keep].tolist(), (th[keep] - tu[keep]).tolist(), strict=True):
            self._add(t, d)
        self._refresh()

    def to_gps(self, t_host) -> np.ndarray:
        return np.asarray(t_host, float) - self.offset_s

    # -- internals -----------------------------------------------------------------------

    def _add(self, t: float, d: float) -> None:
        self.samples += 1
        est = self._estimate
        if not np.isnan(est) and abs(d - est) > self.step_s:
            # Far from the estimate: a stuck serial buffer (high), a bad receiver time, or
            # a host clock step. Kept aside; only a run of them is believed.
            self._outliers.append((t, d))
            if len(self._outliers) >= self.step_samples:
                self.steps += 1
                self._t = deque(o[0] for o in self._outliers)
                self._d = deque(o[1] for o in self._outliers)
                self._outliers = []
                self._estimate = np.nan
                self._refresh()
            return
        self._outliers = []
        self._t.append(t)
        self._d.append(d)
        if np.isnan(est):
            self._estimate = d  # a first value, refined by _refresh at the end of update
        # Keep the window bounded in time (memory and drift tracking).
        while self._t and self._t[0] < t - self.window_s:
            self._t.popleft()
            self._d.popleft()

    def _refresh(self) -> None:
        if self._d:
            d = np.fromiter(self._d, float, len(self._d))
            self._estimate = float(np.quantile(d, self.quantile, method="lower"))
