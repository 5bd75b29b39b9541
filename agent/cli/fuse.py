"""`parkagent fuse`: the fusion service (many vehicles' messages into one parking map)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agent.model.errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "fuse",
        help="fuse many vehicles' occupancy messages into one map (service)",
        description=(
            "Receives signed occupancy messages over UDP, Unix datagram sockets and spool "
            "files; rejects malformed, forged (HMAC-SHA256 under per-vehicle keys) and "
            "replayed (a vehicle's seq seen before) messages and counts each kind; fuses "
            "every stall judgement into a per-stall Bayesian belief (measurement model from "
            "a calibration file, decay toward the prior by a Markov model of arrivals and "
            "departures); keeps its state in SQLite (WAL); serves the map over HTTP (a page "
            "at /, the stalls near a point ranked by P(free) at /free, /map.geojson, /stats: "
            "docs/http.md) and as a GeoJSON file. With --simulate: the many-cars simulation "
            "instead."
        ),
        epilog=(
            "examples:\n"
            "  parkagent fuse --keys keys.toml --add-key probe-01\n"
            "  parkagent calibrate trips/* --out calibration.json\n"
            "  parkagent fuse --db fusion.sqlite --keys keys.toml --calibration "
            "calibration.json \\\n"
            "      --map map.geojson --udp 0.0.0.0:5005 --unix /run/parkagent/fuse.sock \\\n"
            "      --spool /srv/parkagent/spool --http 127.0.0.1:8734 --geojson "
            "/srv/www/parking.geojson\n"
            "  parkagent fuse --simulate --hours 3 --cars 6"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--db",
        metavar="FILE",
        help="the state database (default "
        "$STATE_DIRECTORY/fusion.sqlite or /var/lib/parkagent/fusion.sqlite)",
    )
    p.add_argument(
        "--keys",
        metavar="FILE",
        help="per-vehicle HMAC keys (TOML [keys] table); required, but for --simulate",
    )
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="Type I/II per kind (`parkagent calibrate` writes it); required to fuse",
    )
    p.add_argument("--map", metavar="FILE", help="the stall map (GeoJSON): kinds and outlines")
    p.add_argument(
        "--udp",
        action="append",
        default=[],
        metavar="HOST:PORT",
        help="receive datagrams on this UDP address (repeatable; port 0: any)",
    )
    p.add_argument(
        "--unix",
        action="append",
        default=[],
        metavar="PATH",
        help="receive on a Unix datagram socket (a path, or @abstract; repeatable)",
    )
    p.add_argument(
        "--mqtt",
        action="append",
        default=[],
        metavar="URL",
        help="subscribe at a broker: mqtt://HOST[:PORT][/topic/filter] (default filter "
        "parkagent/v1/occupancy/#; QoS 1, persistent session; needs paho-mqtt)",
    )
    p.add_argument(
        "--mqtt-client-id",
        default="parkagent-fuse",
        metavar="ID",
        help="the broker session's client id (one per service; default parkagent-fuse)",
    )
    p.add_argument(
        "--spool",
        action="append",
        default=[],
        metavar="DIR",
        help="read spool files (*.msgpack, recursively) from DIR (repeatable)",
    )
    p.add_argument(
        "--http",
        metavar="HOST:PORT",
        help="serve the map page (/), /free, /map.geojson and /stats here",
    )
    p.add_argument("--geojson", metavar="FILE", help="keep the map in this GeoJSON file")
    p.add_argument(
        "--geojson-interval",
        type=float,
        default=5.0,
        metavar="S",
        help="rewrite the file at most this often (default 5 s)",
    )
    p.add_argument(
        "--spool-interval",
        type=float,
        default=1.0,
        metavar="S",
        help="scan the spool directories this often (default 1 s)",
    )
    p.add_argument(
        "--max-future",
        type=float,
        default=600.0,
        metavar="S",
        help="reject segments ending more than S ahead of this clock (default 600; "
        "negative: no check)",
    )
    p.add_argument(
        "--rcvbuf",
        type=int,
        default=16 << 20,
        metavar="BYTES",
        help="each UDP/Unix socket's receive queue (default 16 MiB; the kernel caps it at "
        "net.core.rmem_max unless the service has CAP_NET_ADMIN); drops are in /stats",
    )
    p.add_argument(
        "--max-age",
        type=float,
        default=None,
        metavar="S",
        help="count signed segments ending more than S before this clock as stale, not "
        "fused (default 604800, a week; with --once, no limit: a batch import of old "
        "trips; negative: no check)",
    )
    p.add_argument(
        "--map-time",
        choices=("now", "latest"),
        default=None,
        help="the time the map is predicted to: the clock ('now', the default of the "
        "service), or the newest observation ('latest', the default of --once, for trips "
        "recorded earlier)",
    )
    p.add_argument(
        "--once",
        action="store_true",
        help="read the spool directories, write --geojson and exit (batch import)",
    )
    p.add_argument(
        "--add-key",
        metavar="VEHICLE_ID",
        help="add a random key for a vehicle to --keys and print it; exit",
    )
    sim = p.add_argument_group("simulation (--simulate)")
    sim.add_argument(
        "--simulate",
        action="store_true",
        help="run the many-cars simulation and print the accuracy table",
    )
    from agent.lab.sim.fleet_options import add_arguments

    add_arguments(sim)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.simulate:
        from agent.lab.sim.fleet import run_from_args

        return run_from_args(args)
    if args.add_key:
        return _add_key(args)
    from agent.backend.service import FusionService, ServiceConfig, default_db_path
    from agent.model.calibration import load_calibration
    from agent.model.errors import SkipCounter

    if not args.calibration:
        raise InputError(None, "--calibration FILE is required (make one: parkagent calibrate)")
    if not args.keys:
        raise InputError(None, "--keys FILE is required (make one: parkagent fuse --add-key)")
    if not (args.udp or args.unix or args.spool or args.mqtt) and not args.once:
        raise InputError(None, "nothing to receive: give --udp, --unix, --mqtt or --spool")
    cal = load_calibration(args.calibration)
    stall_map = None
    if args.map:
        from agent.model.stallmap import load_stall_map

        skips = SkipCounter()
        stall_map = load_stall_map(args.map, skips)
        if skips.total():
            print(f"parkagent fuse: {args.map}: {skips.summary()}", file=sys.stderr)
    for spool in args.spool:
        if not Path(spool).is_dir():
            raise InputError(spool, "no such spool directory")
    cfg = ServiceConfig(
        db=Path(args.db) if args.db else default_db_path(),
        calibration=cal,
        keys_path=Path(args.keys),
        stall_map=stall_map,
        udp=list(args.udp),
        unix=list(args.unix),
        mqtt=list(args.mqtt),
        mqtt_client_id=args.mqtt_client_id,
        spool=[Path(s) for s in args.spool],
        http=args.http,
        geojson_out=Path(args.geojson) if args.geojson else None,
        geojson_interval_s=max(args.geojson_interval, 0.1),
        spool_interval_s=max(args.spool_interval, 0.05),
        max_future_s=None if args.max_future < 0 else args.max_future,
        max_age_s=_max_age(args),
        rcvbuf_bytes=max(args.rcvbuf, 1),
        map_time=args.map_time or ("latest" if args.once else "now"),
    )
    with FusionService(cfg) as svc:
        n = svc.run(once=args.once, ready_out=sys.stdout)
        if args.once:
            st = svc.stats()
            print(
                f"read {n} spool records: {st['accepted']} accepted, {st['malformed']} "
                f"malformed, {st['forged']} forged, {st['replayed']} replayed, "
                f"{st['stale']} stale, {st['unknown_vehicle']} from unknown vehicles "
                f"(totals in {cfg.db})"
            )
            _say_map_time(svc.map_doc(), cfg.map_time)
    return 0


# A belief this close to its prior carries nothing of the observations any more.
AT_PRIOR = 0.005


def _say_map_time(doc: dict, map_time: str) -> None:
    """Which time the map was predicted to, and a warning when that time is so long after
    the observations that every stall has decayed back to its prior (the map then says
    nothing the trips saw)."""
    from agent.model.geojson import iso_utc

    seen = [f["properties"] for f in doc["features"] if f["properties"]["last_seen"]]
    if not seen:
        return
    newest = max(p["last_seen"] for p in seen)
    print(f"map predicted to {doc['t_utc']} ({map_time}); newest observation {iso_utc(newest)}")
    if all(abs(p["p_occupied"] - p["prior"]) < AT_PRIOR for p in seen):
        age_h = (doc["t"] - newest) / 3600.0
        print(
            f"parkagent fuse: warning: all {len(seen)} observed stalls have decayed to their "
            f"prior: the map's time is {age_h:,.1f} h after the newest observation"
            + ("; --map-time latest predicts it to that observation" if map_time == "now" else ""),
            file=sys.stderr,
        )


def _add_key(args: argparse.Namespace) -> int:
    from agent.model.auth import add_key

    if not args.keys:
        raise InputError(None, "--add-key needs --keys FILE (created if missing)")
    vid = args.add_key
    if not vid or len(vid) > 64 or not vid.isprintable() or vid.strip() != vid:
        raise InputError(None, f"--add-key {vid!r}: not a usable vehicle id")
    key = add_key(args.keys, vid)
    print(f"added {vid} to {args.keys}; the vehicle's key file gets:")
    print("[keys]")
    print(f'"{vid}" = "{key.hex()}"')
    return 0


def _max_age(args: argparse.Namespace) -> float | None:
    """--max-age as the service takes it: None for no limit."""
    if args.max_age is None:
        return None if args.once else 7 * 86400.0
    return None if args.max_age < 0 else args.max_age
