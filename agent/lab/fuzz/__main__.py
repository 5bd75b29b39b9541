"""``python -m agent.lab.fuzz``: the long run of every fuzz target (agent.lab.fuzz)."""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m agent.lab.fuzz",
        description=(
            "Feeds every parser and decoder that outsiders' bytes reach with mutated real "
            "inputs and values from scratch (hypothesis), each input under a time limit and "
            "the process under a memory limit. Any exception but the project's own "
            "InputError, a hang or a failed check is a defect: printed with the smallest "
            "input found, exit status 1."
        ),
    )
    p.add_argument("--inputs", type=int, default=10_000, help="inputs in all (split evenly)")
    p.add_argument("--target", action="append", default=[], help="only this target (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="the seed (the same seed, the same run)")
    p.add_argument("--timeout-s", type=float, default=30.0, help="per input (default 30)")
    p.add_argument("--minutes", type=float, help="at most this long a target (then the next one)")
    p.add_argument("--memory-mb", type=int, default=3072, help="address-space limit")
    p.add_argument("--no-shrink", action="store_true", help="report defects unshrunk (faster)")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    p.add_argument("--list", action="store_true", help="list the targets and exit")
    args = p.parse_args(argv)
    try:  # (b) here: hypothesis is optional (the test extra); --help works without it
        from agent.lab.fuzz.runner import fuzz
        from agent.lab.fuzz.targets import TARGETS
    except ImportError as e:
        print(f"python -m agent.lab.fuzz: needs hypothesis (pip install 'parkagent[test]'): {e}")
        return 2
    if args.list:
        for t in TARGETS.values():
            print(f"{t.name:14} {t.about}")
        return 0
    names = args.target or list(TARGETS)
    unknown = [n for n in names if n not in TARGETS]
    if unknown:
        print(f"python -m agent.lab.fuzz: unknown target(s) {', '.join(unknown)}", file=sys.stderr)
        return 2
    limit = args.memory_mb << 20
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    per = max(1, args.inputs // len(names))
    results = []
    t0 = time.monotonic()

    def progress(r) -> None:
        rate = r.inputs / r.seconds if r.seconds else 0.0
        print(
            f"  {r.target}: {r.inputs}/{per} inputs, {len(r.defects)} defects, {rate:.0f}/s",
            file=sys.stderr,
            flush=True,
        )

    for name in names:
        r = fuzz(
            TARGETS[name],
            per,
            seed=args.seed,
            timeout_s=args.timeout_s,
            shrink=not args.no_shrink,
            progress=progress,
            seconds=None if args.minutes is None else 60.0 * args.minutes,
            round_size=500,
        )
        results.append(r)
        for d in r.defects:
            print(f"DEFECT {d.target}: {d.error}\n  at {d.where}\n  input {d.example}")
    total = sum(r.inputs for r in results)
    defects = sum(len(r.defects) for r in results)
    print(f"{'target':14} {'inputs':>9} {'own errors':>10} {'defects':>7} {'s':>7}")
    for r in results:
        print(
            f"{r.target:14} {r.inputs:9d} {r.own_errors:10d} {len(r.defects):7d} {r.seconds:7.0f}"
        )
    print(
        f"{'all':14} {total:9d} {sum(r.own_errors for r in results):10d} {defects:7d} "
        f"{time.monotonic() - t0:7.0f}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                [
                    {"target": r.target, "inputs": r.inputs, "own_errors": r.own_errors,
                     "seconds": round(r.seconds, 1), "defects": [vars(d) for d in r.defects]}
                    for r in results
                ],
                f,
                indent=1,
            )  # fmt: skip
    return 1 if defects else 0


if __name__ == "__main__":
    sys.exit(main())
