"""The replay's test of frames far from every NMEA line (agent.car.replay._near_the_gps): a
batch inside the span that the lines cover without a gap is taken whole, and gives what the
search per frame gives, on lines with and without such gaps, frames at the edges, nan."""

from __future__ import annotations

import numpy as np

from agent.car.can_frames import FrameBatch
from agent.car.replay import R_RADAR_FAR, RADAR_FAR_S, _near_span, _near_the_gps
from agent.model.errors import SkipCounter


def _batch(t) -> FrameBatch:
    n = len(t)
    return FrameBatch(
        t=np.asarray(t, float), can_id=np.arange(n, dtype=np.uint32),
        dlc=np.full(n, 8, np.uint8), data=np.zeros((n, 8), np.uint8),
    )  # fmt: skip


def test_the_span_is_where_every_time_is_near():
    key = np.array([1000.0, 1500.0, 2600.0])
    lo, hi = _near_span(key)
    assert lo > 1000.0 - RADAR_FAR_S and hi < 2600.0 + RADAR_FAR_S
    assert _near_span(np.array([1000.0, 1000.0 + 2 * RADAR_FAR_S])) is None  # a gap
    assert _near_span(np.empty(0)) is None
    assert _near_span(np.array([5.0])) is not None


def test_a_batch_in_the_span_keeps_what_the_search_keeps():
    rng = np.random.default_rng(4)
    kept_all = cut = 0
    for _ in range(300):
        gaps = rng.choice([1.0, 300.0, 1100.0, 1300.0], rng.integers(1, 8))
        key = np.sort(1.7e9 + np.cumsum(gaps))
        span = _near_span(key)
        t = rng.uniform(key[0] - 900, key[-1] + 900, rng.integers(1, 50))
        if rng.random() < 0.1:
            t[0] = np.nan
        for b in (_batch(t), _batch(np.clip(t, key[0], key[-1]))):
            s1, s2 = SkipCounter(), SkipCounter()
            fast, slow = _near_the_gps(b, key, s1, span), _near_the_gps(b, key, s2, None)
            assert np.array_equal(fast.t, slow.t, equal_nan=True)
            assert s1.counts.get(R_RADAR_FAR, 0) == s2.counts.get(R_RADAR_FAR, 0)
            kept_all += len(slow) == len(b)
            cut += len(slow) < len(b)
    assert kept_all > 100 and cut > 50  # both outcomes met
