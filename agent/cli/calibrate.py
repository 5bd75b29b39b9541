"""`parkagent calibrate`: the fusion's measurement model from evaluated trips."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agent.model.bounds import parse_json
from agent.model.errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="write the Type I/II calibration file that `parkagent fuse` uses",
        description=(
            "Counts, per parking kind, occupied stalls judged free (Type I) and free stalls "
            "judged occupied (Type II) in trips with ground truth, as `parkagent evaluate` "
            "does (replaying each TRIP_DIR), or reads `parkagent evaluate --json` output, "
            "and writes the calibration file: JSON, or TOML for a name ending in .toml. "
            "Per segment it also separates misregistered segments (whose judgements "
            "belong to other stalls) from well-registered ones, and counts the rates per "
            "bin of the detector's confidence |2 p_occupied - 1| (trip directories only)."
        ),
    )
    p.add_argument("trips", nargs="*", metavar="TRIP_DIR", help="trips with truth.json")
    p.add_argument(
        "--evaluation",
        action="append",
        default=[],
        metavar="FILE",
        help="`parkagent evaluate --json` output to include (repeatable)",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="the calibration file")
    p.add_argument(
        "--turnover",
        type=float,
        default=None,
        metavar="R",
        help="arrivals + departures per stall and hour, every kind (default 0.5)",
    )
    p.add_argument(
        "--kind-turnover",
        action="append",
        default=[],
        metavar="KIND=R",
        help="turnover of one kind (e.g. parallel=1.0); repeatable",
    )
    p.add_argument(
        "--confidence-edges",
        default=None,
        metavar="E1,E2,...",
        help="confidence bin edges in (0, 1), ascending (default 0.6,0.9); 'none' for no bins",
    )
    p.add_argument(
        "--prior",
        action="append",
        default=[],
        metavar="KIND=P",
        help="stationary occupied share of a kind instead of the observed one",
    )
    p.set_defaults(func=run)


def _pairs(items: list[str], flag: str, lo: float, hi: float) -> dict[str, float]:
    out = {}
    for item in items:
        kind, sep, value = item.partition("=")
        try:
            v = float(value)
        except ValueError:
            v = None
        if not sep or not kind or v is None or not lo <= v <= hi:
            raise InputError(None, f"{flag} {item!r}: expected KIND=NUMBER in {lo}..{hi}")
        out[kind] = v
    return out


def _edges(text: str | None, default: tuple[float, ...]) -> tuple[float, ...] | None:
    if text is None:
        return tuple(default)
    if text.strip().lower() == "none":
        return None
    try:
        edges = tuple(float(x) for x in text.split(","))
    except ValueError:
        edges = ()
    if not edges or list(edges) != sorted(set(edges)) or not all(0.0 < e < 1.0 for e in edges):
        raise InputError(None, f"--confidence-edges {text!r}: ascending numbers in (0, 1)")
    return edges


def run(args: argparse.Namespace) -> int:
    from agent.car.replay import replay_trip
    from agent.car.trip import find_trip
    from agent.cli.progress import replay_progress
    from agent.lab.evaluate import evaluate_messages
    from agent.lab.truth import load_truth
    from agent.model.calibration import (
        DEFAULT_CONFIDENCE_EDGES,
        DEFAULT_TURNOVER_PER_H,
        calibration_from_counts,
        counts_from_evaluate_json,
        merge_counts,
        segment_judgements,
        segments_from_evaluate_json,
        write_calibration,
    )
    from agent.model.errors import SkipCounter
    from agent.model.stallmap import load_stall_map

    if not args.trips and not args.evaluation:
        raise InputError(None, "give trip directories or --evaluation FILE")
    if args.turnover is not None and not 0.0 <= args.turnover <= 60.0:
        raise InputError(None, "--turnover must be in 0..60 per stall-hour")
    turnover = _pairs(args.kind_turnover, "--kind-turnover", 0.0, 60.0)
    turnover[""] = args.turnover if args.turnover is not None else DEFAULT_TURNOVER_PER_H
    priors = _pairs(args.prior, "--prior", 0.01, 0.99)
    edges = _edges(args.confidence_edges, DEFAULT_CONFIDENCE_EDGES)
    counts: dict[str, dict] = {}
    segments: dict[str, list] = {}
    sources: list[str] = []

    def add_segments(by_kind: dict) -> None:
        for kind, v in by_kind.items():
            segments.setdefault(kind, []).extend(v)

    for path in args.evaluation:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise InputError(path, "no such file") from None
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(path, f"cannot read: {e}") from None
        doc = parse_json(text, path)
        c, names = counts_from_evaluate_json(doc, path)
        merge_counts(counts, c)
        add_segments(segments_from_evaluate_json(doc))
        sources += names
    for trip_dir in args.trips:
        files = find_trip(trip_dir)
        if files.truth is None:
            raise InputError(trip_dir, "no truth.json in the trip")
        kinds = {}
        if files.map is not None:
            m = load_stall_map(files.map, SkipCounter())
            kinds = dict(zip(m.ids, m.kinds, strict=True))
        messages = replay_trip(files, progress=replay_progress(files)).messages
        truth = load_truth(files.truth)
        ev = evaluate_messages(messages, truth, kinds)
        merge_counts(counts, ev.by_kind)
        add_segments(segment_judgements(messages, truth, kinds))
        sources.append(files.name)
    if edges is None:
        for segs in segments.values():
            for a in segs:
                a[:, 2] = float("nan")  # no bins: the judgements' confidence is not used
    cal = calibration_from_counts(
        counts, sources, turnover, priors, segments=segments, edges=edges or ()
    )
    try:
        models = cal.models()
    except ValueError as e:
        raise InputError(None, f"cannot calibrate: {e}") from None
    write_calibration(args.out, cal)
    print(f"{args.out}: {len(sources)} trip(s)")
    print(f"  {'kind':<14} {'occ':>5} {'TypeI':>7} {'free':>5} {'TypeII':>7}   model (I, II)")
    for name, kc in [*sorted(cal.kinds.items()), ("all", cal.pooled)]:
        m = models.get(name if name != "all" else "")
        t1 = "-" if kc.type1 is None else f"{100 * kc.type1:.1f}%"
        t2 = "-" if kc.type2 is None else f"{100 * kc.type2:.1f}%"
        print(
            f"  {name:<14} {kc.occupied_observed:>5} {t1:>7} {kc.free_observed:>5} {t2:>7}   "
            f"{100 * m.measurement.type1:.1f}%, {100 * m.measurement.type2:.1f}%"
        )
        if kc.fit is not None:
            print(
                f"  {'':<14} misregistered segments {kc.fit.misaligned_segments:.1f} of "
                f"{kc.fit.segments}: prior share {100 * m.measurement.misaligned:.1f}%"
            )
    sys.stdout.flush()
    return 0
