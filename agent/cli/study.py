"""`parkagent study`: the seed paper's evaluation (model selection, tuning, test) as a report."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agent.errors import InputError


def add_parser(sub) -> None:
    from agent.study import DEFAULT_SEEDS

    p = sub.add_parser(
        "study",
        help="reproduce the seed paper's evaluation: a Markdown report with figures",
        description=(
            "Runs the seed paper's evaluation and writes a report folder (report.md, PNG "
            "figures, results.json): step one compared (flat-kernel mean-shift, GMM with AIC, "
            "GMM along the row, K-means with BIC) against the known parked cars; the sweep of "
            "the mean-shift bandwidth for off-street and on-street parking and the optimum; one "
            "step against two; per-segment error rates and their regression on speed; the "
            "paper's numbers beside ours. With no trip given, simulates its own: training "
            "pilot trips and short streets, test lots and streets, over several seeds (kept "
            "under --work, reused when run again)."
        ),
    )
    p.add_argument("trips", nargs="*", metavar="TRIP_DIR", help="trip directories to study")
    p.add_argument("--out", metavar="DIR", default="out/study", help="report folder (out/study)")
    p.add_argument(
        "--seeds",
        type=int,
        default=DEFAULT_SEEDS,
        metavar="N",
        help=f"simulated trips per scene (default {DEFAULT_SEEDS})",
    )
    p.add_argument(
        "--quick", action="store_true", help="one trip per scene and short sweeps (a minute)"
    )
    p.add_argument(
        "--work", metavar="DIR", help="where simulated trips are written (default OUT/trips)"
    )
    p.add_argument(
        "--jobs",
        "-j",
        type=int,
        metavar="N",
        help="worker processes for replays and detector runs (default: the cores, at most 4)",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        import matplotlib  # noqa: F401
    except ModuleNotFoundError:
        # matplotlib is one of parkagent's own dependencies: a broken install
        print(
            "parkagent: study needs matplotlib, which this install lacks: reinstall parkagent "
            "(pip install . in a clone of the repository)",
            file=sys.stderr,
        )
        return 1
    from agent.study.progress import Progress
    from agent.study.run import run_study

    if args.seeds < 1:
        raise InputError("--seeds", "must be at least 1")
    if args.jobs is not None and args.jobs < 1:
        raise InputError("--jobs", "must be at least 1")
    for t in args.trips:
        if not Path(t).is_dir():
            raise InputError(t, "no such trip directory")
    out = Path(args.out)
    R = run_study(
        out,
        trip_dirs=[Path(t) for t in args.trips],
        seeds=args.seeds,
        quick=args.quick,
        work_dir=Path(args.work) if args.work else None,
        progress=Progress(quiet=args.quiet),
        jobs=args.jobs,
    )
    print(f"{out / 'report.md'} ({len(R.figures)} figures, {R.elapsed_s:.0f} s)")
    return 0
