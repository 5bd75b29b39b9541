"""The whole study in order: trips, step one, the bandwidth sweep, one step against two,
per-segment rates and speed, the paper's numbers beside ours, the report."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from agent.car.detect.params import DetectParams
from agent.lab.parallel import default_jobs
from agent.lab.plot.trip import plot_trip_results
from agent.lab.study import DEFAULT_SEEDS, figures, stepone
from agent.lab.study import bandwidth as bw_mod
from agent.lab.study.data import (
    OFF_STREET,
    ON_STREET,
    SETTINGS,
    StudyTrip,
    TripSpec,
)
from agent.lab.study.pool import DetectorPool, load_trips
from agent.lab.study.progress import Progress
from agent.lab.study.report import write_report
from agent.lab.study.scoring import SegmentScore, with_bandwidth
from agent.lab.study.segments import Regression, regress
from agent.lab.study.steps import StepsResult, run_steps, steps_cost

# The on-street training trips are shorter streets than the test street: the pilot (the
# paper's training) is one perpendicular row, so the parallel bandwidth needs streets of
# its own, and a 16-stall street tunes it as well as a 40-stall one at a third of the cost.
TRAIN_STREET_STALLS = 16


def default_specs(seeds: int, quick: bool) -> list[TripSpec]:
    """Training: pilot trips (the paper's pilot test) and short streets; test: the lot and
    the street. Seeds differ between roles, so no world is both trained and tested on."""
    n = max(1, seeds)
    n_street_train = 1 if quick else max(2, math.ceil(n / 2))
    specs = [TripSpec("pilot", 1 + i, "train") for i in range(n)]
    specs += [
        TripSpec("street", 1001 + i, "train", stalls=TRAIN_STREET_STALLS)
        for i in range(n_street_train)
    ]
    specs += [TripSpec("lot", 101 + i, "test") for i in range(n)]
    specs += [TripSpec("street", 201 + i, "test") for i in range(n)]
    return specs


@dataclass
class StudyResult:
    out_dir: Path
    trips: list[StudyTrip]
    simulated: bool
    quick: bool
    base_params: object
    tuned_params: dict[str, object] = field(default_factory=dict)  # "paper" | "ours"
    train_fallback: bool = False  # no training trips given: training parts ran on all
    test_fallback: bool = False
    step_rows: list[stepone.RowData] = field(default_factory=list)
    step_summary: dict[str, dict[str, stepone.MethodSummary]] = field(default_factory=dict)
    step_figure_row: stepone.RowData | None = None
    sweeps: dict[str, bw_mod.Sweep] = field(default_factory=dict)
    chosen: dict[str, dict[str, float | None]] = field(default_factory=dict)  # variant->setting
    unconstrained: dict[str, dict[str, float | None]] = field(default_factory=dict)
    steps: list[StepsResult] = field(default_factory=list)
    test_scores: dict[str, list[SegmentScore]] = field(default_factory=dict)  # variant->scores
    regression: dict[str, dict[str, Regression]] = field(default_factory=dict)  # variant->resp
    figures: dict[str, Path] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    elapsed_s: float = 0.0

    def role_trips(self, role: str) -> list[StudyTrip]:
        mine = [t for t in self.trips if t.role == role]
        return mine or list(self.trips)


def _load_all(
    trip_dirs: list[Path], specs: list[TripSpec], work: Path, params, prog: Progress, jobs: int
) -> list[StudyTrip]:
    if trip_dirs:
        tasks = [("dir", str(d), params) for d in trip_dirs]
        names = [str(d) for d in trip_dirs]
        what = "replayed"
    else:
        tasks = [("spec", (spec, str(work / spec.name)), params) for spec in specs]
        names = [spec.name for spec in specs]
        what = "simulated and replayed"
    done = {"n": 0}

    def tick() -> None:
        done["n"] += 1
        prog.step(done["n"], len(tasks), f"{what} {names[done['n'] - 1]}")

    return load_trips(tasks, jobs, tick)


def _ticker(prog: Progress, total: int, what: str, every: int = 10):
    state = {"n": 0}

    def tick() -> None:
        state["n"] += 1
        n = state["n"]
        if n == total or n % every == 0:
            prog.say(f"  {what}: {n}/{total} detector runs")

    return tick


def run_study(*args, **kwargs) -> StudyResult:
    """The study (see ``_run_study``) with the numeric libraries on one thread each: the
    problems are small (a few thousand points), and OpenMP's worker threads spinning
    against other processes on a shared two-core machine made the mixtures and K-means
    ten times slower in wall-clock time than one thread."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return _run_study(*args, **kwargs)


def _run_study(
    out_dir: Path,
    trip_dirs: list[Path] | None = None,
    seeds: int = DEFAULT_SEEDS,
    quick: bool = False,
    work_dir: Path | None = None,
    progress: Progress | None = None,
    trip_picture: bool = True,
    jobs: int | None = None,
) -> StudyResult:
    prog = progress or Progress()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    base = DetectParams()
    trip_dirs = [Path(d) for d in (trip_dirs or [])]
    work = Path(work_dir) if work_dir is not None else out_dir / "trips"

    jobs = jobs or default_jobs()
    prog.stage("trips")
    prog.say(f"  {jobs} worker process{'es' if jobs > 1 else ''}")
    specs = default_specs(1 if quick else seeds, quick)
    trips = _load_all(trip_dirs, specs, work, base, prog, jobs)
    pool = DetectorPool(trips, jobs)
    R = StudyResult(out_dir, trips, simulated=not trip_dirs, quick=quick, base_params=base)
    R.train_fallback = not any(t.role == "train" for t in trips)
    R.test_fallback = not any(t.role == "test" for t in trips)
    train, test = R.role_trips("train"), R.role_trips("test")

    # a. step one
    prog.stage("step one")
    prog.say("  four clustering models on the training rows")
    secs = []
    for trip in train:
        for rec in trip.segments:
            for row in stepone.rows_of_segment(trip, rec, base):
                secs.append(stepone.run_methods(row, base))
                R.step_rows.append(row)
    for setting in SETTINGS:
        idx = [i for i, r in enumerate(R.step_rows) if _row_setting(R, r) == setting]
        if idx:
            R.step_summary[setting] = stepone.summarize(
                [R.step_rows[i] for i in idx], [secs[i] for i in idx]
            )
    R.step_figure_row = _figure_row(R.step_rows)
    prog.say(f"  {len(R.step_rows)} rows of parked cars clustered")

    # b. bandwidth sweep on the training trips
    prog.stage("bandwidth sweep")
    grids = bw_mod.QUICK_GRID if quick else bw_mod.GRID
    for setting in SETTINGS:
        if not any(t.setting == setting for t in train):
            continue
        tick = _ticker(prog, bw_mod.sweep_cost(train, setting, grids[setting]), setting)
        R.sweeps[setting] = bw_mod.run_sweep(pool, train, setting, base, grids[setting], tick)
    for variant in bw_mod.VARIANTS:
        R.chosen[variant] = {}
        R.unconstrained[variant] = {}
        for s in SETTINGS:
            sw = R.sweeps.get(s)
            default = bw_mod.default_bandwidth(base, s)
            R.chosen[variant][s] = sw.optimum(variant, default=default) if sw else None
            R.unconstrained[variant][s] = (
                sw.optimum(variant, within=None, default=default) if sw else None
            )
        p = base
        for s, b in R.chosen[variant].items():
            if b is not None:
                p = with_bandwidth(p, s, b)
        R.tuned_params[variant] = p

    # c. one step against two, on training and test trips, with the tuned bandwidths
    prog.stage("one vs two steps")
    for role, group in (("train", train), ("test", test)):
        for setting in SETTINGS:
            if not any(t.setting == setting for t in group):
                continue
            tick = _ticker(prog, steps_cost(group, setting), f"{role} {setting}")
            R.steps.append(
                run_steps(
                    pool,
                    group,
                    setting,
                    role,
                    R.tuned_params["paper"],
                    R.tuned_params["ours"],
                    tick,
                )
            )

    # d. per-segment rates and speed, on the test trips
    prog.stage("segments and speed")
    for variant, key in (("paper", "two_paper"), ("ours", "two_ours")):
        R.test_scores[variant] = [s for r in R.steps if r.role == "test" for s in r.scores[key]]
        R.regression[variant] = {
            resp: regress(R.test_scores[variant], resp) for resp in ("error", "type1")
        }

    # figures
    prog.stage("figures")
    R.figures["stepone"] = figures.fig_stepone(R.step_figure_row, out_dir / "fig3_step_one.png")
    R.figures["bandwidth"] = figures.fig_bandwidth(
        R.sweeps, R.chosen, out_dir / "fig4a_bandwidth.png"
    )
    R.figures["steps"] = figures.fig_steps(R.steps, out_dir / "steps_one_vs_two.png")
    R.figures["hist_on"] = figures.fig_histograms(
        R.test_scores["ours"],
        ON_STREET,
        out_dir / "fig6_segments_on_street.png",
        6,
        R.test_scores["paper"],
    )
    R.figures["hist_off"] = figures.fig_histograms(
        R.test_scores["ours"],
        OFF_STREET,
        out_dir / "fig7_segments_off_street.png",
        7,
        R.test_scores["paper"],
    )
    R.figures["speed"] = figures.fig_regression(
        R.test_scores["ours"], R.regression["ours"]["error"], out_dir / "fig8_speed.png"
    )
    if trip_picture:
        pic = _picture_trip(test)
        if pic is not None:
            R.figures["trip"] = plot_trip_results(
                pic, out_dir / "trip.png", params=R.tuned_params["ours"]
            )

    prog.stage("report")
    prog.done()
    R.timings = dict(prog.timings)
    R.elapsed_s = prog.elapsed_s
    write_report(R)
    prog.say(f"report written to {out_dir / 'report.md'} ({R.elapsed_s:.0f} s)")
    return R


def _row_setting(R: StudyResult, row: stepone.RowData) -> str:
    for t in R.trips:
        if t.name == row.trip:
            return t.setting
    return OFF_STREET


def _figure_row(rows: list[stepone.RowData]) -> stepone.RowData | None:
    """The first perpendicular training row with cars (the paper's Fig. 3 is a pilot
    pass), else the first with cars."""
    with_cars = [r for r in rows if r.car_s.size and r.z.shape[0]]
    perp = [r for r in with_cars if r.kind == "perpendicular"]
    return (perp or with_cars or [None])[0]


def _picture_trip(trips: list[StudyTrip]) -> StudyTrip | None:
    """An off-street test trip for the picture (both rows of a lot), else any."""
    off = [t for t in trips if t.setting == OFF_STREET and t.segments]
    return (off or [t for t in trips if t.segments] or [None])[0]
