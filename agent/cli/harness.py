"""`parkagent harness`: the bench harness that pipes a trip's log files through vcan0.

    parkagent harness TRIP_DIR [--rate R]        # the daemon against the offline replay
    parkagent harness --load [--seconds S]       # a saturated bus: frames sent/received/dropped

Trip mode. Brings vcan0 up where it may (``ip link add dev vcan0 type vcan``), starts the
daemon (``parkagent run --channel vcan0 --gps-device <pty> ...``), computes the offline
replay of the same trip while the daemon loads, and once the daemon says "ready", plays
``radar.log`` with ``canplayer -I radar.log vcan0=can0`` and ``gps.nmea`` through a
pseudo-terminal at the recorded pace: each line (host prefix stripped: the daemon stamps
it again) is written at its recorded host time relative to the first radar frame, as
observed on vcan0 by the harness's own socket. Then SIGTERM, the spool is read and the
stalls compared with the offline replay.

Several buses. Where the trip's vehicle file names its sensors' channels (Toyota's or the
Mando radars' buses, docs/vehicles/), each bus gets a vcan of its own (``--channel`` and
the next numbers: vcan0, vcan1, ...), canplayer maps each logged interface onto its vcan
and the daemon is started with ``--channel can0=vcan0 ...``; for a CAN FD profile the
vcans are brought up with MTU 72.

Timing, and what jitter may change. Poses come from the UTC times inside the sentences,
so they are identical live and offline, and so are the segment cuts (a heading cut is a
pose event). What differs is where each radar cycle lands on the GPS clock: live, a cycle
is stamped when the kernel receives its status frame and mapped to GPS time through the
clock offset the daemon learns from the pty's receive times; canplayer's and the GPS
writer's scheduling delays shift that by some milliseconds (delta, measured below from
the harness's own socket and the daemon's clock offset). A shift of delta moves every
point by speed * delta along the path and moves the points within delta of a cut into
the neighbouring segment. So a stall may differ only if its judgement changes when the
offline replay itself is run with the radar clock shifted by +-D, D the measured bound of
delta (at least 20 ms). If live and offline agree exactly nothing more is run; otherwise
the harness runs those two shifted replays, and the N stalls that change there are the
ones allowed to differ (N is printed; every other difference fails).

Rate. ``--rate 1`` (the default) plays at the recorded pace, which is what a car
produces. ``--rate R`` plays a time-stretched copy (R < 1 slower): radar times and NMEA
host prefixes are stretched around the first radar frame, and the UTC times inside the
sentences alike (checksums redone), so the clock relation is kept; the speed fields and
the radar's relative velocities are left as they were (they agree with each other, so
stationary objects stay stationary), which makes the positions along the path the same
but the segmenter's time rules (GPS gap, maximum duration) see a slower car. The offline
replay is run on the same stretched copy, so the comparison is still like for like.

Load mode. Saturates the bus with object-list cycles of six sensors (Status + General +
Quality + Extended frames, encoded through the DBC, so the decoder really works; most
objects are clutter with a low ProbOfExist that the detector drops before clustering) at
``--fps`` frames/s from a raw AF_CAN socket, with a synthetic 10 Hz NMEA drive (back and
forth, U-turns cut segments) through a pty, for ``--seconds``; prints frames sent,
received and dropped, the daemon's CPU share (from /proc/<pid>/stat) and its memory.

Exit status: 0 pass, 1 fail, 2 bad input, 3 the environment cannot run it (no CAN in the
kernel, no canplayer).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import fcntl
import json
import math
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from agent.model.errors import InputError

VM_HINT = (
    "this kernel has no CAN (vcan): run the harness inside the test VM, e.g. "
    "tests/vcan/run_vm_tests.sh --exec '.venv/bin/python -m agent harness replay_logs/pilot'"
)
MIN_DELTA_S = 0.02
EXIT_PASS, EXIT_FAIL, EXIT_INPUT, EXIT_ENV = 0, 1, 2, 3


class HarnessEnvError(Exception):
    """The machine cannot run the harness (no CAN in the kernel, no can-utils)."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "harness",
        help="bench harness: a trip through vcan0 and the live daemon, checked against replay",
        description=(
            "Trip mode: brings vcan0 up, starts `parkagent run`, plays the trip's radar.log "
            "with canplayer and its gps.nmea through a pty at the recorded pace, then "
            "compares the daemon's spooled messages with `parkagent replay` of the same trip "
            "(per stall: reported or not, last and majority state) and prints a pass/fail "
            "table. --load: saturates the bus and prints frames sent/received/dropped and the "
            "daemon's CPU share. Exit 0 pass, 1 fail, 2 bad input, 3 no CAN here."
        ),
    )
    p.add_argument("trip", nargs="?", metavar="TRIP_DIR", help="the trip directory to play")
    p.add_argument(
        "--rate", type=float, default=1.0, help="playback speed (1 = recorded pace; 0.5 = half)"
    )
    p.add_argument("--first", type=float, metavar="S", help="play only the trip's first S seconds")
    p.add_argument(
        "--channel",
        metavar="IFACE",
        help="the CAN channel (default vcan0; with --interface udp_multicast a private group "
        "of the interface-local scope ff11:: and a random port)",
    )
    p.add_argument(
        "--interface",
        default="socketcan",
        metavar="NAME",
        help="python-can interface; not socketcan: a python sender instead of canplayer "
        "(udp_multicast runs where the kernel has no CAN)",
    )
    p.add_argument("--work", metavar="DIR", help="working directory (default: a temporary one)")
    p.add_argument("--keep", action="store_true", help="keep the working directory")
    p.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    p.add_argument("--timeout", type=float, default=900.0, metavar="S", help="overall limit")
    p.add_argument("--quiet", action="store_true", help="do not echo the daemon's log")
    p.add_argument(
        "--load", action="store_true", help="the load benchmark instead of a trip (SocketCAN only)"
    )
    p.add_argument("--seconds", type=float, default=60.0, help="load: how long to send")
    p.add_argument("--fps", type=float, default=8000.0, help="load: frames per second")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.load and not args.trip:
        raise InputError(None, "give a TRIP_DIR, or --load for the load benchmark")
    if not args.rate > 0:
        raise InputError(None, f"--rate must be positive, not {args.rate}")
    if args.load and args.interface != "socketcan":
        # The load run sends raw CAN frames and reads the socket's own drop counter: both
        # are SocketCAN's.
        raise InputError(
            None, "--load runs on SocketCAN only (vcan0), not --interface " + args.interface
        )
    if args.channel is None:
        args.channel = "vcan0"
        if args.interface == "udp_multicast":
            # A group and port of our own, told to the daemon through python-can's CAN_CONFIG:
            # "vcan0" is no multicast address, and a shared group would hear other runs.
            args.channel, os.environ["CAN_CONFIG"] = private_udp_multicast()
    try:
        if args.load:
            report = run_load(
                channel=args.channel,
                seconds=args.seconds,
                fps=args.fps,
                work=args.work,
                keep=args.keep,
                echo=not args.quiet,
                timeout_s=args.timeout,
            )
        else:
            report = run_trip(
                args.trip,
                rate=args.rate,
                first_s=args.first,
                channel=args.channel,
                interface=args.interface,
                work=args.work,
                keep=args.keep,
                echo=not args.quiet,
                timeout_s=args.timeout,
            )
    except HarnessEnvError as e:
        print(f"parkagent harness: {e}", file=sys.stderr)
        return EXIT_ENV
    print(report.text, flush=True)
    if args.json:
        from agent.model.atomic import write_atomic

        data = json.dumps(report.data, indent=1, default=str) + "\n"
        write_atomic(Path(args.json), data.encode(), fsync=False)
    return EXIT_PASS if report.passed else EXIT_FAIL


# ================================================================ environment: vcan


def _radar_of(vehicle_file: Path, load_vehicle):
    v = load_vehicle(vehicle_file)
    return v.radar, v.sensors


def copy_vehicle_file(src: Path, out_dir: Path) -> None:
    from agent.lab.sim.writer import copy_vehicle_file as copy

    copy(src, out_dir)


def _sysfs(iface: str, name: str) -> str | None:
    try:
        return (Path("/sys/class/net") / iface / name).read_text().strip()
    except OSError:
        return None


def bring_up_vcan(channel: str, fd: bool = False) -> str:
    """Makes ``channel`` a live CAN interface (creating a vcan of that name if missing),
    with ``fd`` one that carries CAN FD frames (MTU 72; a vcan's MTU is set while down);
    returns what was done. HarnessEnvError with a clear reason where it cannot be had."""
    if not hasattr(socket, "AF_CAN"):
        raise HarnessEnvError(f"this Python has no socket.AF_CAN; {VM_HINT}")
    done = "found"
    if _sysfs(channel, "type") is None:
        if shutil.which("modprobe"):
            subprocess.run(["modprobe", "vcan"], capture_output=True, check=False)
            subprocess.run(["modprobe", "can-raw"], capture_output=True, check=False)
        if not shutil.which("ip"):
            raise HarnessEnvError("no `ip` command (iproute2) to create the vcan interface")
        r = subprocess.run(
            ["ip", "link", "add", "dev", channel, "type", "vcan"],
            capture_output=True,
            text=True,
            check=False,
        )
        if r.returncode != 0:
            why = r.stderr.strip()
            if "Unknown device type" in why or "not supported" in why.lower():
                raise HarnessEnvError(VM_HINT)
            raise HarnessEnvError(f"`ip link add dev {channel} type vcan` failed: {why}")
        done = "created"
    elif _sysfs(channel, "type") != "280":
        raise HarnessEnvError(f"{channel} exists but is not a CAN interface")
    from agent.car.interfaces.socketcan import CANFD_MTU

    if fd and _sysfs(channel, "mtu") != str(CANFD_MTU):
        for cmd in (["down"], ["mtu", str(CANFD_MTU)]):
            r = subprocess.run(
                ["ip", "link", "set", channel, *cmd], capture_output=True, text=True, check=False
            )
            if r.returncode != 0:
                raise HarnessEnvError(
                    f"`ip link set {channel} {' '.join(cmd)}` failed: {r.stderr.strip()}"
                )
        done += ", CAN FD (mtu 72)"
    flags = _sysfs(channel, "flags")
    if flags is None or not int(flags, 16) & 1:
        r = subprocess.run(
            ["ip", "link", "set", "up", channel], capture_output=True, text=True, check=False
        )
        if r.returncode != 0:
            raise HarnessEnvError(f"`ip link set up {channel}` failed: {r.stderr.strip()}")
        done += ", set up"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((channel,))
    except OSError as e:
        if e.errno == 97:  # EAFNOSUPPORT
            raise HarnessEnvError(VM_HINT) from None
        raise HarnessEnvError(f"cannot bind a CAN socket to {channel}: {e}") from None
    return done


def private_udp_multicast() -> tuple[str, str]:
    """A python-can udp_multicast bus of one's own, for hosts without CAN: a random group in
    the interface-local scope ff11:: (never leaves the machine) and a random port, returned
    as (channel, CAN_CONFIG json) - the port must differ too, since a socket bound to a
    port hears every group joined on it. Put the json in the environment as CAN_CONFIG
    (python-can reads it) for this process and the daemon."""
    import random

    r = random.SystemRandom()
    channel = f"ff11::7079:{r.randrange(1, 0xFFFF):x}:{r.randrange(1, 0xFFFF):x}"
    return channel, json.dumps({"port": r.randrange(20000, 60000)})


# ================================================================ the GPS pty


class PtyGps:
    """A pseudo-terminal standing in for a USB GPS receiver: the daemon opens ``link``
    (a symlink to the slave, as udev's /dev/serial/by-id/... is); ``unplug()`` closes it
    (the daemon's read fails) and removes the link, ``replug()`` makes a new pty behind
    the same link."""

    def __init__(self, link: str | Path):
        self.link = Path(link)
        self.master: int | None = None
        self.slave: int | None = None
        self.blocked_writes = 0
        self.replug()

    def replug(self) -> None:
        self.unplug()
        master, slave = os.openpty()
        # Raw from the start: before the daemon opens (and configures) the port, the line
        # discipline must not echo or turn \r into \n.
        tty.setraw(slave)
        fl = fcntl.fcntl(master, fcntl.F_GETFL)
        fcntl.fcntl(master, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        tmp = self.link.with_name(self.link.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.link)
        self.master, self.slave = master, slave

    def unplug(self) -> None:
        for fd in (self.master, self.slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self.slave = None
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def write_line(self, text: str) -> bool:
        """Writes one sentence with CR LF; False if unplugged or the reader is stuck."""
        if self.master is None:
            return False
        data = (text + "\r\n").encode("ascii", "replace")
        deadline = time.monotonic() + 1.0
        while data:
            try:
                n = os.write(self.master, data)
            except BlockingIOError:
                if time.monotonic() > deadline:
                    self.blocked_writes += 1
                    return False
                time.sleep(0.005)
                continue
            except OSError:
                return False
            data = data[n:]
        return True

    def close(self) -> None:
        self.unplug()


# ================================================================ the daemon process


class DaemonProcess:
    """``parkagent run`` as a child process, its stderr collected line by line."""

    def __init__(self, argv: list[str], echo: bool = True, env: dict | None = None):
        self.argv = argv
        self.echo = echo
        if env is None:
            env = dict(os.environ)
            # The harness's own systemd context (if any) is not the daemon's.
            for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                env.pop(k, None)
        env = dict(env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.env = env
        self.lines: list[str] = []
        self.ready = threading.Event()
        self.proc: subprocess.Popen | None = None
        self._cond = threading.Condition()
        self._reader: threading.Thread | None = None
        self.stats_path: Path | None = None
        if "--stats-json" in argv:
            self.stats_path = Path(argv[argv.index("--stats-json") + 1])

    def start(self) -> DaemonProcess:
        self.proc = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            env=self.env,
        )
        self._reader = threading.Thread(target=self._read, name="daemon-stderr", daemon=True)
        self._reader.start()
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for line in self.proc.stderr:
            line = line.rstrip("\n")
            with self._cond:
                self.lines.append(line)
                if line.strip() == "parkagent: ready":
                    self.ready.set()
                self._cond.notify_all()
            if self.echo:
                print(f"  daemon| {line}", file=sys.stderr, flush=True)
        with self._cond:
            self._cond.notify_all()

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def wait_ready(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.ready.wait(0.2):
                return True
            if not self.alive():
                return self.ready.is_set()
        return False

    def wait_for_line(self, needle: str, timeout_s: float, after: int = 0) -> str | None:
        """The first stderr line (from index ``after``) containing ``needle``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines[after:]:
                    if needle in line:
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or (not self.alive() and not self._reader.is_alive()):
                    return None
                self._cond.wait(min(left, 0.2))

    def stats(self) -> dict | None:
        if self.stats_path is None:
            return None
        try:
            return json.loads(self.stats_path.read_text())
        except (OSError, ValueError):
            return None

    def signal(self, sig: int) -> None:
        if self.alive():
            self.proc.send_signal(sig)

    def terminate(self, timeout_s: float) -> int | None:
        """SIGTERM, then waits; None if it did not exit in time (then it is killed)."""
        if self.proc is None:
            return None
        self.signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            return None
        if self._reader is not None:
            self._reader.join(timeout=5)
        return rc

    def kill(self) -> None:
        if self.alive():
            self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=10)

    def tail(self, n: int = 15) -> str:
        return "\n".join(self.lines[-n:])


def daemon_argv(
    channel: str | list[str],
    gps_link: Path | None,
    state_dir: Path,
    vehicle: Path,
    stall_map: Path | None,
    stats: Path,
    interface: str = "socketcan",
    extra: list[str] | None = None,
) -> list[str]:
    argv = [sys.executable, "-m", "agent", "run", "--interface", interface]
    for ch in [channel] if isinstance(channel, str) else channel:
        argv += ["--channel", ch]
    argv += ["--state-dir", str(state_dir), "--vehicle", str(vehicle)]
    if stall_map is not None:
        argv += ["--map", str(stall_map)]
    if gps_link is not None:
        argv += ["--gps-device", str(gps_link), "--baud", "115200"]
    else:
        argv += ["--no-gps"]
    argv += ["--stats-json", str(stats), "--status-interval", "1"]
    return argv + list(extra or [])


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a process, from /proc/<pid>/stat."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_kb(pid: int) -> int | None:
    with contextlib.suppress(OSError, ValueError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return None


# ================================================================ trip files and stretching

_PREFIX = re.compile(r"^\((\d+(?:\.\d+)?)\)\s*(.*)$")
_SENTENCE = re.compile(r"\$([A-Z]{2})([A-Z]{3}),([^*$]*)\*([0-9A-Fa-f]{2})")
_TIME_FIELD = {"RMC": 0, "GGA": 0, "GNS": 0, "GST": 0, "ZDA": 0, "GLL": 4, "GBS": 0}


def _checksum(body: str) -> str:
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"{c:02X}"


def split_prefix(line: str) -> tuple[float | None, str]:
    m = _PREFIX.match(line)
    if not m:
        return None, line
    return float(m.group(1)), m.group(2)


def _tod(text: str) -> float | None:
    if len(text) < 6 or not text[:6].isdigit():
        return None
    try:
        frac = float(text[6:]) if len(text) > 6 else 0.0
    except ValueError:
        return None
    return int(text[0:2]) * 3600 + int(text[2:4]) * 60 + int(text[4:6]) + frac


def _fmt_tod(seconds: float, decimals: int) -> str:
    seconds = round(seconds % 86400.0, decimals)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    sec = f"{s:0{3 + decimals}.{decimals}f}" if decimals else f"{int(round(s)):02d}"
    return f"{int(h):02d}{int(m):02d}{sec}"


class NmeaStretcher:
    """Rewrites the UTC time (and RMC/ZDA date) of every sentence with a good checksum so
    that UTC runs at ``1/rate`` around the anchor; damaged sentences stay as they were."""

    def __init__(self, rate: float, anchor_utc: float):
        self.rate = rate
        self.anchor = anchor_utc
        self.day: float | None = None  # epoch seconds of the current UTC midnight

    def utc_of(self, kind: str, fields: list[str]) -> float | None:
        idx = _TIME_FIELD.get(kind)
        if idx is None or idx >= len(fields):
            return None
        tod = _tod(fields[idx])
        if tod is None:
            return None
        if kind == "RMC" and len(fields) > 8 and len(fields[8]) == 6 and fields[8].isdigit():
            d = fields[8]
            day = dt.datetime(2000 + int(d[4:6]), int(d[2:4]), int(d[0:2]), tzinfo=dt.UTC)
            self.day = day.timestamp()
        if self.day is None:
            return None
        return self.day + tod

    def sentence(self, m: re.Match) -> str:
        talker, kind, rest, cs = m.groups()
        body = f"{talker}{kind},{rest}"
        if _checksum(body) != cs.upper():
            return m.group(0)
        fields = rest.split(",")
        utc = self.utc_of(kind, fields)
        if utc is None:
            return m.group(0)
        new = self.anchor + (utc - self.anchor) / self.rate
        idx = _TIME_FIELD[kind]
        old = fields[idx]
        decimals = len(old) - 7 if len(old) > 7 else 0
        fields[idx] = _fmt_tod(new, max(decimals, 2 if self.rate != 1 else decimals))
        when = dt.datetime.fromtimestamp(new, dt.UTC)
        if kind == "RMC" and len(fields) > 8 and fields[8]:
            fields[8] = when.strftime("%d%m%y")
        if kind == "ZDA" and len(fields) > 3:
            fields[1], fields[2], fields[3] = (
                when.strftime("%d"),
                when.strftime("%m"),
                str(when.year),
            )
        body = f"{talker}{kind}," + ",".join(fields)
        return f"${body}*{_checksum(body)}"

    def line(self, text: str) -> str:
        return _SENTENCE.sub(self.sentence, text)


def first_utc(gps_path: Path) -> float | None:
    s = NmeaStretcher(1.0, 0.0)
    for raw in gps_path.read_text(errors="replace").splitlines():
        _, text = split_prefix(raw)
        for m in _SENTENCE.finditer(text):
            talker, kind, rest, cs = m.groups()
            if _checksum(f"{talker}{kind},{rest}") != cs.upper():
                continue
            utc = s.utc_of(kind, rest.split(","))
            if utc is not None:
                return utc
    return None


def median_host_minus_utc(gps_path: Path) -> float:
    s = NmeaStretcher(1.0, 0.0)
    diffs = []
    for raw in gps_path.read_text(errors="replace").splitlines():
        th, text = split_prefix(raw)
        if th is None:
            continue
        for m in _SENTENCE.finditer(text):
            talker, kind, rest, cs = m.groups()
            if kind != "RMC" or _checksum(f"{talker}{kind},{rest}") != cs.upper():
                continue
            utc = s.utc_of(kind, rest.split(","))
            if utc is not None:
                diffs.append(th - utc)
    diffs.sort()
    return diffs[len(diffs) // 2] if diffs else 0.0


def stretch_trip(trip, rate: float, out_dir: Path):
    """A copy of the trip played at ``rate`` (see the module docstring); returns its
    TripFiles. The radar log must be candump -L (what canplayer plays)."""
    from agent.car.trip import find_trip

    out_dir.mkdir(parents=True, exist_ok=True)
    anchor_host = None
    radar_out = out_dir / "radar.log"
    with open(trip.radar, errors="replace") as src, open(radar_out, "w") as dst:
        for raw in src:
            th, rest = split_prefix(raw.rstrip("\n"))
            if th is None:
                dst.write(raw)
                continue
            if anchor_host is None:
                anchor_host = th
            dst.write(f"({anchor_host + (th - anchor_host) / rate:.6f}) {rest}\n")
    if anchor_host is None:
        raise InputError(trip.radar, "no candump -L lines with a timestamp to play")
    # The UTC anchor sits where the host anchor sits on the GPS clock, so that host - UTC
    # (clock offset + receiver latency) keeps its value.
    anchor_utc = anchor_host - median_host_minus_utc(trip.gps)
    stretcher = NmeaStretcher(rate, anchor_utc)
    with open(out_dir / "gps.nmea", "w") as dst:
        for raw in trip.gps.read_text(errors="replace").splitlines():
            th, text = split_prefix(raw)
            text = stretcher.line(text)
            if th is not None:
                dst.write(f"({anchor_host + (th - anchor_host) / rate:.6f}) {text}\n")
            else:
                dst.write(text + "\n")
    copy_vehicle_file(trip.vehicle, out_dir)
    if trip.map is not None:
        shutil.copyfile(trip.map, out_dir / "map.geojson")
    return find_trip(out_dir)


def slice_trip(src: str | Path, dst: str | Path, seconds: float) -> Path:
    """The first ``seconds`` of a trip (from its first radar frame) as a trip directory
    (radar.log and gps.nmea cut, vehicle and map copied)."""
    from agent.car.trip import find_trip

    files = find_trip(src)
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    t0 = None
    with open(files.radar, errors="replace") as f, open(dst / "radar.log", "w") as out:
        for raw in f:
            th, _ = split_prefix(raw)
            if th is None:
                continue
            t0 = th if t0 is None else t0
            if th >= t0 + seconds:
                break
            out.write(raw)
    if t0 is None:
        raise InputError(files.radar, "no candump -L lines with a timestamp")
    with open(dst / "gps.nmea", "w") as out:
        for raw in files.gps.read_text(errors="replace").splitlines():
            th, _ = split_prefix(raw)
            if th is None or th < t0 + seconds:
                out.write(raw + "\n")
    copy_vehicle_file(files.vehicle, dst)
    if files.map is not None:
        shutil.copyfile(files.map, dst / "map.geojson")
    return dst


def shift_gps(trip, shift_s: float, out_path: Path):
    """The trip with its NMEA host prefixes shifted by ``shift_s`` (the radar clock shifted
    by -shift_s against the GPS): the sensitivity runs. Returns TripFiles."""
    from agent.car.trip import find_trip

    with open(out_path, "w") as dst:
        for raw in trip.gps.read_text(errors="replace").splitlines():
            th, text = split_prefix(raw)
            dst.write(f"({th + shift_s:.6f}) {text}\n" if th is not None else raw + "\n")
    return find_trip(trip.radar.parent, radar=trip.radar, gps=out_path, vehicle=trip.vehicle,
                     stall_map=trip.map)  # fmt: skip


def gps_schedule(gps_path: Path, t0_radar: float) -> list[tuple[float, str]]:
    """(seconds after the first radar frame, sentence) for every line of the NMEA log."""
    out = []
    for raw in gps_path.read_text(errors="replace").splitlines():
        th, text = split_prefix(raw)
        if not text.strip():
            continue
        if th is None:
            raise InputError(
                gps_path,
                "the harness needs the host-time prefix on every line to know when it was "
                "received: (1700000000.123456) $GPRMC,...",
            )
        out.append((th - t0_radar, text))
    out.sort(key=lambda x: x[0])
    return out


def radar_frames(radar_path: Path):
    """The log's frames as one FrameBatch (all of them, in file order)."""
    from agent.car.can_frames import FrameBatch
    from agent.car.io.canlog import read_can_log
    from agent.model.errors import SkipCounter

    return FrameBatch.concat(list(read_can_log(radar_path, SkipCounter())))


def bus_interfaces(base: str, names: list[str]) -> dict[str, str]:
    """The vcan interface that carries each named bus: ``base`` for the first (sorted),
    then base's number counted up (vcan0, vcan1, ...)."""
    m = re.fullmatch(r"(.*?)(\d*)", base)
    stem, num = m.group(1), int(m.group(2) or 0)
    return {name: f"{stem}{num + k}" for k, name in enumerate(sorted(names))}


def candump_interfaces(radar_path: Path, limit: int = 5000) -> list[str]:
    names: list[str] = []
    with open(radar_path, errors="replace") as f:
        for i, raw in enumerate(f):
            parts = raw.split()
            if len(parts) >= 3 and parts[1] not in names:
                names.append(parts[1])
            if i >= limit:
                break
    return names or ["can0"]


# ================================================================ players and observer


class FrameObserver(threading.Thread):
    """The harness's own raw socket on the channel (no filter): the kernel receive time of
    every frame canplayer sends. The first one fixes the playback's start (t0); the rest
    give canplayer's timing error against the log."""

    def __init__(self, channel: str, fd: bool = False):
        # (imported here: numpy, which `parkagent --help` does not need)
        from agent.car.interfaces.mmsg import SO_RXQ_OVFL, SO_TIMESTAMPNS
        from agent.car.interfaces.socketcan import CANFD_MTU, SO_RCVBUFFORCE

        super().__init__(name=f"observe-{channel}", daemon=True)
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self.mtu = CANFD_MTU if fd else 16
        if fd:  # CAN FD frames reach only a socket that asks for them
            self.sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
        with contextlib.suppress(OSError):
            self.sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 16 << 20)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        # Error frames are not canplayer's; no error mask (the default is none).
        self.sock.bind((channel,))
        self.sock.settimeout(0.2)
        self.first = threading.Event()
        self.t0: float | None = None
        self.stamps: list[float] = []
        self.dropped = 0
        self._halt = threading.Event()

    def run(self) -> None:
        from agent.car.interfaces.mmsg import SO_RXQ_OVFL, SO_TIMESTAMPNS

        anc = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)
        while not self._halt.is_set():
            try:
                _frame, ancdata, _f, _a = self.sock.recvmsg(self.mtu, anc)
            except TimeoutError:
                continue
            except OSError:
                if self._halt.is_set():
                    break
                time.sleep(0.05)
                continue
            t = None
            for level, kind, value in ancdata:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = struct.unpack("@qq", value[:16])
                    t = sec + nsec * 1e-9
                elif level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL:
                    self.dropped = int.from_bytes(value[:4], "little")
            t = time.time() if t is None else t
            self.stamps.append(t)
            if self.t0 is None:
                self.t0 = t
                self.first.set()

    def wait_t0(self) -> float:
        """The wall-clock time of the first frame (waits for it)."""
        self.first.wait()
        return self.t0

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2)
        self.sock.close()


class PythonCanPlayer(threading.Thread):
    """Plays a FrameBatch at its recorded pace through a python-can bus (for interfaces
    canplayer cannot reach, such as udp_multicast on a host without CAN)."""

    def __init__(self, frames, interface: str, channel: str):
        super().__init__(name="python-can-player", daemon=True)
        self.frames = frames
        self.interface = interface
        self.channel = channel
        self.first = threading.Event()
        self.t0: float | None = None
        self.sent = 0
        self.errors = 0
        self._halt = threading.Event()

    def run(self) -> None:
        import can

        from agent.car.can_frames import split_key

        f = self.frames
        rel = f.t - f.t[0]
        with can.Bus(interface=self.interface, channel=self.channel) as bus:
            t0 = time.time()
            self.t0 = t0
            self.first.set()
            i, n = 0, len(f)
            while i < n and not self._halt.is_set():
                now = time.time() - t0
                if rel[i] > now:
                    time.sleep(min(rel[i] - now, 0.01))
                    continue
                while i < n and rel[i] <= now:
                    k = int(f.dlc[i])
                    ident, ext = split_key(f.can_id[i])  # python-can: id and flag apart
                    msg = can.Message(
                        arbitration_id=ident, is_extended_id=ext, data=bytes(f.data[i, :k])
                    )
                    try:
                        bus.send(msg)
                        self.sent += 1
                    except Exception:  # noqa: BLE001 - counted; the play goes on
                        self.errors += 1
                    i += 1

    def wait_t0(self) -> float:
        """The wall-clock time of the first frame (waits for it)."""
        self.first.wait()
        return self.t0

    def stop(self) -> None:
        self._halt.set()


def _raw_id(can_id) -> int:
    """struct can_frame's can_id of a FrameBatch id (the same but for ids > 0x7FF that
    lack the flag, which only a 29-bit frame can have)."""
    from agent.car.can_frames import CAN_EFF_FLAG, split_key

    ident, ext = split_key(can_id)
    return ident | CAN_EFF_FLAG if ext else ident


class SocketCanPlayer(threading.Thread):
    """Plays a FrameBatch at its recorded pace on a raw AF_CAN socket, riding out the
    faults the tests inject: a send on a down link (ENETDOWN) loses that frame, as on a
    real bus; an interface that is deleted (ENODEV/ENXIO) is re-bound once it is back."""

    def __init__(self, frames, channel: str):
        super().__init__(name="socketcan-player", daemon=True)
        self.frames = frames
        self.channel = channel
        self.first = threading.Event()
        self.t0: float | None = None
        self.sent = 0
        self.lost = 0
        self.rebinds = 0
        self.position = 0
        self._halt = threading.Event()

    def _bind(self) -> socket.socket | None:
        try:
            sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        except OSError:
            return None
        try:
            sock.bind((self.channel,))
        except OSError:
            sock.close()
            return None
        return sock

    def run(self) -> None:
        f = self.frames
        rel = f.t - f.t[0]
        recs = [
            struct.pack("=IB3x8s", _raw_id(f.can_id[i]), int(f.dlc[i]), bytes(f.data[i]))
            for i in range(len(f))
        ]  # fmt: skip
        sock = self._bind()
        t0 = time.monotonic()
        self.t0 = time.time()
        self.first.set()
        i, n = 0, len(recs)
        try:
            while i < n and not self._halt.is_set():
                now = time.monotonic() - t0
                if rel[i] > now:
                    time.sleep(min(rel[i] - now, 0.005))
                    continue
                while i < n and rel[i] <= now:
                    if sock is None:
                        sock = self._bind()
                        if sock is not None:
                            self.rebinds += 1
                    if sock is None:
                        self.lost += 1
                    else:
                        try:
                            sock.send(recs[i])
                            self.sent += 1
                        except OSError as e:
                            self.lost += 1
                            if e.errno in (19, 6):  # ENODEV, ENXIO: the interface is gone
                                sock.close()
                                sock = None
                    i += 1
                    self.position = i
        finally:
            if sock is not None:
                sock.close()

    def wait_t0(self) -> float:
        """The wall-clock time of the first frame (waits for it)."""
        self.first.wait()
        return self.t0

    def stop(self) -> None:
        self._halt.set()


class GpsPlayer(threading.Thread):
    """Writes the schedule's sentences into the pty at t0 + offset (t0 from ``start``,
    a callable returning the playback's start time on the wall clock)."""

    def __init__(self, pty: PtyGps, schedule: list[tuple[float, str]], start: Callable[[], float]):
        super().__init__(name="gps-player", daemon=True)
        self.pty = pty
        self.schedule = schedule
        self.start_time = start
        self.written = 0
        self.failed = 0
        self.lateness: list[float] = []
        self._halt = threading.Event()

    def run(self) -> None:
        t0 = self.start_time()
        for off, text in self.schedule:
            if self._halt.is_set():
                return
            due = t0 + off
            while True:
                left = due - time.time()
                if left <= 0:
                    break
                if self._halt.wait(min(left, 0.05)):
                    return
            self.lateness.append(time.time() - due)
            if self.pty.write_line(text):
                self.written += 1
            else:
                self.failed += 1

    def stop(self) -> None:
        self._halt.set()


# ================================================================ comparison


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


# ================================================================ trip mode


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
    from agent.car.trip import find_trip

    log = log or (lambda s: print(f"harness: {s}", file=sys.stderr, flush=True))
    t_begin = time.monotonic()
    original = find_trip(trip_dir)
    if original.radar.suffix != ".log":
        raise InputError(original.radar, "the harness plays candump -L logs (radar.log)")
    socketcan = interface == "socketcan"
    from agent.car.radar.profile import load_radars
    from agent.model.vehicle import load_vehicle

    radars = load_radars(*_radar_of(original.vehicle, load_vehicle))
    named = [b.channel for b in radars.buses if b.channel is not None]
    # The vehicle's buses, each on a vcan of its own (vcan0, vcan1...), or the one bus.
    buses = bus_interfaces(channel, named) if named else {None: channel}
    if socketcan:
        if shutil.which("canplayer") is None:
            raise HarnessEnvError("no `canplayer` (apt-get install can-utils)")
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
        offline = _offline(trip)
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
                ["canplayer", "-I", str(trip.radar), *maps],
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
        _wait_taken_in(daemon, expected, timeout_s=120.0)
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
        timing = _timing(observer, frames, gps_player, offline, final, start_t0)
        report = _trip_report(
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


def _offline(trip, gps_shift_s: float = 0.0, workdir: Path | None = None) -> dict:
    from agent.car.replay import replay_trip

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


def _wait_taken_in(daemon: DaemonProcess, expected: int, timeout_s: float) -> None:
    """Until the daemon has counted every frame the kernel let through, or its counts have
    stood still for 5 s (a frame lost for good), or the time is up."""
    deadline = time.monotonic() + timeout_s
    last, still_since = None, time.monotonic()
    while time.monotonic() < deadline and daemon.alive():
        s = daemon.stats() or {}
        now = (s.get("frames"), s.get("fixes"))
        if s.get("frames", 0) >= expected and s.get("inbox", 1) == 0:
            time.sleep(1.5)  # the last fixes and one more status write
            return
        if now != last:
            last, still_since = now, time.monotonic()
        elif time.monotonic() - still_since > 5.0:
            return
        time.sleep(0.3)


def _timing(observer, frames, gps_player, offline, final, start_t0=None) -> dict:
    """How far the live radar clock sat from the offline one (delta, see the docstring)."""
    out: dict = {}
    if observer is not None and observer.t0 is not None:
        n = min(len(observer.stamps), len(frames))
        rel_log = frames.t[:n] - frames.t[0]
        err = [observer.stamps[i] - observer.t0 - float(rel_log[i]) for i in range(n)]
        out["radar_frames_seen"] = len(observer.stamps)
        out["observer_drops"] = observer.dropped
        out["radar_lateness_p50_s"] = _pct(err, 0.5)
        out["radar_lateness_p99_s"] = _pct(err, 0.99)
        out["radar_lateness_max_s"] = max(err) if err else math.nan
        t0_live, t0_log = observer.t0, float(frames.t[0])
    else:
        t0_live, t0_log = start_t0, float(frames.t[0])
    if gps_player is not None and gps_player.lateness:
        out["gps_write_lateness_p50_s"] = _pct(gps_player.lateness, 0.5)
        out["gps_write_lateness_max_s"] = max(gps_player.lateness)
    live_offset = final.get("clock_offset_s")
    if live_offset is not None and t0_live is not None and math.isfinite(offline["offset_s"]):
        # Live GPS time of a frame = t_kernel - live_offset; offline = t_log - offline_offset.
        # With t_kernel = t0_live + (t_log - t0_log) + lateness:
        clock = (t0_live - t0_log) - (live_offset - offline["offset_s"])
        out["clock_shift_s"] = clock
        lo = out.get("radar_lateness_p50_s", 0.0)
        hi = out.get("radar_lateness_p99_s", 0.0)
        out["delta_s"] = [clock + lo, clock + hi]
    return out


def _trip_report(
    original, trip, rate, offline, live, final, rc, expected, n_frames, timing, gps_player, daemon
) -> Report:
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
    lines.append(
        f"  gps: {gw} lines written, daemon fixes {final.get('fixes')} (offline "
        f"{offline['fixes']}); points live {final.get('points')} / offline {offline['points']}"
    )
    if timing:
        parts = []
        if "radar_lateness_p50_s" in timing:
            parts.append(
                f"canplayer lateness p50 {timing['radar_lateness_p50_s'] * 1e3:.1f} ms, "
                f"p99 {timing['radar_lateness_p99_s'] * 1e3:.1f} ms"
            )
        if "gps_write_lateness_p50_s" in timing:
            parts.append(
                f"gps write lateness p50 {timing['gps_write_lateness_p50_s'] * 1e3:.1f} ms"
            )
        if "clock_shift_s" in timing:
            parts.append(f"clock shift live-offline {timing['clock_shift_s'] * 1e3:+.1f} ms")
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
                other = stall_views(_offline(trip, shift, workdir)["messages"])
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


# ================================================================ load mode


def _nmea_line(body: str) -> str:
    return f"${body}*{_checksum(body)}"


def _latlon_nmea(lat: float, lon: float) -> str:
    def part(v: float, width: int, pos: str, neg: str) -> str:
        a = abs(v)
        deg = int(a)
        minutes = (a - deg) * 60
        return f"{deg:0{width}d}{minutes:08.5f},{pos if v >= 0 else neg}"

    return f"{part(lat, 2, 'N', 'S')},{part(lon, 3, 'E', 'W')}"


def synthetic_fix_lines(t_utc: float, lat: float, lon: float, speed_mps: float, course_deg: float):
    when = dt.datetime.fromtimestamp(t_utc, dt.UTC)
    hms = when.strftime("%H%M%S") + f".{int(round(when.microsecond / 1e4)) % 100:02d}"
    ll = _latlon_nmea(lat, lon)
    rmc = (
        f"GNRMC,{hms},A,{ll},{speed_mps / 0.514444:.3f},{course_deg % 360:.2f},"
        f"{when.strftime('%d%m%y')},,,A"
    )
    gga = f"GNGGA,{hms},{ll},1,12,0.8,262.0,M,-34.5,M,,"
    return [_nmea_line(rmc), _nmea_line(gga)]


class LoadDrive:
    """A synthetic drive for the load run: back and forth along a 120 m line at 5 m/s
    (U-turns of 4 s at the ends cut segments), parked cars every 6 m on both sides."""

    SPEED = 5.0
    LEG_M = 120.0
    TURN_S = 4.0

    def __init__(self, lat0: float = 42.30032, lon0: float = -83.70515):
        from agent.model.projection import UtmProjection

        self.proj = UtmProjection.for_point(lat0, lon0)
        self.x0, self.y0 = self.proj.forward(lat0, lon0)
        import numpy as np

        xs = np.arange(-10.0, self.LEG_M + 10.0, 6.0)
        self.cars = np.concatenate(
            [np.stack([xs, np.full_like(xs, 4.5)], 1), np.stack([xs, np.full_like(xs, -4.5)], 1)]
        )

    def pose(self, t: float) -> tuple[float, float, float, float]:
        """x, y (local m), heading (rad from east), speed at t seconds into the drive."""
        leg_s = self.LEG_M / self.SPEED
        period = 2 * (leg_s + self.TURN_S)
        u = t % period
        if u < leg_s:
            return u * self.SPEED, -1.5, 0.0, self.SPEED
        u -= leg_s
        if u < self.TURN_S:  # a half circle of radius 1.5 m around (LEG_M, 0)
            a = math.pi * u / self.TURN_S
            v = math.pi * 1.5 / self.TURN_S
            return self.LEG_M + 1.5 * math.sin(a), -1.5 * math.cos(a), a, v
        u -= self.TURN_S
        if u < leg_s:
            return self.LEG_M - u * self.SPEED, 1.5, math.pi, self.SPEED
        u -= leg_s
        a = math.pi + math.pi * u / self.TURN_S
        v = math.pi * 1.5 / self.TURN_S
        return -1.5 * math.sin(a - math.pi), 1.5 * math.cos(a - math.pi), a, v

    def fix_lines(self, t_drive: float, t_utc: float) -> list[str]:
        x, y, h, v = self.pose(t_drive)
        lon, lat = self.proj.inverse(self.x0 + x, self.y0 + y)
        course = (90.0 - math.degrees(h)) % 360.0  # grid heading from east -> course
        return synthetic_fix_lines(t_utc, lat, lon, v, course)


def load_frames(profile, vehicle, drive: LoadDrive, seconds: float, fps: float):
    """The frames of the load run: (send time offset, can_id, data) arrays, six sensors
    cycling at ~14 Hz, each cycle padded with clutter objects to reach ``fps``."""
    import numpy as np

    rng = np.random.default_rng(7)
    sensors = list(vehicle.sensors)
    cycle_s = 0.070
    cycles_per_s = len(sensors) / cycle_s
    per_cycle = fps / cycles_per_s  # frames: 1 status + 3 per object
    n_obj = max(1, min(80, int(round((per_cycle - 1) / 3))))
    t_out, id_out, data_out = [], [], []
    counter = 0
    k = 0
    while True:
        t_cycle = k * cycle_s
        if t_cycle >= seconds:
            break
        x, y, h, v = drive.pose(t_cycle)
        for j, s in enumerate(sensors):
            t = t_cycle + j * cycle_s / len(sensors)
            # Parked cars seen by this sensor: world -> vehicle -> sensor frame. A car's
            # return wanders along its 4 m side and 0.1 m across it, as a real one does
            # (the detector wants clusters with an extent, not single points).
            along = rng.uniform(-2.0, 2.0, len(drive.cars))
            across = rng.normal(0.0, 0.1, len(drive.cars))
            dx = drive.cars[:, 0] + along - x
            dy = drive.cars[:, 1] + across - y
            fwd = math.cos(h) * dx + math.sin(h) * dy
            left = -math.sin(h) * dx + math.cos(h) * dy
            sx, sy = fwd - s.x_m, left - s.y_m
            yaw = math.radians(s.yaw_deg)
            dl = math.cos(yaw) * sx + math.sin(yaw) * sy
            dlat = -math.sin(yaw) * sx + math.cos(yaw) * sy
            rng_m = np.hypot(dl, dlat)
            az = np.degrees(np.arctan2(dlat, dl))
            seen = (rng_m < s.range_m) & (np.abs(az) < s.fov_deg / 2) & (dl > 0)
            real_l, real_lat = dl[seen][:n_obj], dlat[seen][:n_obj]
            n_real = len(real_l)
            n_fill = n_obj - n_real
            cl = np.concatenate([real_l, rng.uniform(0.5, 10.0, n_fill)])
            clat = np.concatenate([real_lat, rng.uniform(-8.0, 8.0, n_fill)])
            prob = np.concatenate([np.full(n_real, 0.999), np.full(n_fill, 0.1)])
            ego_l = -v * math.cos(yaw)
            ego_lat = v * math.sin(yaw)
            objs = {
                "dist_long_m": cl,
                "dist_lat_m": clat,
                "vrel_long_mps": np.full(n_obj, ego_l),
                "vrel_lat_mps": np.full(n_obj, ego_lat),
                "dyn_prop": np.full(n_obj, 1),
                "rcs_dbsm": np.full(n_obj, 5.0),
                "prob_exist": prob,
                "Class": np.full(n_obj, 1),
                "Length": np.full(n_obj, 4.5),
                "Width": np.full(n_obj, 1.8),
            }
            for i, (cid, data) in enumerate(profile.encode_cycle(s.id, counter, objs)):
                t_out.append(t + i * 1.0 / fps)
                id_out.append(cid)
                data_out.append(data)
        counter += 1
        k += 1
    order = np.argsort(np.asarray(t_out), kind="stable")
    return (
        np.asarray(t_out)[order],
        np.asarray(id_out, np.uint32)[order],
        [data_out[i] for i in order],
    )


class RawSender(threading.Thread):
    """Sends prepared frames on a raw AF_CAN socket at their times (bursts every 2 ms)."""

    def __init__(self, channel: str, t_rel, can_id, payloads):
        super().__init__(name="load-sender", daemon=True)
        self.channel = channel
        pairs = zip(can_id, payloads, strict=True)
        self.records = [struct.pack("=IB3x8s", _raw_id(i), len(d), bytes(d)) for i, d in pairs]
        self.t_rel = t_rel
        self.sent = 0
        self.send_errors = 0
        self.t0: float | None = None
        self.t_end: float | None = None
        self.first = threading.Event()
        self._halt = threading.Event()

    def run(self) -> None:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        sock.bind((self.channel,))
        t_rel, recs = self.t_rel, self.records
        n = len(recs)
        i = 0
        t0 = time.monotonic()
        self.t0 = time.time()
        self.first.set()
        try:
            while i < n and not self._halt.is_set():
                now = time.monotonic() - t0
                if t_rel[i] > now:
                    time.sleep(min(0.002, t_rel[i] - now))
                    continue
                while i < n and t_rel[i] <= now:
                    try:
                        sock.send(recs[i])
                        self.sent += 1
                        i += 1
                    except BlockingIOError:
                        time.sleep(0.0005)
                    except OSError as e:
                        if e.errno == 105:  # ENOBUFS: the tx queue is full; wait a bit
                            time.sleep(0.0005)
                            continue
                        self.send_errors += 1
                        i += 1
        finally:
            self.t_end = time.time()
            sock.close()

    def wait_t0(self) -> float:
        """The wall-clock time of the first frame (waits for it)."""
        self.first.wait()
        return self.t0

    def stop(self) -> None:
        self._halt.set()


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

    from agent.car.pipeline import FrontEnd
    from agent.model.vehicle import load_vehicle

    log = log or (lambda s: print(f"harness: {s}", file=sys.stderr, flush=True))
    if shutil.which("ip") is None and _sysfs(channel, "type") is None:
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
        _wait_taken_in(daemon, sender.sent, timeout_s=120.0)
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
    p = Path(__file__).resolve().parents[2] / "replay_logs" / "pilot" / "vehicle.toml"
    if not p.is_file():
        raise InputError(p, "no vehicle file for the load run: the shipped trips are missing")
    return p
