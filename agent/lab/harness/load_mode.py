"""The harness's load mode: the bus saturated (load_gen.py) for a number of seconds while the
daemon runs; prints frames sent, received and dropped, the daemon's CPU share (from
/proc/<pid>/stat) and its memory."""

from __future__ import annotations

import math
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from agent.car.pipeline import FrontEnd
from agent.lab.harness.compare import Report
from agent.lab.harness.daemon import DaemonProcess, cpu_seconds, daemon_argv, rss_kb, wait_taken_in
from agent.lab.harness.gps import PtyGps
from agent.lab.harness.load_gen import LoadDrive, RawSender, load_frames
from agent.lab.harness.vcan import VM_HINT, HarnessEnvError, bring_up_vcan, sysfs_attr
from agent.model.errors import InputError
from agent.model.vehicle import load_vehicle


def run_load(
    channel: str = "vcan0",
    seconds: float = 60.0,
    fps: float = 8000.0,
    work: str | Path | None = None,
    keep: bool = False,
    echo: bool = True,
    timeout_s: float = 900.0,
    vehicle_file: str | Path | None = None,
    log: Callable[[str], None] | None = None,
) -> Report:

    log = log or (lambda s: print(f"harness: {s}", file=sys.stderr, flush=True))
    if shutil.which("ip") is None and sysfs_attr(channel, "type") is None:
        raise HarnessEnvError(VM_HINT)
    log(f"{channel}: {bring_up_vcan(channel)}")
    t_begin = time.monotonic()
    vehicle_file = Path(vehicle_file) if vehicle_file else _shipped_vehicle()
    workdir = Path(work) if work else Path(tempfile.mkdtemp(prefix="parkagent-load-"))
    workdir.mkdir(parents=True, exist_ok=True)
    pty = PtyGps(workdir / "gps")
    stats_path = workdir / "stats.json"
    daemon = DaemonProcess(
        daemon_argv(channel, pty.link, workdir / "state", vehicle_file, None, stats_path),
        echo=echo,
    )
    sender = gps_thread = None
    stop_gps = threading.Event()
    try:
        daemon.start()
        vehicle = load_vehicle(vehicle_file)
        profile = FrontEnd(vehicle).profile
        drive = LoadDrive()
        t_prep = time.monotonic()
        t_rel, ids, payloads = load_frames(profile, vehicle, drive, seconds, fps)
        log(f"prepared {len(t_rel)} frames in {time.monotonic() - t_prep:.1f} s")
        if not daemon.wait_ready(timeout_s - (time.monotonic() - t_begin)):
            raise RuntimeError(f"the daemon did not become ready:\n{daemon.tail()}")
        sender = RawSender(channel, t_rel, ids, payloads)

        def gps_loop() -> None:
            sender.first.wait()
            t0 = sender.t0
            k = 0
            while not stop_gps.is_set():
                due = t0 + k * 0.1
                left = due - time.time()
                if left > 0 and stop_gps.wait(left):
                    return
                for line in drive.fix_lines(k * 0.1, due):
                    pty.write_line(line)
                k += 1

        gps_thread = threading.Thread(target=gps_loop, name="load-gps", daemon=True)
        gps_thread.start()
        cpu0 = rss0 = None
        samples = []
        sender.start()
        sender.first.wait()
        cpu0, wall0 = cpu_seconds(daemon.pid), time.monotonic()
        rss0 = rss_kb(daemon.pid)
        while sender.is_alive():
            sender.join(timeout=1.0)
            samples.append(rss_kb(daemon.pid) or 0)
        cpu1, wall1 = cpu_seconds(daemon.pid), time.monotonic()
        log(f"sent {sender.sent} frames in {wall1 - wall0:.1f} s; letting the daemon catch up")
        at_end = daemon.stats() or {}
        t_catch = time.monotonic()
        wait_taken_in(daemon, sender.sent, timeout_s=120.0)
        catch_up_s = time.monotonic() - t_catch
        stop_gps.set()
        before = daemon.stats() or {}
        rc = daemon.terminate(timeout_s=max(60.0, timeout_s - (time.monotonic() - t_begin)))
        final = daemon.stats() or before
    finally:
        stop_gps.set()
        if sender is not None:
            sender.stop()
        daemon.kill()
        pty.close()
        if not keep and not work:
            shutil.rmtree(workdir, ignore_errors=True)
    can = next((r for r in final.get("readers", []) if r.get("kind") == "can"), {})
    cc = can.get("counts", {})
    received = int(before.get("frames", final.get("frames", 0)))
    sent = sender.sent
    span = (sender.t_end or 0) - (sender.t0 or 0)
    cpu = (cpu1 - cpu0) / (wall1 - wall0) if cpu0 is not None and cpu1 is not None else math.nan
    dropped = max(0, sent - received)
    lines = [
        f"harness --load on {channel}: {seconds:g} s at {fps:g} frames/s requested",
        f"  frames sent      {sent} in {span:.1f} s ({sent / span if span else 0:.0f}/s), "
        f"send errors {sender.send_errors}",
        f"  frames received  {received}",
        f"  frames dropped   {dropped} (socket drops {cc.get('socket_drops', 0)}, "
        f"queue drops {cc.get('frames_dropped_queue_full', 0)})",
        f"  daemon CPU       {cpu * 100:.0f} % of one core while sending "
        f"(utime+stime from /proc/{daemon.pid}/stat)",
        f"  daemon memory    RSS {rss0} kB at start, peak {max(samples or [0])} kB, "
        f"{samples[-1] if samples else None} kB at end of sending",
        f"  keeping up       front end {at_end.get('radar_lag_s')} s behind the bus when sending "
        f"stopped (stats written every 1 s), inbox {at_end.get('inbox')} batches; all in "
        f"{catch_up_s:.1f} s later",
        f"  pipeline         {final.get('detections')} detections, {final.get('points')} points, "
        f"{final.get('fixes')} fixes, {final.get('messages')} messages; daemon exit {rc}",
    ]
    passed = rc == 0 and dropped == 0
    lines.append(f"  result: {'PASS' if passed else 'FAIL'} ({dropped} dropped)")
    data = {
        "seconds": seconds,
        "fps": fps,
        "sent": sent,
        "send_span_s": span,
        "received": received,
        "dropped": dropped,
        "socket_drops": cc.get("socket_drops", 0),
        "queue_drops": cc.get("frames_dropped_queue_full", 0),
        "cpu_share": cpu,
        "rss_kb_start": rss0,
        "rss_kb_peak": max(samples or [0]),
        "lag_at_end_s": at_end.get("radar_lag_s"),
        "catch_up_s": catch_up_s,
        "daemon_exit": rc,
        "messages": final.get("messages"),
        "passed": passed,
        "daemon_stats": final,
    }
    return Report(passed, "\n".join(lines), data)


def _shipped_vehicle() -> Path:
    p = Path(__file__).resolve().parents[3] / "replay_logs" / "pilot" / "vehicle.toml"
    if not p.is_file():
        raise InputError(p, "no vehicle file for the load run: the shipped trips are missing")
    return p
