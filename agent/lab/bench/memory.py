"""Section (c): peak memory of a replay, for a 10-minute and a 60-minute trip.

A replay must stream: the radar log is read in chunks of 65536 frames, the pose track, the
clock window and the decoder keep a few seconds, the segmenter one open segment. What is
kept for the whole trip is small and said so: the fixes of the NMEA log (read whole by
agent.car.io.nmealog: 72 bytes a fix, 2.6 MB for an hour at 10 Hz) and the messages (one per
segment). Each replay runs in a child process of its own; its peak resident set is the
kernel's high-water mark (VmHWM in /proc/self/status; ru_maxrss where there is no /proc),
read at the end of the replay, with the same taken after the imports and the pipeline's
setup so the replay's own share shows.
"""

from __future__ import annotations

import resource
from pathlib import Path

TARGET_RATIO = 1.10  # 60-minute peak within 10 % of the 10-minute one


def _status_kb(key: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def peak_rss_kb() -> int:
    """The process's peak resident set so far, in KiB."""
    v = _status_kb("VmHWM")
    if v is not None:
        return v
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB on Linux


def rss_kb() -> int | None:
    return _status_kb("VmRSS")


def judge(short: dict, long: dict) -> dict:
    """{ratio, pass} of the long trip's peak against the short one's."""
    ratio = long["peak_rss_kb"] / max(1, short["peak_rss_kb"])
    return {"ratio": ratio, "pass": ratio <= TARGET_RATIO}
