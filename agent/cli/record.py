"""`parkagent record`: records the CAN bus and the GPS into a trip directory that
`parkagent replay` reads back (radar.log in candump -L form, gps.nmea with the host-time
prefix, and a copy of the vehicle file)."""

from __future__ import annotations

import argparse
import queue
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

from agent.errors import InputError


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
    p.add_argument("--interface", default="socketcan", metavar="NAME")
    p.add_argument("--gps-device", metavar="DEV", help="serial NMEA receiver")
    p.add_argument("--baud", type=int, default=9600)
    p.add_argument("--vehicle", metavar="FILE", help="vehicle file to copy into the trip")
    p.add_argument("--map", metavar="FILE", help="stall map to copy into the trip")
    p.add_argument("--duration", type=float, metavar="S", help="stop after this many seconds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import can  # noqa: F401 - loaded here, not in the reader thread while frames go by

    from agent.interfaces.socketcan import CanReader
    from agent.io.candump import write_frames

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(out, f"cannot create: {e.strerror}") from None
    for given, name in ((args.vehicle, "vehicle.toml"), (args.map, "map.geojson")):
        if given:
            if not Path(given).is_file():
                raise InputError(given, "no such file")
            shutil.copyfile(given, out / name)
    inbox: queue.Queue = queue.Queue(maxsize=8192)
    channels = args.channel or ["can0"]
    readers = [CanReader(ch, None, inbox, args.interface, fd=True) for ch in channels]
    cans = list(readers)
    if args.gps_device:
        from agent.interfaces.serialgps import SerialGpsReader

        readers.append(SerialGpsReader(args.gps_device, args.baud, inbox))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    frames = lines = 0
    with open(out / "radar.log", "ab") as radar, open(out / "gps.nmea", "a") as gps:
        for r in readers:
            r.start()
        # Ready once the bus is open: a missing interface is retried (and said so), and
        # nothing is "recording" before it is.
        t_say = time.monotonic() + 2.0
        while not all(r.connected.is_set() for r in cans) and not stop.is_set():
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
        deadline = time.monotonic() + args.duration if args.duration else None
        print(f"parkagent: recording {', '.join(channels)} into {out}", file=sys.stderr, flush=True)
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

        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            drain(0.1)
        for r in readers:
            r.stop()
        for r in readers:
            r.join(timeout=5.0)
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
    return 0
