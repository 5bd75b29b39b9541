"""`parkagent inspect LOG [--vehicle FILE]`: what a CAN log holds (agent.car.log_inspection)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from agent.model.errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "inspect",
        help="what a CAN log holds, per channel and radar sensor (the first thing to run "
        "on a new car)",
        description=(
            "Reads a CAN log (candump -L, .asc, .blf, .trc, or a trip directory) and prints, "
            "per channel: frames, CAN FD frames, rate, the ids the radar profile reads, the "
            "other ids of its DBC and the unknown ones; with a vehicle file, per sensor: "
            "cycles assembled and their rate, detections per cycle, the ranges of distance, "
            "azimuth and relative speed, what its velocity is made of, what the decoder "
            "skipped and why (CRC failures among it); with a GPS log as well, the share of "
            "points the moving-object filter removes and why. A trip directory gives its "
            "own vehicle.toml and gps.nmea."
        ),
    )
    p.add_argument("log", metavar="LOG", help="a CAN log, or a trip directory")
    p.add_argument("--vehicle", metavar="FILE", help="the vehicle file (radar profile, sensors)")
    p.add_argument("--gps", metavar="FILE", help="the trip's NMEA log (for ground speeds)")
    p.add_argument(
        "--dump",
        action="store_true",
        help="print the decoded detections as JSON Lines on stdout instead (the report goes "
        "to stderr)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from agent.car.detect.params import DetectParams
    from agent.car.io.canlog import read_can_log
    from agent.car.log_inspection import LogInspector, detection_records, format_report
    from agent.model.errors import SkipCounter

    log = Path(args.log)
    folder = log if log.is_dir() else log.parent
    if log.is_dir():
        log = folder / "radar.log"
    vehicle_file = Path(args.vehicle) if args.vehicle else folder / "vehicle.toml"
    gps_file = Path(args.gps) if args.gps else folder / "gps.nmea"
    if args.vehicle is None and not vehicle_file.is_file():
        vehicle_file = None
    if args.gps is None and not gps_file.is_file():
        gps_file = None
    if args.gps and vehicle_file is None:
        raise InputError(args.gps, "ground speeds need the vehicle file too (--vehicle)")

    setup = front = vehicle = None
    if vehicle_file is not None:
        from agent.car.radar.profile import load_radars
        from agent.model.vehicle import load_vehicle

        vehicle = load_vehicle(vehicle_file)
        setup = load_radars(vehicle.radar, vehicle.sensors)
    inspector = LogInspector(setup, DetectParams().filters.max_ground_speed_mps)
    skips = SkipCounter()
    batches = read_can_log(log, skips, fast=True)
    if gps_file is not None and vehicle is not None:
        from agent.car.driver import Driver
        from agent.car.pipeline import FrontEnd

        front = FrontEnd(vehicle)
        driver = Driver(front)
    channel_of = {s.id: s.channel for s in vehicle.sensors} if vehicle is not None else {}
    out = sys.stdout

    def dump(det) -> None:
        if args.dump and len(det):
            out.write("".join(json.dumps(r) + "\n" for r in detection_records(det, channel_of)))

    if front is not None:
        from agent.car.replay import drive, trip_events

        for event in trip_events(batches, gps_file, skips):
            if event.kind == "frames":
                dump(inspector.push(event.frames))
            for seg in drive(driver, event):
                inspector.add_points(seg.points)
        for seg in driver.close():
            inspector.add_points(seg.points)
        skips.merge(front.nmea.skips)  # as read: the NMEA log's damaged lines
    else:
        for batch in batches:
            dump(inspector.push(batch))
    dump(inspector.flush())
    report = inspector.report()
    report["log"] = str(log)
    report["read_skipped"] = skips.as_dict()
    where = sys.stderr if args.dump else sys.stdout
    if args.json:
        print(json.dumps(report, indent=1), file=where)
    else:
        title = f"{log}" + (f" with {vehicle_file}" if vehicle_file else " (no vehicle file)")
        print(format_report(report, title), file=where)
        if skips.total():
            print(f"reading: {skips.summary()}", file=where)
    return 0
