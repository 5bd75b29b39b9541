"""`parkagent plot TRIP`: a picture of a trip, stall by stall; `--fused MAP`: of a fused map."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agent.errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "plot",
        help="draw a trip (radar points, clusters, SVM gaps, stalls by judged state, errors) "
        "or a fused map (--fused)",
        description=(
            "Replays the trip and draws each segment in its own path frame: the radar points "
            "(stationary and moving), the cluster centres, the free gaps between the SVM "
            "margins, the stalls coloured by the judged state, and, where the trip has a "
            "truth.json, the Type I and Type II errors marked. With --messages, the "
            "judgements drawn are the messages' (the points still come from the replay). "
            "With --fused MAP instead of a trip: the fusion service's GeoJSON (parkagent "
            "fuse --geojson, or its /map.geojson) as the map page shows it, stalls coloured "
            "by P(occupied) and faded by the age of their last observation, with the counts "
            "per lot or street."
        ),
    )
    p.add_argument("trip", metavar="TRIP_DIR", nargs="?", help="the trip directory to draw")
    p.add_argument("--fused", metavar="MAP", help="draw this fused map (GeoJSON) instead of a trip")
    p.add_argument("--messages", metavar="FILE", help="messages (msgpack or JSON Lines) to draw")
    p.add_argument("--out", metavar="PNG", help="the picture to write (default out/<trip>.png)")
    p.add_argument("--segment", type=int, metavar="N", help="draw only the N-th segment (from 1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        import matplotlib  # noqa: F401
    except ModuleNotFoundError:
        # matplotlib is one of parkagent's own dependencies: a broken install
        print(
            "parkagent: plot needs matplotlib, which this install lacks: reinstall parkagent "
            "(pip install . in a clone of the repository)",
            file=sys.stderr,
        )
        return 1
    if args.fused:
        return _plot_fused(args)
    if not args.trip:
        raise InputError(None, "give a TRIP_DIR, or --fused MAP")
    from agent.plot.trip import plot_trip
    from agent.trip import find_trip

    files = find_trip(args.trip)
    out = Path(args.out) if args.out else Path("out") / f"{files.name}.png"
    path, info = plot_trip(args.trip, out, messages_path=args.messages, segment=args.segment)
    print(
        f"{path}: {info['segments']} segments, {info['points']} points"
        + ("" if info["truth"] else " (no truth.json: errors not marked)")
    )
    return 0


def _plot_fused(args: argparse.Namespace) -> int:
    if args.trip or args.messages or args.segment:
        raise InputError(None, "--fused draws a fused map: no TRIP_DIR, --messages or --segment")
    from agent.plot.fused import plot_fused

    out = Path(args.out) if args.out else Path("out") / f"{Path(args.fused).stem}.png"
    info = plot_fused(args.fused, out)
    print(
        f"{out}: {info['stalls']} stalls, {info['observed']} observed, {info['groups']} lots "
        f"or streets" + (f", {info['not_in_map']} not in the map" if info["not_in_map"] else "")
    )
    return 0
