"""`parkagent evaluate`: Type I, Type II and coverage against truth.json."""

from __future__ import annotations

import argparse
import json
import sys

from agent.model.errors import InputError, SkipCounter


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
    p.add_argument(
        "trips", nargs="+", metavar="TRIP_DIR", help="trip directories with a truth.json"
    )
    p.add_argument("--messages", metavar="FILE", help="messages (msgpack or JSON Lines)")
    p.add_argument("--truth", metavar="FILE", help="truth file instead of the trip's")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument(
        "--pooled",
        action="store_true",
        help=(
            "score the trips together: each stall's last report (message order) against "
            "its truth when the probe passed it, pooled off-street (perpendicular and "
            "angled) and on-street (parallel), coverage against the trip's observable "
            "stalls (sim_meta.json's 'observable', truth.json's 'passed', or the sensors' "
            "view along the GPS track), and a reliability table of p_occupied"
        ),
    )
    p.set_defaults(func=run)


def trip_passed_stalls(files) -> frozenset[str]:
    """The stalls that passed through a field of view, from the trip's GPS log, the vehicle
    file and the map (for a truth.json that does not list them)."""
    from agent.car.geo.pose import PoseTrack
    from agent.car.io.nmealog import read_nmea_log
    from agent.lab.evaluate import passed_stalls
    from agent.model.errors import SkipCounter
    from agent.model.stallmap import load_stall_map
    from agent.model.vehicle import load_vehicle

    vehicle = load_vehicle(files.vehicle)
    track = PoseTrack(None, vehicle.antenna_x_m, vehicle.antenna_y_m)
    poses = track.extend(read_nmea_log(files.gps, SkipCounter()))
    if track.projection is None:
        return frozenset()
    stall_map = load_stall_map(files.map, SkipCounter()).to_utm(track.projection)
    return passed_stalls(poses, vehicle, stall_map)


def run(args: argparse.Namespace) -> int:
    from agent.car.replay import replay_trip
    from agent.car.trip import find_trip
    from agent.cli.progress import replay_progress
    from agent.lab.evaluate import evaluate_messages, format_table, to_json
    from agent.lab.truth import load_truth
    from agent.model.errors import SkipCounter
    from agent.model.stallmap import load_stall_map

    if args.messages and len(args.trips) > 1:
        raise InputError(args.messages, "--messages goes with a single trip")
    if args.pooled:
        return _run_pooled(args)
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
        messages = (
            _read_messages(args.messages)
            if args.messages
            else replay_trip(files, progress=replay_progress(files)).messages
        )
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


def _read_messages(path: str) -> list[dict]:
    """The occupancy messages of a file; damaged records (a damaged spool record) and
    messages that do not validate are skipped and counted on stderr (one line), as a
    replay's damaged lines are."""
    from agent.model.errors import SkipCounter
    from agent.model.messages import read_occupancy_messages

    skips = SkipCounter()
    out = read_occupancy_messages(path, skips)
    if skips.total():
        print(f"parkagent evaluate: {path}: skipped {skips.summary()}", file=sys.stderr)
    return out


def _run_pooled(args: argparse.Namespace) -> int:
    import numpy as np

    from agent.car.geo.pose import PoseTrack
    from agent.car.io.nmealog import read_nmea_log
    from agent.car.replay import replay_trip
    from agent.car.trip import find_trip
    from agent.lab.evaluate import (
        TripReports,
        format_pool,
        last_reports,
        pass_time_from_track,
        pool_evaluate,
        reliability,
    )
    from agent.lab.truth import load_truth
    from agent.model.stallmap import load_stall_map
    from agent.model.vehicle import load_vehicle

    trips = []
    for trip_dir in args.trips:
        files = find_trip(trip_dir, truth=args.truth)
        if files.truth is None or files.map is None:
            raise InputError(trip_dir, "a pooled score needs the trip's truth.json and map")
        truth = load_truth(files.truth)
        stall_map = load_stall_map(files.map, SkipCounter())
        kinds = dict(zip(stall_map.ids, stall_map.kinds, strict=True))
        messages = _read_messages(args.messages) if args.messages else replay_trip(files).messages
        vehicle = load_vehicle(files.vehicle)
        track = PoseTrack(None, vehicle.antenna_x_m, vehicle.antenna_y_m)
        poses = track.extend(read_nmea_log(files.gps, SkipCounter()))
        centres = {}
        if track.projection is not None:
            utm = stall_map.to_utm(track.projection)
            centres = dict(zip(utm.ids, utm.centers_m, strict=True))
        xy = np.column_stack([poses.x_m, poses.y_m])
        last = last_reports(messages, pass_time_from_track(poses.t, xy, centres))
        trips.append(TripReports(last, kinds, truth, _observable(files, truth)))
    ev = pool_evaluate(trips)
    if args.json:
        out = {
            pool: {
                "type1": c.type1,
                "type2": c.type2,
                "coverage": ev.coverage(pool),
                "occupied": c.occupied_observed,
                "free": c.free_observed,
            }
            for pool, c in ev.counts.items()
        }
        out["reliability"] = [
            {"p_lo": lo, "p_hi": hi, "stalls": n, "occupied": share, "right": right}
            for lo, hi, n, share, right in reliability(ev.judged)
        ]
        json.dump(out, sys.stdout, indent=1)
        print()
    else:
        print(f"pooled over {len(trips)} trips (each stall's last report)")
        print(format_pool(ev))
    return 0


def _observable(files, truth) -> frozenset[str]:
    """The stalls a trip should report: sim_meta.json's 'observable' where a simulator
    wrote it, else truth.json's 'passed', else the sensors' view along the GPS track."""
    meta = files.radar.parent / "sim_meta.json"
    if meta.is_file():
        try:
            obs = json.loads(meta.read_text()).get("observable")
        except (OSError, ValueError):
            obs = None
        if isinstance(obs, list):
            return frozenset(str(s) for s in obs)
    if truth.passed is not None:
        return truth.passed
    return trip_passed_stalls(files)
