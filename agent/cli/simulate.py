"""`parkagent simulate SCENE --out DIR [--seed N]`: writes a simulated trip directory."""

from __future__ import annotations

import argparse
import sys
import textwrap
import time
from pathlib import Path

# The scene overrides' help (argparse lists them with the options).
OVERRIDES = {
    "--speed-mph": "the probe's target speed along the stalls (each pass; default: the "
    "scene's random draw: pilot/lot 5-10, street 13-20 mph)",
    "--occupancy": "share of stalls occupied, 0..1 (pilot: 13 of 17; lot 0.60-0.75; street "
    "0.55-0.85)",
    "--stalls": "pilot: stalls in the row (17); lot: stalls per row (20-25); street / long: "
    "street stalls (36-45 / 40); dense: stalls passed (2000)",
    "--duration": "long: minimum driving time in seconds (1800)",
    "--traffic": "street / long: oncoming vehicles per minute (4-8 / 5)",
    "--back-rows": "lot: add the head-to-head rows behind each row (mapped as C-/D-)",
    "--turnover": "lot / street / long: arrivals+departures per stall per hour (0: static; "
    "changing stalls get truth intervals)",
}


def add_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="write a simulated trip directory (radar.log, gps.nmea, vehicle.toml, map, truth)",
        description=(
            "Simulates a probe car with six short-range radars and a GPS receiver driving "
            "past parking stalls, and writes the trip directory that `parkagent replay` "
            "reads: radar.log (candump -L), gps.nmea, vehicle.toml, map.geojson, truth.json "
            "(with 'passed'), simulation.json (how it was made). Deterministic: the same "
            "scene, seed and options give the same bytes."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    # scenes imports numpy and pyproj: only once this command is the one being run
    from agent.lab.sim.scenes import SCENES

    p.epilog = "scenes:\n" + _scene_help()

    p.add_argument("scene", nargs="?", metavar="SCENE", help="one of: " + ", ".join(SCENES))
    p.add_argument(
        "--out",
        metavar="DIR",
        help="the trip directory to write (created); required, but for --list",
    )
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--list", action="store_true", help="list the scenes and exit")
    p.add_argument("--speed-mph", type=float, metavar="X", help=OVERRIDES["--speed-mph"])
    p.add_argument("--occupancy", type=float, metavar="F", help=OVERRIDES["--occupancy"])
    p.add_argument("--stalls", type=int, metavar="N", help=OVERRIDES["--stalls"])
    p.add_argument("--duration", type=float, metavar="S", help=OVERRIDES["--duration"])
    p.add_argument("--traffic", type=float, metavar="N", help=OVERRIDES["--traffic"])
    p.add_argument("--back-rows", action="store_true", help=OVERRIDES["--back-rows"])
    p.add_argument(
        "--no-background",
        action="store_true",
        help="the plain world: no rows, hedges, walls, bushes behind or around the stalls, "
        "every vehicle a car parked square in its stall (for comparison only)",
    )
    p.add_argument(
        "--pass",
        dest="pass_style",
        choices=("normal", "slow", "creep"),
        default="normal",
        help="off-street scenes: pass the stalls at the scene's speed (normal), at 0.5-1 m/s "
        "(slow), or at 0.5-1 m/s with a stop of 3-10 s and stretches at a crawl (creep)",
    )
    p.add_argument("--turnover", type=float, default=0.0, metavar="R", help=OVERRIDES["--turnover"])
    p.add_argument("--no-wander", action="store_true", help="drive exactly on the laid line")
    p.add_argument("--no-extended", action="store_true", help="no Obj_3_Extended frames")
    p.add_argument(
        "--gps-outage",
        type=float,
        default=0.0,
        metavar="S",
        help="a GPS outage of S seconds somewhere in the trip's first half",
    )
    p.add_argument(
        "--start",
        metavar="TIME",
        help="UTC start, ISO 8601 or epoch seconds (default 2024-05-14T14:00:00Z)",
    )
    p.add_argument(
        "--vehicle-id",
        default="sim-probe-01",
        metavar="ID",
        help="the vehicle id written into vehicle.toml (default sim-probe-01)",
    )
    p.add_argument(
        "--vehicle",
        metavar="FILE",
        help="another car: a vehicle file's sensors, antenna and radar profile (e.g. "
        "docs/vehicles/*.toml, its DBC beside it); the radar frames are written in that "
        "profile's format, the file and its DBC copied into the trip",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no summary on stdout")
    p.set_defaults(func=run)


def _scene_help() -> str:
    from agent.lab.sim.scenes import scene_descriptions

    out = []
    for name, text in scene_descriptions().items():
        out.append(
            textwrap.fill(text, 96, initial_indent=f"  {name:<7} ", subsequent_indent=" " * 10)
        )
    return "\n".join(out)


def _usage(msg: str) -> int:
    print(f"parkagent simulate: {msg}", file=sys.stderr)
    return 2


def _parse_start(text: str | None) -> float | None:
    from agent.cli.times import parse_utc
    from agent.lab.sim.scenes import DEFAULT_T0

    return DEFAULT_T0 if text is None else parse_utc(text)


def run(args: argparse.Namespace) -> int:
    from agent.lab.sim.scenes import SCENES, SceneOptions

    if args.list:
        print(_scene_help())
        return 0
    if not args.scene:
        return _usage("name a SCENE (" + ", ".join(SCENES) + "), or --list")
    if args.scene not in SCENES:
        return _usage(f"unknown scene '{args.scene}' (scenes: {', '.join(SCENES)})")
    if not args.out:
        return _usage("--out DIR is required")
    if args.occupancy is not None and not 0.0 <= args.occupancy <= 1.0:
        return _usage("--occupancy must be in 0..1")
    if args.speed_mph is not None and not 1.0 <= args.speed_mph <= 45.0:
        return _usage("--speed-mph must be in 1..45")
    most = 20_000 if args.scene == "dense" else 500  # dense: stalls passed, the others a row's
    if args.stalls is not None and not 1 <= args.stalls <= most:
        return _usage(f"--stalls must be in 1..{most}")
    if args.duration is not None and not 10.0 <= args.duration <= 6 * 3600.0:
        return _usage("--duration must be in 10..21600 seconds")
    if args.traffic is not None and not 0.0 <= args.traffic <= 60.0:
        return _usage("--traffic must be in 0..60 per minute")
    if not 0.0 <= args.turnover <= 60.0:
        return _usage("--turnover must be in 0..60 per stall-hour")
    if not 0.0 <= args.gps_outage <= 600.0:
        return _usage("--gps-outage must be in 0..600 seconds")
    start = _parse_start(args.start)
    if start is None or not 946684800.0 <= start <= 4102444800.0:
        return _usage(f"--start '{args.start}' is not a time in 2000..2100 (ISO 8601 or epoch)")
    if args.seed < 0:
        return _usage("--seed must be >= 0")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return _usage(f"--out {out}: exists and is not a directory")
    # Heavy imports only now: `--help` and `--list` stay quick.
    from agent.lab.sim.canbus import BusParams
    from agent.lab.sim.gps_model import GpsParams
    from agent.lab.sim.trip import simulate_to_dir

    opt = SceneOptions(
        seed=args.seed,
        speed_mph=args.speed_mph,
        occupancy=args.occupancy,
        stalls=args.stalls,
        duration_s=args.duration,
        traffic_per_min=args.traffic,
        back_rows=args.back_rows,
        background=not args.no_background,
        pass_style=args.pass_style,
        turnover_per_h=args.turnover,
        wander_m=0.0 if args.no_wander else 0.12,
        start_utc=start,
        vehicle_id=args.vehicle_id,
    )
    t0 = time.perf_counter()
    if args.vehicle is not None and not Path(args.vehicle).is_file():
        return _usage(f"--vehicle {args.vehicle}: no such file")
    try:
        res = simulate_to_dir(
            args.scene,
            out,
            opt,
            bus=BusParams(extended=not args.no_extended),
            gps=GpsParams(outage_s=args.gps_outage),
            vehicle_file=args.vehicle,
        )
    except OSError as e:
        print(f"parkagent simulate: cannot write {out}: {e.strerror or e}", file=sys.stderr)
        return 2
    if not args.quiet:
        c = res.meta["counts"]
        print(
            f"{args.scene} (seed {args.seed}) -> {out}: {res.meta['driving_s']:.1f} s of driving, "
            f"{res.meta['path_m']:.0f} m; {c['stalls']} stalls ({c['stalls_passed']} passed), "
            f"{c['radar_cycles']} radar cycles, {c['radar_objects']} objects, "
            f"{c['can_frames']} CAN frames, {c['gps_epochs']} GPS fixes; "
            f"{time.perf_counter() - t0:.1f} s"
        )
        for name, size in res.sizes.items():
            print(f"  {name:<16} {size:>12,d} bytes")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (python -m agent.cli.simulate ...), the same as the subcommand."""
    parser = argparse.ArgumentParser(prog="parkagent")
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["simulate", *(sys.argv[1:] if argv is None else argv)])
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
