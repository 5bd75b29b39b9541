"""Progress of a replay, for the commands that replay trips (replay, evaluate, calibrate,
plot): at a terminal a percentage updated in place; elsewhere (a log, CI) a line every
PROGRESS_EVERY_S seconds, so that a long run is never silent. Trips replayed by worker
processes (replay --jobs): a whole line per trip replayed, since several percentages
updated in place on one line would overwrite each other."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

PROGRESS_EVERY_S = 10.0  # a run longer than this says how far it is
CANDUMP_LINE_BYTES = 40  # about one candump line: enough for a rough percentage


def replay_progress(files, stream=None) -> Callable[[int], None] | None:
    """A ``progress(frames)`` callback for agent.car.replay.replay_trip, by the share of the
    radar log read (None when the log's size is unknown)."""
    stream = stream or sys.stderr
    try:
        size = files.radar.stat().st_size
    except OSError:
        return None
    gz = files.radar.suffix == ".gz"
    est_frames = max(1, size * (6 if gz else 1) // CANDUMP_LINE_BYTES)  # gzip: ~6x smaller
    tty = hasattr(stream, "isatty") and stream.isatty()
    t0 = time.monotonic()
    next_line = t0 + PROGRESS_EVERY_S

    def show(frames: int) -> None:
        nonlocal next_line
        pct = min(99, 100 * frames // est_frames)
        if tty:
            print(f"\r  {files.name}: {pct:3d}% ({frames} frames)", end="", file=stream)
            if pct >= 99:
                print("\r" + " " * 60 + "\r", end="", file=stream)
            return
        now = time.monotonic()
        if now >= next_line:
            next_line = now + PROGRESS_EVERY_S
            print(
                f"parkagent: {files.name}: about {pct}% read ({frames} frames, {now - t0:.0f} s)",
                file=stream,
                flush=True,
            )

    return show


def pool_progress(stream=None) -> Callable:
    """A progress callback for agent.car.replay_pool.TripPool: a line per trip replayed, in
    the order they finish, and one when none has finished for a while."""
    stream = stream or sys.stderr

    def show(status) -> None:
        if status.finished is not None:
            text = f"{status.finished} replayed ({status.done} of {status.total} trips)"
        else:
            running = ", ".join(status.running) or "-"
            text = (
                f"{status.done} of {status.total} trips replayed; replaying {running} "
                f"({status.elapsed_s:.0f} s)"
            )
        print(f"parkagent: {text}", file=stream, flush=True)

    return show
