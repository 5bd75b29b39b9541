"""`parkagent harness`: the bench harness that pipes a trip's log files through vcan0
(agent.lab.harness does the work; this is the subcommand).

    parkagent harness TRIP_DIR [--rate R]        # the daemon against the offline replay
    parkagent harness --load [--seconds S]       # a saturated bus: frames sent/received/dropped

Trip mode (agent/lab/harness/trip_mode.py): brings vcan0 up where it may, starts `parkagent
run`, plays radar.log with canplayer and gps.nmea through a pty at the recorded pace, and
compares the daemon's spooled messages with the replay of the trip as it was played
(agent/lab/harness/compare.py: which differences are allowed and why). ``--rate R`` plays a
time-stretched copy (agent/lab/harness/files.py). Load mode (load_mode.py): saturates the
bus and reports frames sent, received and dropped, and the daemon's CPU and memory.

Exit status: 0 pass, 1 fail, 2 bad input, 3 the environment cannot run it (no CAN in the
kernel, no canplayer).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from agent.model.errors import InputError

EXIT_PASS, EXIT_FAIL, EXIT_INPUT, EXIT_ENV = 0, 1, 2, 3


def add_parser(sub) -> None:
    p = sub.add_parser(
        "harness",
        help="bench harness: a trip through vcan0 and the live daemon, checked against replay",
        description=(
            "Trip mode: brings vcan0 up, starts `parkagent run`, plays the trip's radar.log "
            "with canplayer and its gps.nmea through a pty at the recorded pace, then "
            "waits until the daemon has taken in every frame and NMEA line, and compares its "
            "spooled messages with `parkagent replay` of the trip as it was played (each "
            "frame and line at the time it went out; per stall: reported or not, last and "
            "majority state; a stall may differ only where the replay itself changes with "
            "the radar clock shifted by the measured clock difference) and prints a pass/fail "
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
    from agent.lab.harness import HarnessEnvError, private_udp_multicast, run_load, run_trip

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
