"""The fleet simulation's options (`parkagent fuse --simulate`), apart from the simulation
itself so that building the command line imports nothing heavy."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class FleetOptions:
    seed: int = 1
    hours: float = 3.0
    cars: int = 6
    pass_interval_min: float = 10.0
    turnover_per_h: dict = field(default_factory=lambda: {"lot": 0.5, "street": 1.0})
    occupancy: dict = field(default_factory=lambda: {"lot": 0.7, "street": 0.65})
    calibration_trips: int = 6  # per place: fewer drives underestimate rare whole-segment errors
    calibration: Path | None = None  # use this file instead of calibrating
    jobs: int = 0  # 0: the CPU count
    work_dir: Path | None = None  # keeps calibration.json, fusion.sqlite, map.geojson
    background: bool = True  # the places' background (agent.sim.background); off: compare
    start_utc: float | None = None
    sample_s: float = 60.0


def add_arguments(p) -> None:
    """The simulation's options (shared with `parkagent fuse --simulate`)."""
    d = FleetOptions()
    p.add_argument("--seed", type=int, default=d.seed, help=f"world seed (default {d.seed})")
    p.add_argument(
        "--hours", type=float, default=d.hours, help=f"simulated hours (default {d.hours:g})"
    )
    p.add_argument("--cars", type=int, default=d.cars, help=f"probe cars (default {d.cars})")
    p.add_argument(
        "--pass-interval",
        type=float,
        default=d.pass_interval_min,
        metavar="MIN",
        help=f"mean minutes between passes of a place (default {d.pass_interval_min:g})",
    )
    p.add_argument(
        "--turnover-lot",
        type=float,
        default=d.turnover_per_h["lot"],
        metavar="R",
        help="arrivals plus departures per lot stall and hour "
        f"(default {d.turnover_per_h['lot']:g})",
    )
    p.add_argument(
        "--turnover-street",
        type=float,
        default=d.turnover_per_h["street"],
        metavar="R",
        help="arrivals plus departures per street stall and hour "
        f"(default {d.turnover_per_h['street']:g})",
    )
    p.add_argument(
        "--calibration-trips",
        type=int,
        default=d.calibration_trips,
        metavar="N",
        help=f"independent trips per place to calibrate from (default {d.calibration_trips})",
    )
    p.add_argument(
        "--jobs", type=int, default=0, metavar="N", help="parallel trips (default: CPU count)"
    )
    p.add_argument("--sim-dir", metavar="DIR", help="keep calibration, database and map here")
    p.add_argument(
        "--no-background",
        action="store_true",
        help="the places' plain worlds, without what stands behind the stalls (comparison only)",
    )


def options_from_args(args) -> FleetOptions:
    for name, lo, hi in (("hours", 0.1, 24.0), ("pass_interval", 1.0, 600.0)):
        v = getattr(args, name)
        if not lo <= v <= hi:
            raise ValueError(f"--{name.replace('_', '-')} must be in {lo:g}..{hi:g}")
    if not 1 <= args.cars <= 1000:
        raise ValueError("--cars must be in 1..1000")
    if not 0 <= args.calibration_trips <= 50:
        raise ValueError("--calibration-trips must be in 0..50")
    for v in (args.turnover_lot, args.turnover_street):
        if not 0.0 < v <= 60.0:
            raise ValueError("--turnover-* must be in (0, 60] per stall-hour")
    cal = getattr(args, "calibration", None)
    if cal is None and args.calibration_trips == 0:
        raise ValueError("--calibration-trips 0 needs --calibration FILE")
    return FleetOptions(
        seed=args.seed,
        hours=args.hours,
        cars=args.cars,
        pass_interval_min=args.pass_interval,
        turnover_per_h={"lot": args.turnover_lot, "street": args.turnover_street},
        calibration_trips=args.calibration_trips,
        calibration=Path(cal) if cal else None,
        jobs=max(args.jobs, 0),
        work_dir=Path(args.sim_dir) if args.sim_dir else None,
        background=not getattr(args, "no_background", False),
    )
