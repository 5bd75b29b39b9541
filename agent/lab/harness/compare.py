"""The live run against the replay: per stall, reported or not, last and majority state;
the timing that may make them differ; the verdict and its report.

What is compared. The replay is of the trip as it was played (files.write_as_played): each
frame at the time it went out, each NMEA line at the time its write completed. The daemon
stamped them with those times, so the players' lateness (tens to hundreds of ms on a
loaded machine, moving every point by speed * lateness) is in both and cannot make them
differ. What is left is the daemon's own clock: its GPS reader stamps a line when it reads
it, a little after the write, and its front end places a detection with the clock offset
of the fixes in at that moment (live as they come, the replay up to a second ahead). Both
shift the radar clock against the GPS by some milliseconds: delta, the difference of the
two runs' final clock offsets, plus the lateness of any frame whose send time is unknown.
A shift of delta moves every point by speed * delta along the path and the points within
delta of a cut into the neighbouring segment. So a stall may differ only if its judgement
changes when the replay itself is run with the radar clock shifted by +-D, D the bound of
delta (at least MIN_DELTA_S). If live and replay agree exactly nothing more is run;
otherwise the two shifted replays are, and the stalls that change there are the ones
allowed to differ (their number is printed; every other difference fails).
"""

from __future__ import annotations

import math
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from agent.car.replay import replay_trip
from agent.lab.harness.daemon import gps_lines_read
from agent.lab.harness.files import shift_gps

MIN_DELTA_S = 0.02


@dataclass
class StallView:
    states: list[bool] = field(default_factory=list)
    p: list[float] = field(default_factory=list)

    @property
    def last(self) -> bool:
        return self.states[-1]

    @property
    def majority(self) -> str:
        occ = sum(self.states)
        free = len(self.states) - occ
        return "occ" if occ > free else ("free" if free > occ else "tie")


def stall_views(messages: list[dict]) -> dict[str, StallView]:
    out: dict[str, StallView] = {}
    for msg in sorted(messages, key=lambda m: (m["segment"]["t_start"], m.get("seq", 0))):
        for s in msg.get("stalls", []):
            v = out.setdefault(s["id"], StallView())
            v.states.append(bool(s["occupied"]))
            v.p.append(float(s.get("p_occupied", math.nan)))
    return out


def stall_key(v: StallView | None) -> tuple | None:
    return None if v is None else (v.last, v.majority)


def differing_stalls(a: dict[str, StallView], b: dict[str, StallView]) -> set[str]:
    return {k for k in set(a) | set(b) if stall_key(a.get(k)) != stall_key(b.get(k))}


def _state(v: StallView | None) -> str:
    if v is None:
        return "-"
    return f"{'occ' if v.last else 'free'}/{v.majority}"


@dataclass
class Report:
    passed: bool
    text: str
    data: dict


def _pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, max(0, int(round(q * (len(s) - 1)))))]


def offline_replay(trip, gps_shift_s: float = 0.0, workdir: Path | None = None) -> dict:
    files = trip
    if gps_shift_s:
        assert workdir is not None
        files = shift_gps(trip, gps_shift_s, workdir / f"gps-shift-{gps_shift_s:+.3f}.nmea")
    res = replay_trip(files, keep_results=True)
    return {
        "messages": res.messages,
        "offset_s": res.pipeline.front.clock.offset_s,
        "frames": res.frames,
        "fixes": res.fixes,
        "points": res.projected,
        "segments": [
            (float(seg.poses.t[0]), float(seg.poses.t[-1])) if len(seg.poses) else None
            for seg, _r, _m in res.pipeline.results
        ],
    }


def play_timing(frames, times, t0_live, estimated, gps_player, replay, final) -> dict:
    """How the play went and how far the live radar clock sat from the replay's (delta, see
    the module docstring). ``times``: the wall-clock time each frame went out (as written
    into the as-played trip); ``estimated``: the lateness measured for frames whose own
    send time is not known (they were replayed at the recorded pace)."""
    import numpy as np

    out: dict = {}
    late = np.asarray(times, float) - (t0_live + (frames.t - frames.t[0]))
    late = late[np.isfinite(late)].tolist()
    if late:  # against the recorded pace: what the as-played replay takes out
        out["radar_lateness_p50_s"] = _pct(late, 0.5)
        out["radar_lateness_p99_s"] = _pct(late, 0.99)
        out["radar_lateness_max_s"] = max(late)
    if gps_player is not None and gps_player.lateness:
        out["gps_write_lateness_p50_s"] = _pct(gps_player.lateness, 0.5)
        out["gps_write_lateness_max_s"] = max(gps_player.lateness)
    live_offset = final.get("clock_offset_s")
    if live_offset is not None and math.isfinite(replay["offset_s"]):
        # Both runs place a frame stamped t at GPS time t - offset, with the same t.
        clock = replay["offset_s"] - live_offset
        out["clock_shift_s"] = clock
        lo, hi = (_pct(estimated, 0.5), _pct(estimated, 0.99)) if estimated else (0.0, 0.0)
        out["delta_s"] = [clock + lo, clock + hi]
    return out


def trip_report(
    original, trip, rate, offline, live, final, rc, expected, n_frames, timing, gps_player
) -> Report:
    """The verdict: live against the replay of ``trip`` (the trip as played), per stall,
    and whether the daemon took in every frame and NMEA line it was sent."""
    off = stall_views(offline["messages"])
    liv = stall_views(live)
    differ = differing_stalls(off, liv)
    lines = []
    name = original.name
    lines.append(f"harness: trip {name} ({original.radar.parent}), rate {rate:g}")
    readers = final.get("readers", [])
    can = next((r for r in readers if r.get("kind") == "can"), {})
    cc = can.get("counts", {})
    received = int(final.get("frames", 0))
    lost_socket = int(cc.get("socket_drops", 0))
    lost_queue = int(cc.get("frames_dropped_queue_full", 0))
    seen = timing.get("radar_frames_seen")
    handed = int(cc.get("frames", 0))
    lines.append(
        f"  frames: {n_frames} in the log"
        + (f", {seen} seen on the bus" if seen is not None else "")
        + f", {expected} for the radar profile, {handed} read by the daemon's socket, "
        f"{received} through its front end, {max(0, expected - received)} missing (socket "
        f"drops {lost_socket}, queue drops {lost_queue})"
    )
    if received < expected:
        lines.append(f"    the daemon's CAN reader: {dict(sorted(cc.items()))}")
    gw = gps_player.written if gps_player else 0
    gps_read = gps_lines_read(final)
    lines.append(
        f"  gps: {gw} lines written, {gps_read} read by the daemon; fixes live "
        f"{final.get('fixes')} / offline {offline['fixes']}; "
        f"points live {final.get('points')} / offline {offline['points']}"
    )
    if timing:
        parts = []
        if "radar_lateness_p50_s" in timing:
            parts.append(
                f"radar sent late by p50 {timing['radar_lateness_p50_s'] * 1e3:.1f} ms, "
                f"p99 {timing['radar_lateness_p99_s'] * 1e3:.1f} ms"
            )
        if "gps_write_lateness_p50_s" in timing:
            parts.append(
                f"gps written late by p50 {timing['gps_write_lateness_p50_s'] * 1e3:.1f} ms "
                "(both replayed as played)"
            )
        if "clock_shift_s" in timing:
            parts.append(f"clock shift live-replay {timing['clock_shift_s'] * 1e3:+.1f} ms")
        lines.append("  timing: " + "; ".join(parts))
    lines.append(
        f"  messages: offline {len(offline['messages'])}, live {len(live)}; daemon exit {rc}"
    )
    for label, msgs in (("offline", offline["messages"]), ("live", live)):
        for m in msgs:
            seg = m["segment"]
            lines.append(
                f"    {label:7s} seq {m.get('seq')}: {seg['t_end'] - seg['t_start']:6.1f} s, "
                f"{seg['points']:6d} points, {len(m.get('stalls', []))} stalls"
            )
    # Sensitivity: only when something differs (it costs two more replays).
    allowed: set[str] = set()
    delta_bound = None
    if differ:
        d = timing.get("delta_s")
        delta_bound = max(MIN_DELTA_S, *(abs(x) for x in d)) if d else 0.1
        workdir = Path(tempfile.mkdtemp(prefix="parkagent-sensitivity-"))
        try:
            for shift in (-delta_bound, delta_bound):
                other = stall_views(offline_replay(trip, shift, workdir)["messages"])
                allowed |= differing_stalls(off, other)
        finally:
            shutil.rmtree(workdir, ignore_errors=True)
    bad = differ - allowed
    lines.append("")
    lines.append(
        f"  {'stall':12s} {'offline last/maj':>17s} {'live last/maj':>14s} "
        f"{'p off':>6s} {'p live':>6s}  verdict"
    )
    for sid in sorted(set(off) | set(liv)):
        a, b = off.get(sid), liv.get(sid)
        if sid not in differ:
            verdict = "same"
        elif sid in allowed:
            verdict = "DIFFERS (jitter-sensitive: allowed)"
        else:
            verdict = "DIFFERS"
        pa = f"{a.p[-1]:.3f}" if a else "-"
        pb = f"{b.p[-1]:.3f}" if b else "-"
        lines.append(f"  {sid:12s} {_state(a):>17s} {_state(b):>14s} {pa:>6s} {pb:>6s}  {verdict}")
    problems = []
    if rc != 0:
        problems.append(f"daemon exit status {rc}")
    if received < expected:
        problems.append(f"{expected - received} frames not received")
    if gps_read < gw:
        problems.append(f"{gw - gps_read} NMEA lines not read")
    if not live and offline["messages"]:
        problems.append("no message in the spool")
    if bad:
        problems.append(f"{len(bad)} stall(s) differ beyond jitter: {', '.join(sorted(bad))}")
    passed = not problems
    n_stalls = len(set(off) | set(liv))
    tol = (
        f"allowed {len(allowed)} jitter-sensitive (offline shifted by +-{delta_bound * 1e3:.0f} ms)"
        if differ
        else "allowed 0: none differ"
    )
    lines.append("")
    lines.append(
        f"  result: {'PASS' if passed else 'FAIL'}: {n_stalls} stalls, {len(differ)} differ; "
        f"{tol}" + ("" if passed else f"; {'; '.join(problems)}")
    )
    data = {
        "trip": name,
        "rate": rate,
        "passed": passed,
        "problems": problems,
        "frames_played": n_frames,
        "frames_expected": expected,
        "frames_received": received,
        "frames_read": handed,
        "frames_seen_on_bus": seen,
        "gps_lines_written": gw,
        "gps_lines_read": gps_read,
        "socket_drops": lost_socket,
        "queue_drops": lost_queue,
        "daemon_exit": rc,
        "messages_offline": len(offline["messages"]),
        "messages_live": len(live),
        "stalls": {
            sid: {
                "offline": _state(off.get(sid)),
                "live": _state(liv.get(sid)),
                "differs": sid in differ,
                "allowed": sid in allowed,
            }
            for sid in sorted(set(off) | set(liv))
        },
        "differ": sorted(differ),
        "allowed": sorted(allowed),
        "delta_bound_s": delta_bound,
        "timing": timing,
        "daemon_stats": final,
    }
    return Report(passed, "\n".join(lines), data)
