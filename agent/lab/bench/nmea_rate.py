"""Section (g)'s NMEA row: the parser's lines per second, fed as a replay feeds it (issue 14).

One child reads the trips' NMEA logs (outside the clock) and groups their lines by receive
time as agent.car.replay.trip_events hands them to the driver (one ``feed`` per receive
time, mostly one line). It then parses them with the parser as shipped (its fast path) and
with ``NmeaParser(fast=False)``, the general per-line path that was the parser before the
fast path (the baseline): the same lines, the runs interleaved, the best of ROUNDS each on
the child's CPU clock. tests/test_nmea_fast.py holds the two to the same output.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from agent.car.gps.nmea import NmeaParser, host_time
from agent.car.io.nmealog import iter_nmea_lines
from agent.car.trip import find_trip
from agent.lab.bench.proc import run_task

ROUNDS = 3  # the best of three: the machine is shared, and a run is a few seconds at most
TARGET_LPS = 100_000.0


def _chunks(path: Path) -> list[list[str]]:
    """The log's lines in the replay's hand-overs (consecutive lines of one receive time)."""
    lines = list(iter_nmea_lines(path))
    if not lines:
        return []
    stamped = np.array([host_time(x) for x in lines], float)
    at = np.fmax.accumulate(np.where(np.isnan(stamped), -np.inf, stamped))
    cuts = np.flatnonzero(at[1:] != at[:-1]) + 1
    bounds = [0, *cuts.tolist(), len(lines)]
    return [lines[i:j] for i, j in zip(bounds[:-1], bounds[1:], strict=True)]


def _parse_s(logs: list[tuple[str, list[list[str]]]], fast: bool) -> tuple[float, int]:
    """CPU seconds to parse every log, and the fixes made."""
    fixes = 0
    t0 = time.process_time()
    for where, chunks in logs:
        p = NmeaParser(fast=fast)
        n = 1
        for chunk in chunks:
            p.feed(chunk, where_prefix=where, first_line=n)
            n += len(chunk)
        p.flush()
        fixes += p.fixes
    return time.process_time() - t0, fixes


def child(args: dict, emit) -> None:
    """Child task: both paths over the NMEA logs of the trips ``args["trips"]``."""
    gps = [str(find_trip(t).gps) for t in args["trips"]]
    logs = [(p, _chunks(Path(p))) for p in gps]
    lines = sum(len(c) for _, ch in logs for c in ch)
    best = {True: float("inf"), False: float("inf")}
    made = {}
    for _ in range(ROUNDS):
        for fast in (True, False):
            s, made[fast] = _parse_s(logs, fast)
            best[fast] = min(best[fast], s)
    emit(
        {
            "kind": "result",
            "lines": lines,
            "feeds": sum(len(ch) for _, ch in logs),
            "fast_s": best[True],
            "general_s": best[False],
            "same_fixes": made[True] == made[False],
        }
    )


def run(trips: list[Path], settings) -> dict:
    r = run_task("nmea_rate", {"trips": [str(t) for t in trips]}, settings, timeout=600)
    if r is None:
        raise RuntimeError("the NMEA rate bench did not finish in 600 s")
    return r


def report_row(rep, labels: list[str], r: dict) -> None:
    """The row and its target, in section (g)."""
    fast = r["lines"] / r["fast_s"] if r["fast_s"] > 0 else 0.0
    general = r["lines"] / r["general_s"] if r["general_s"] > 0 else 0.0
    rep.line(
        f"    NMEA lines/s ({' + '.join(labels)}: {r['lines']:,} lines in {r['feeds']:,} feeds, "
        "fed as the replay feeds them, the file's reading not included): "
        f"ours {fast:,.0f}, the general per-line path (baseline) {general:,.0f}, "
        f"{fast / general if general else 0.0:.2f}x"
        + ("" if r["same_fixes"] else "; THE TWO MADE DIFFERENT FIXES")
    )
    rep.target(
        f"issue 14: NMEA parsing >= {TARGET_LPS:,.0f} lines/s",
        fast >= TARGET_LPS and r["same_fixes"],
        f"{fast:,.0f} lines/s ({fast / general if general else 0.0:.2f}x the general path's "
        f"{general:,.0f})",
    )
