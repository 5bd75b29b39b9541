"""`parkagent bench`: clustering, replay speed, memory and latency against the baseline."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="speed, memory and latency of the agent beside a straightforward baseline",
        description=(
            "Measures, side by side in one run and on one core: (a) clustering time of the "
            "agent's mean-shift against scikit-learn's MeanShift for n = 1,000 ... 100,000; "
            "(b) replay speed (driving time / processing time) of the agent against a "
            "baseline pipeline (python-can, cantools per frame, scikit-learn MeanShift and "
            "SVC) on the shipped trips and a simulated 60-minute trip; (c) peak memory of a "
            "10- and a 60-minute trip; (d) the live pipeline's latency from a segment's close "
            "to its message; (e) the fusion service's /free query on a 20,000-stall map over HTTP; "
            "(f) one trip in each radar format (the Continental object list, "
            "Toyota, Delphi ESR, Mando CAN FD) replayed side by side; (g) where a replay's time "
            "goes, stage by stage; (h) many trips replayed with --jobs 1 and --jobs 2, the "
            "speed-up (not measurable, and said so, where this process may use one CPU). "
            "Prints PASS/FAIL per target; exit status 0 when all pass, 1 when "
            "one fails, 2 when a measurement could not be made. Simulated trips are kept in the "
            "work directory for the next run."
        ),
    )
    p.add_argument("--quick", action="store_true", help="small sizes and trips (a smoke test)")
    p.add_argument(
        "--limit",
        type=float,
        default=None,
        metavar="S",
        help="time limit for each scikit-learn run and each baseline run (default 30 s; "
        "1 s with --quick)",
    )
    p.add_argument(
        "--work",
        metavar="DIR",
        help="where simulated trips are kept (default $PARKAGENT_BENCH_DIR or "
        "~/.cache/parkagent/bench)",
    )
    p.add_argument("--cpu", type=int, metavar="N", help="the CPU the runs are pinned to")
    p.add_argument(
        "--only",
        action="append",
        choices=(
            "clustering",
            "replay",
            "memory",
            "latency",
            "mapquery",
            "radars",
            "stages",
            "jobs",
        ),
        help="run only this section (repeatable)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from agent.lab.bench.report import SECTIONS, BenchConfig, run_bench
    from agent.lab.bench.trips import default_work_dir

    limit = args.limit if args.limit is not None else (1.0 if args.quick else 30.0)
    if limit <= 0:
        print("parkagent bench: --limit must be > 0", file=sys.stderr)
        return 2
    cfg = BenchConfig(
        quick=args.quick,
        limit_s=limit,
        work_dir=Path(args.work) if args.work else default_work_dir(),
        cpu=args.cpu,
        sections=tuple(args.only) if args.only else SECTIONS,
    )
    return run_bench(cfg, out=lambda text: print(text, flush=True))
