"""agent.car.can_frames.FrameBuffer: what the driver holds while the GPS catches up. Its
views are the frames concatenation would give, and stay so after later appends."""

from __future__ import annotations

import numpy as np

from agent.car.can_frames import FrameBatch, FrameBuffer


def _batch(rng, n: int, width: int, channels: tuple[str, ...], t0: float) -> FrameBatch:
    data = rng.integers(0, 256, (n, width), dtype=np.uint8)
    dlc = rng.integers(0, width + 1, n).astype(np.uint8)
    data[np.arange(width)[None, :] >= dlc[:, None]] = 0
    return FrameBatch(
        t=t0 + np.sort(rng.random(n)),
        can_id=rng.integers(0, 0x800, n).astype(np.uint32),
        dlc=dlc,
        data=data,
        channel=rng.integers(0, len(channels), n).astype(np.int16),
        channels=channels,
        fd=rng.random(n) < (0.5 if width > 8 else 0.0),
    )


def _same(a: FrameBatch, b: FrameBatch) -> None:
    assert np.array_equal(a.t, b.t) and np.array_equal(a.can_id, b.can_id)
    assert np.array_equal(a.dlc, b.dlc) and np.array_equal(a.fd, b.fd)
    w = max(a.width, b.width)
    pad = [np.pad(x.data, ((0, 0), (0, w - x.width))) for x in (a, b)]
    assert np.array_equal(pad[0], pad[1])
    assert list(a.channel_names()) == list(b.channel_names())


def test_views_are_the_concatenated_frames_and_outlive_appends():
    rng = np.random.default_rng(3)
    buf = FrameBuffer()
    held: list[FrameBatch] = []
    handed: list[tuple[FrameBatch, FrameBatch]] = []  # (view, what it must stay)
    shapes = [(8, ("can0",)), (8, ("can1", "can0")), (64, ("can2",)), (8, ("",))]
    for k in range(60):
        width, channels = shapes[k % len(shapes)]
        b = _batch(rng, int(rng.integers(1, 900)), width, channels, float(k))
        buf.append(b)
        held.append(b)
        ref = FrameBatch.concat(held)
        assert len(buf) == len(ref)
        _same(buf.view(0, len(buf)), ref)
        # all of it at times (the driver releases everything held), else a part
        take = len(buf) if k % 5 == 4 else int(rng.integers(0, len(buf) + 1))
        view = buf.view(0, take)
        handed.append((view, ref.take(slice(0, take))))
        buf.drop(take)
        rest = ref.take(slice(take, None))
        held = [rest] if len(rest) else []
    for view, want in handed:  # none was overwritten by what came later
        _same(view, want)
    assert buf.view(0, len(buf)).width == 64  # widened once for the CAN FD frames
