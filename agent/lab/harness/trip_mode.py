"""The harness's trip mode: a trip through the live daemon, checked against the replay.

Brings the vcans up where it may, starts the daemon (``parkagent run --channel vcan0
--gps-device <pty> ...``), computes the offline replay of the same trip while the daemon
loads, and once the daemon says "ready", plays ``radar.log`` with ``canplayer -I radar.log
vcan0=can0`` (or a python-can player on another interface) and ``gps.nmea`` through a
pseudo-terminal at the recorded pace: each line (host prefix stripped: the daemon stamps it
again) is written at its recorded host time relative to the first radar frame, as observed
on vcan0 by the harness's own socket. Then SIGTERM, the spool is read and the stalls
compared with the offline replay (compare.py).

Several buses. Where the trip's vehicle file names its sensors' channels (Toyota's or the
Mando radars' buses, docs/vehicles/), each bus gets a vcan of its own (``channel`` and the
next numbers: vcan0, vcan1, ...), canplayer maps each logged interface onto its vcan and
the daemon is started with ``--channel can0=vcan0 ...``; for a CAN FD profile the vcans
are brought up with MTU 72.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from agent.lab.harness.compare import Report, offline_replay, play_timing, trip_report
from agent.lab.harness.daemon import DaemonProcess, daemon_argv, wait_taken_in
from agent.lab.harness.files import (
    candump_interfaces,
    gps_schedule,
    radar_frames,
    slice_trip,
    stretch_trip,
)
from agent.lab.harness.gps import GpsPlayer, PtyGps
from agent.lab.harness.players import FrameObserver, PythonCanPlayer
from agent.lab.harness.vcan import bring_up_vcan, bus_interfaces, find_canplayer
from agent.model.errors import InputError


def run_trip(
    trip_dir: str | Path,
    rate: float = 1.0,
    channel: str = "vcan0",
    interface: str = "socketcan",
    work: str | Path | None = None,
    keep: bool = False,
    echo: bool = True,
    timeout_s: float = 900.0,
    log: Callable[[str], None] | None = None,
    first_s: float | None = None,
) -> Report:
    """Plays the trip (its first ``first_s`` seconds; at ``rate``, see files.py) on
    ``channel`` through the live daemon and returns the comparison with the replay."""
    from agent.car.trip import find_trip

    log = log or (lambda s: print(f"harness: {s}", file=sys.stderr, flush=True))
    t_begin = time.monotonic()
    original = find_trip(trip_dir)
    if original.radar.suffix != ".log":
        raise InputError(original.radar, "the harness plays candump -L logs (radar.log)")
    socketcan = interface == "socketcan"
    canplayer_path = None
    from agent.car.radar.profile import load_radars
    from agent.model.vehicle import load_vehicle

    vehicle = load_vehicle(original.vehicle)
    radars = load_radars(vehicle.radar, vehicle.sensors)
    named = [b.channel for b in radars.buses if b.channel is not None]
    # The vehicle's buses, each on a vcan of its own (vcan0, vcan1...), or the one bus.
    buses = bus_interfaces(channel, named) if named else {None: channel}
    if socketcan:
        canplayer_path = find_canplayer()
        for iface in buses.values():
            log(f"{iface}: {bring_up_vcan(iface, fd=radars.needs_fd)}")
    elif named and len(named) > 1:
        raise InputError(
            original.vehicle, f"several buses ({', '.join(named)}) play on SocketCAN only"
        )
    workdir = Path(work) if work else Path(tempfile.mkdtemp(prefix="parkagent-harness-"))
    workdir.mkdir(parents=True, exist_ok=True)
    trip = original
    if first_s is not None:
        trip = find_trip(slice_trip(trip.radar.parent, workdir / "first", first_s))
    if rate != 1.0:
        trip = stretch_trip(trip, rate, workdir / "trip")
    pty = PtyGps(workdir / "gps")
    state = workdir / "state"
    stats_path = workdir / "stats.json"
    # The trip ends with SIGTERM, as the offline replay's input ends: the GPS-loss rule
    # (which closes a segment 3 s after the last fix) is not to race the harness's wait for
    # the last frames; a GPS outage inside a trip still cuts the segment (segmenter).
    channel_args = [f"{n}={i}" for n, i in buses.items()] if named else [channel]
    daemon = DaemonProcess(
        daemon_argv(channel_args, pty.link, state, trip.vehicle, trip.map, stats_path,
                    interface, extra=["--gps-loss", "60"]),
        echo=echo,
    )  # fmt: skip
    observer = player = gps_player = canplayer = None
    try:
        log(f"starting the daemon: {' '.join(daemon.argv[1:])}")
        daemon.start()
        # The offline replay runs while the daemon loads (minutes in the test VM).
        t_off = time.monotonic()
        offline = offline_replay(trip)
        log(
            f"offline replay: {len(offline['messages'])} messages in "
            f"{time.monotonic() - t_off:.1f} s"
        )
        frames = radar_frames(trip.radar)
        import numpy as np

        from agent.car.pipeline import FrontEnd
        from agent.model.vehicle import load_vehicle

        setup = FrontEnd(load_vehicle(trip.vehicle)).radars
        expected = 0
        names = frames.channel_names()
        for bus in setup.buses:
            on_bus = np.ones(len(frames), bool) if bus.channel is None else names == bus.channel
            wanted = np.isin(frames.can_id, np.asarray(bus.can_ids(), np.uint32))
            expected += int((on_bus & wanted).sum())
        schedule = gps_schedule(trip.gps, float(frames.t[0]))
        left = timeout_s - (time.monotonic() - t_begin)
        if not daemon.wait_ready(left):
            raise RuntimeError(
                f"the daemon did not become ready (exit {daemon.proc.poll()}):\n{daemon.tail()}"
            )
        log(f"daemon ready after {time.monotonic() - t_begin:.1f} s; playing at rate {rate}")
        t_play = time.monotonic()
        if socketcan:
            # The bus of the log's first frame: its first frame on the wire is t0.
            first = str(frames.channel_names()[0]) if named else None
            observer = FrameObserver(buses.get(first, channel), fd=radars.needs_fd)
            observer.start()
            gps_player = GpsPlayer(pty, schedule, observer.wait_t0)
            gps_player.start()
            if named:
                maps = [f"{i}={n}" for n, i in buses.items()]
            else:
                maps = [f"{channel}={name}" for name in candump_interfaces(trip.radar)]
            canplayer = subprocess.Popen(
                [canplayer_path, "-I", str(trip.radar), *maps],
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            play_limit = (frames.t[-1] - frames.t[0]) + 120.0
            try:
                out, _ = canplayer.communicate(timeout=play_limit)
            except subprocess.TimeoutExpired:
                canplayer.kill()
                out, _ = canplayer.communicate()
            if canplayer.returncode != 0:
                log(f"canplayer exit {canplayer.returncode}: {out.strip()[-500:]}")
        else:
            player = PythonCanPlayer(frames, interface, channel)
            gps_player = GpsPlayer(pty, schedule, player.wait_t0)
            gps_player.start()
            player.start()
            player.join()
        gps_player.join(timeout=max(5.0, schedule[-1][0] + 30.0 if schedule else 5.0))
        play_s = time.monotonic() - t_play
        log(f"played in {play_s:.1f} s; waiting for the daemon to take it all in")
        wait_taken_in(daemon, expected, timeout_s=120.0)
        before_stop = daemon.stats() or {}
        t_stop = time.monotonic()
        rc = daemon.terminate(timeout_s=max(60.0, timeout_s - (time.monotonic() - t_begin)))
        log(f"daemon exit {rc} {time.monotonic() - t_stop:.1f} s after SIGTERM")
        final = daemon.stats() or before_stop
        from agent.car.sinks.spool import read_spool
        from agent.model.errors import SkipCounter

        spool_skips = SkipCounter()
        live = read_spool(state / "spool", spool_skips) if (state / "spool").is_dir() else []
        start_t0 = player.t0 if player is not None else None
        timing = play_timing(observer, frames, gps_player, offline, final, start_t0)
        report = trip_report(
            original, trip, rate, offline, live, final, rc, expected, len(frames), timing,
            gps_player, daemon,
        )  # fmt: skip
        return report
    finally:
        for t in (gps_player, player):
            if t is not None:
                t.stop()
        if canplayer is not None and canplayer.poll() is None:
            canplayer.kill()
        if observer is not None:
            observer.stop()
        daemon.kill()
        pty.close()
        if not keep and not work:
            shutil.rmtree(workdir, ignore_errors=True)
        elif keep:
            log(f"kept {workdir}")
