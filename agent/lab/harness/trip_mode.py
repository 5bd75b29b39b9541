"""The harness's trip mode: a trip through the live daemon, checked against the replay.

Brings the vcans up where it may, starts the daemon (``parkagent run --channel vcan0
--gps-device <pty> ...``) and, once it says "ready", plays ``radar.log`` with ``canplayer
-I radar.log vcan0=can0`` (or a python-can player on another interface) and ``gps.nmea``
through a pseudo-terminal at the recorded pace: each line (host prefix stripped: the
daemon stamps it again) is written at its recorded host time relative to the first radar
frame, as observed on the bus by the harness's own socket. It waits until the daemon's
stats show every frame and NMEA line handled, sends SIGTERM, reads the spool and compares
its messages with the replay of the trip as played (compare.py says why that one).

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

from agent.car.pipeline import FrontEnd
from agent.car.radar.profile import load_radars
from agent.car.sinks.spool import read_spool
from agent.car.trip import find_trip
from agent.lab.harness.compare import Report, offline_replay, play_timing, trip_report
from agent.lab.harness.daemon import DaemonProcess, daemon_argv, wait_taken_in
from agent.lab.harness.files import (
    candump_interfaces,
    gps_schedule,
    radar_frames,
    slice_trip,
    stretch_trip,
    write_as_played,
)
from agent.lab.harness.gps import GpsPlayer, PtyGps
from agent.lab.harness.players import FrameObserver, PythonCanPlayer
from agent.lab.harness.vcan import bring_up_vcan, bus_interfaces, find_canplayer
from agent.model.errors import InputError, SkipCounter
from agent.model.vehicle import load_vehicle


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
    log = log or (lambda s: print(f"harness: {s}", file=sys.stderr, flush=True))
    t_begin = time.monotonic()
    original = find_trip(trip_dir)
    if original.radar.suffix != ".log":
        raise InputError(original.radar, "the harness plays candump -L logs (radar.log)")
    socketcan = interface == "socketcan"
    vehicle = load_vehicle(original.vehicle)
    radars = load_radars(vehicle.radar, vehicle.sensors)
    named = [b.channel for b in radars.buses if b.channel is not None]
    # The vehicle's buses, each on a vcan of its own (vcan0, vcan1...), or the one bus.
    buses = bus_interfaces(channel, named) if named else {None: channel}
    canplayer_path = None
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
    # The trip ends with SIGTERM, as the replay's input ends: the GPS-loss rule (which
    # closes a segment 3 s after the last fix) is not to race the harness's wait for the
    # last frames; a GPS outage inside a trip still cuts the segment (segmenter).
    channel_args = [f"{n}={i}" for n, i in buses.items()] if named else [channel]
    daemon = DaemonProcess(
        daemon_argv(channel_args, pty.link, state, trip.vehicle, trip.map, stats_path,
                    interface, extra=["--gps-loss", "60"]),
        echo=echo,
    )  # fmt: skip
    observers: dict[str, FrameObserver] = {}
    player = gps_player = canplayer = None
    try:
        log(f"starting the daemon: {' '.join(daemon.argv[1:])}")
        daemon.start()
        frames = radar_frames(trip.radar)
        expected = _expected_frames(frames, trip.vehicle)
        schedule = gps_schedule(trip.gps, float(frames.t[0]))
        left = timeout_s - (time.monotonic() - t_begin)
        if not daemon.wait_ready(left):
            raise RuntimeError(
                f"the daemon did not become ready (exit {daemon.proc.poll()}):\n{daemon.tail()}"
            )
        log(f"daemon ready after {time.monotonic() - t_begin:.1f} s; playing at rate {rate}")
        t_play = time.monotonic()
        # The bus of the log's first frame: its first frame on the wire is t0.
        t0_iface = buses.get(str(frames.channel_names()[0]) if named else None, channel)
        if socketcan:
            # One observer per bus, started before canplayer: each sees every frame sent
            # there, in order.
            for iface in buses.values():
                observers[iface] = FrameObserver(iface, fd=radars.needs_fd)
                observers[iface].start()
            gps_player = GpsPlayer(pty, schedule, observers[t0_iface].wait_t0)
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
        log(f"played in {time.monotonic() - t_play:.1f} s; waiting for the daemon to take it in")
        wait_taken_in(daemon, expected, timeout_s=120.0, gps_lines=gps_player.written)
        before_stop = daemon.stats() or {}
        t_stop = time.monotonic()
        rc = daemon.terminate(timeout_s=max(60.0, timeout_s - (time.monotonic() - t_begin)))
        log(f"daemon exit {rc} {time.monotonic() - t_stop:.1f} s after SIGTERM")
        final = daemon.stats() or before_stop

        live = read_spool(state / "spool", SkipCounter()) if (state / "spool").is_dir() else []
        if player is not None:
            t0_live, times, estimated = player.t0, player.sent_at, []
        else:
            # (None: canplayer sent nothing; the report then says what is missing)
            t0_live = observers[t0_iface].t0 or time.time()
            times, estimated = _observed_times(frames, t0_live, buses, observers, log)
        played = write_as_played(trip, frames, times, gps_player.played, workdir / "played")
        t_off = time.monotonic()
        offline = offline_replay(played)
        log(f"replay as played: {len(offline['messages'])} messages in "
            f"{time.monotonic() - t_off:.1f} s")  # fmt: skip
        timing = play_timing(frames, times, t0_live, estimated, gps_player, offline, final)
        if observers:
            timing["radar_frames_seen"] = sum(len(o.stamps) for o in observers.values())
            timing["observer_drops"] = sum(o.dropped for o in observers.values())
        return trip_report(
            original, played, rate, offline, live, final, rc, expected, len(frames), timing,
            gps_player,
        )  # fmt: skip
    finally:
        for t in (gps_player, player):
            if t is not None:
                t.stop()
        if canplayer is not None and canplayer.poll() is None:
            canplayer.kill()
        for o in observers.values():
            o.stop()
        daemon.kill()
        pty.close()
        if not keep and not work:
            shutil.rmtree(workdir, ignore_errors=True)
        elif keep:
            log(f"kept {workdir}")


def _expected_frames(frames, vehicle_file: Path) -> int:
    """The frames of the log the daemon's readers take: its radar profile's ids, per bus."""
    import numpy as np

    setup = FrontEnd(load_vehicle(vehicle_file)).radars
    expected = 0
    names = frames.channel_names()
    for bus in setup.buses:
        on_bus = np.ones(len(frames), bool) if bus.channel is None else names == bus.channel
        wanted = np.isin(frames.can_id, np.asarray(bus.can_ids(), np.uint32))
        expected += int((on_bus & wanted).sum())
    return expected


def _observed_times(frames, t0_live: float, buses: dict, observers: dict, log):
    """The kernel receive time of every frame canplayer sent, from the observers: the k-th
    frame seen on a bus is the k-th frame of the log on it (canplayer sends in file order,
    the kernel delivers in order). Where a bus's count does not match (a frame dropped on
    the way, a line canplayer and the reader read differently) its frames keep the recorded
    pace, and the lateness measured there is returned to be allowed for."""
    import numpy as np

    times = t0_live + (frames.t - frames.t[0])
    estimated: list[float] = []
    names = frames.channel_names()
    for name, iface in buses.items():
        idx = np.flatnonzero(names == name) if name is not None else np.arange(len(frames))
        stamps = np.asarray(observers[iface].stamps, float)
        if len(stamps) == len(idx) and observers[iface].dropped == 0:
            times[idx] = stamps
            continue
        log(f"{iface}: {len(stamps)} frames seen of {len(idx)} played: replayed at the pace")
        n = min(len(stamps), len(idx))
        estimated += (stamps[:n] - times[idx[:n]]).tolist()
    return times, estimated
