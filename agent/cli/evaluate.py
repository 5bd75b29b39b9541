"""`parkagent evaluate`: Type I, Type II and coverage against truth.json."""

from __future__ import annotations

import argparse
import json
import sys

from agent.errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="error rates of a trip's messages against its truth.json",
        description=(
            "Type I (occupied judged free), Type II (free judged occupied) and coverage "
            "(stalls reported / stalls that passed through a sensor's field of view), per "
            "segment and per trip. Replays the trip first when no messages are given."
        ),
    )
    p.add_argument("trips", nargs="+", metavar="TRIP_DIR")
    p.add_argument("--messages", metavar="FILE", help="messages (msgpack or JSON Lines)")
    p.add_argument("--truth", metavar="FILE", help="truth file instead of the trip's")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)


def trip_passed_stalls(files) -> frozenset[str]:
    """The stalls that passed through a field of view, from the trip's GPS log, the vehicle
    file and the map (for a truth.json that does not list them)."""
    from agent.errors import SkipCounter
    from agent.evaluate import passed_stalls
    from agent.geo.pose import PoseTrack
    from agent.io.nmealog import read_nmea_log
    from agent.io.stallmap import load_stall_map
    from agent.vehicle import load_vehicle

    vehicle = load_vehicle(files.vehicle)
    track = PoseTrack(None, vehicle.antenna_x_m, vehicle.antenna_y_m)
    poses = track.extend(read_nmea_log(files.gps, SkipCounter()))
    if track.projection is None:
        return frozenset()
    stall_map = load_stall_map(files.map, SkipCounter()).to_utm(track.projection)
    return passed_stalls(poses, vehicle, stall_map)


def run(args: argparse.Namespace) -> int:
    from agent.errors import SkipCounter
    from agent.evaluate import evaluate_messages, format_table, to_json
    from agent.io.stallmap import load_stall_map
    from agent.io.truth import load_truth
    from agent.replay import replay_trip
    from agent.trip import find_trip

    if args.messages and len(args.trips) > 1:
        raise InputError(args.messages, "--messages goes with a single trip")
    out = {}
    for trip_dir in args.trips:
        files = find_trip(trip_dir, truth=args.truth)
        if files.truth is None:
            raise InputError(trip_dir, "no truth.json in the trip (give --truth FILE)")
        truth = load_truth(files.truth)
        kinds = {}
        if files.map is not None:
            m = load_stall_map(files.map, SkipCounter())
            kinds = dict(zip(m.ids, m.kinds, strict=True))
        if args.messages:
            messages = _read_valid_messages(args.messages)
        else:
            messages = replay_trip(files).messages
        passed = None
        if truth.passed is None and files.map is not None:
            passed = trip_passed_stalls(files)
        ev = evaluate_messages(messages, truth, kinds, passed)
        if args.json:
            out[files.name] = to_json(ev)
        else:
            print(format_table(files.name, ev))
    if args.json:
        json.dump(out, sys.stdout, indent=1)
        print()
    return 0


def _read_valid_messages(path: str) -> list[dict]:
    """The occupancy messages of a file; damaged records and maps that are not messages
    are skipped and counted on stderr (one line), as a replay's damaged lines are."""
    from agent.errors import SkipCounter
    from agent.messages import read_messages, validate_message

    skips = SkipCounter()
    out = []
    for i, msg in enumerate(read_messages(path, skips), 1):
        why = validate_message(msg)
        if why is None:
            out.append(msg)
        else:
            skips.skip("messages: not an occupancy message", f"{path}: message {i} ({why})")
    if skips.total():
        print(f"parkagent evaluate: {path}: skipped {skips.summary()}", file=sys.stderr)
    return out
