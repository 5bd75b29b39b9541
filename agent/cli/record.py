"""`parkagent record`: records the CAN bus and the GPS into a trip directory that
`parkagent replay` reads back (radar.log in candump -L form, gps.nmea with the host-time
prefix, and a copy of the vehicle file)."""

from __future__ import annotations

import argparse
import contextlib
import queue
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

from agent.model.errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "record",
        help="record the CAN bus and the GPS into a trip directory",
        description=(
            "Records every frame on the CAN interfaces (candump -L format, as canplayer "
            "reads it, each frame with its interface's name; CAN FD frames as ##) and every "
            "NMEA line from the serial receiver, stamped with the host receive time, into "
            "DIR/radar.log and DIR/gps.nmea, flushed as they come. Stops on SIGINT/SIGTERM "
            "or after --duration seconds."
        ),
    )
    p.add_argument("--out", required=True, metavar="DIR", help="the trip directory to write")
    p.add_argument(
        "--channel",
        action="append",
        metavar="IFACE",
        help="a CAN interface (repeat for several buses; default can0); classic and CAN FD "
        "frames are recorded",
    )
    p.add_argument(
        "--interface",
        default="socketcan",
        metavar="NAME",
        help="python-can interface (default socketcan)",
    )
    p.add_argument("--gps-device", metavar="DEV", help="serial NMEA receiver, e.g. /dev/ttyUSB0")
    p.add_argument(
        "--baud", type=int, default=9600, metavar="N", help="serial baud rate (default 9600)"
    )
    p.add_argument("--vehicle", metavar="FILE", help="vehicle file to copy into the trip")
    p.add_argument("--map", metavar="FILE", help="stall map to copy into the trip")
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop this many seconds after the start, whatever the devices do",
    )
    p.add_argument(
        "--wait",
        action="store_true",
        help="wait for a CAN interface or GPS device that cannot be opened at start, "
        "retrying (without it: exit status 2 at once)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import can  # noqa: F401 - loaded here, not in the reader thread while frames go by

    from agent.car.interfaces.opening import first_open_error, first_open_failures
    from agent.car.interfaces.socketcan import CanReader
    from agent.car.io.candump import write_frames

    t_start = time.monotonic()
    deadline = t_start + args.duration if args.duration is not None else None
    if args.duration is not None and not args.duration > 0:
        raise InputError(None, f"--duration must be a positive number, not {args.duration}")
    if args.baud <= 0:
        raise InputError(None, f"--baud must be a positive number, not {args.baud}")
    for given in (args.vehicle, args.map):
        if given and not Path(given).is_file():
            raise InputError(given, "no such file")
    out = Path(args.out)
    inbox: queue.Queue = queue.Queue(maxsize=8192)
    channels = args.channel or ["can0"]
    readers = [CanReader(ch, None, inbox, args.interface, fd=True) for ch in channels]
    cans = list(readers)
    if args.gps_device:
        from agent.car.interfaces.serialgps import SerialGpsReader

        readers.append(SerialGpsReader(args.gps_device, args.baud, inbox))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    for r in readers:
        r.start()

    def halt() -> None:
        for r in readers:
            r.stop()
        for r in readers:
            r.join(timeout=5.0)

    if not args.wait:
        # Nothing is written before the devices are known to open: a mistyped channel
        # leaves no empty trip behind.
        failed = first_open_failures(readers, stop)
        if failed:
            halt()
            raise first_open_error(failed)
    made_dir = not out.exists()
    new_files = [p for p in (out / "radar.log", out / "gps.nmea") if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
        for given, name in ((args.vehicle, "vehicle.toml"), (args.map, "map.geojson")):
            if given:
                shutil.copyfile(given, out / name)
    except OSError as e:
        halt()
        raise InputError(out, f"cannot write: {e.strerror}") from None

    def over() -> bool:
        return stop.is_set() or (deadline is not None and time.monotonic() >= deadline)

    frames = lines = 0
    with open(out / "radar.log", "ab") as radar, open(out / "gps.nmea", "a") as gps:
        # Ready once the bus is open (with --wait it may take a while, said once); the
        # --duration deadline holds meanwhile too.
        t_say = time.monotonic() + 2.0
        while not all(r.connected.is_set() for r in cans) and not over():
            if time.monotonic() > t_say:
                for r in cans:
                    if not r.connected.is_set():
                        print(
                            f"parkagent: waiting for {r.channel}: {r.last_error}",
                            file=sys.stderr,
                            flush=True,
                        )
                t_say = float("inf")
            stop.wait(0.02)
        opened = all(r.connected.is_set() for r in cans)
        if opened:
            names = ", ".join(channels)
            print(f"parkagent: recording {names} into {out}", file=sys.stderr, flush=True)
            print("parkagent: ready", file=sys.stderr, flush=True)

        def drain(timeout: float) -> None:
            """Writes what the readers handed over (waiting up to timeout for the first)."""
            nonlocal frames, lines
            wrote = False
            while True:
                try:
                    item = inbox.get_nowait() if wrote else inbox.get(timeout=timeout)
                except queue.Empty:
                    break
                wrote = True
                kind, payload = item
                if kind == "frames":
                    write_frames(radar, payload)
                    frames += len(payload)
                elif kind == "nmea":
                    gps.write("".join(line + "\n" for line in payload))
                    lines += len(payload)
            if wrote:
                # Flushed as they come: a recording cut by a power loss keeps what it had.
                radar.flush()
                gps.flush()

        while opened and not over():
            drain(0.1)
        halt()
        drain(0.0)
    faults = {}
    for r in readers:
        for k, v in r.counts.items():
            if v and (
                k.startswith("error_frame") or "drop" in k or k in ("link_down", "reconnects")
            ):
                faults[f"{r.name}: {k}"] = v
    print(f"parkagent: recorded {frames} frames and {lines} NMEA lines", file=sys.stderr)
    if faults:
        print(
            "parkagent: faults: " + ", ".join(f"{k} {v}" for k, v in sorted(faults.items())),
            file=sys.stderr,
        )
    if frames == 0 and lines == 0:
        # nothing recorded: no empty files left behind as if it were a trip
        for p in new_files:
            with contextlib.suppress(OSError):
                if p.stat().st_size == 0:
                    p.unlink()
        if made_dir:
            with contextlib.suppress(OSError):
                out.rmdir()  # only if empty
    if not opened and not stop.is_set():
        print(
            "parkagent: "
            + ", ".join(
                f"{r.channel} never opened within the {args.duration:g} s: {r.last_error}"
                for r in cans
                if not r.counts.get("opened")
            ),
            file=sys.stderr,
        )
        return 1
    return 0
