"""The bench's run and its report: the four sections side by side, then PASS/FAIL per target.

Targets (issue 4, on this machine's size, one core):
- replay at least 100 times faster than real time (every trip of section b);
- a segment's close to its message within 200 ms at p95, segments of up to 50,000 points;
- peak memory of a 60-minute trip within 10 % of a 10-minute trip's;
- (issue 17) the fusion service's ``/free`` within 300 m of a 20,000-stall map in under
  50 ms at p95, over HTTP on loopback (section e).
Issue 4's item 1 (mean-shift >= 100x scikit-learn at 10,000 points, >= 1000x at 50,000) is
checked in section a, against measured or estimated scikit-learn times (said which).
"""

from __future__ import annotations

import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from agent.car.detect import kernels
from agent.lab.bench import (
    clustering,
    jobs,
    latency,
    mapquery,
    memory,
    nmea_rate,
    radars,
    replay_speed,
    stage_times,
    startup,
)
from agent.lab.bench.proc import ChildError, ChildSettings, default_cpu, openblas_policy, run_task
from agent.lab.bench.trips import (
    DENSE_MAP_STALLS,
    DENSE_PASSED,
    DENSE_QUICK_PASSED,
    SimSpec,
    default_work_dir,
    dense_figures,
    dense_trip,
    shipped_trips,
    simulated_trip,
)

SECTIONS = ("clustering", "replay", "memory", "latency", "mapquery", "radars", "stages", "jobs")
# issue 14's targets, on the dense trip (section g)
TARGET_DENSE_X = 300.0
TARGET_DECODE_FPS = 300_000.0
# issue 14 item 3: the dense trip's segments closed every so many points for the target
DENSE_SPLIT = 50_000
DENSE_SPLIT_QUICK = 10_000  # --quick: the one aisle's segment in a few pieces


@dataclass
class BenchConfig:
    quick: bool = False
    limit_s: float = 30.0  # scikit-learn's runs and each baseline run are capped at this
    work_dir: Path = field(default_factory=default_work_dir)
    cpu: int | None = None
    sections: tuple[str, ...] = SECTIONS

    @property
    def ns(self) -> list[int]:
        if self.quick:
            return [200, 500]
        return [1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000]

    @property
    def estimate_seeds(self) -> int:
        return 20 if self.quick else clustering.ESTIMATE_SEEDS


@dataclass
class Trip:
    label: str
    path: Path
    kind: str  # "shipped" | "simulated"


def _fmt_s(s: float | None) -> str:
    if s is None:
        return "-"
    if s < 1.0:
        return f"{s * 1e3:.0f} ms" if s >= 0.01 else f"{s * 1e3:.1f} ms"
    return f"{s:.1f} s" if s < 100 else f"{s:.0f} s"


def _fmt_x(x: float | None, approx: bool = False, lower: bool = False) -> str:
    if x is None:
        return "-"
    pre = "> " if lower else ("~" if approx else "")
    return f"{pre}{x:,.0f}x" if x >= 10 else f"{pre}{x:.1f}x"


def _verdict(ok: bool | None) -> str:
    return "PASS" if ok else ("FAIL" if ok is not None else "n/a")


class Report:
    def __init__(self, out: Callable[[str], None]):
        self.out = out
        self.verdicts: list[tuple[str, bool | None, str]] = []
        self.unmeasurable: set[str] = set()  # targets this machine cannot judge (n/a, no FAIL)

    def line(self, text: str = "") -> None:
        self.out(text)

    def target(self, name: str, ok: bool | None, detail: str) -> None:
        self.verdicts.append((name, ok, detail))
        self.out(f"  {_verdict(ok)}  {name}: {detail}")


def _header(cfg: BenchConfig, settings: ChildSettings, rep: Report) -> None:
    import numpy
    import scipy
    import sklearn

    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        allowed = []
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    rep.line(f"parkagent bench{' --quick' if cfg.quick else ''}: side by side, in one run")
    rep.line(
        f"  machine: {os.cpu_count()} CPUs ({platform.machine()}), Python "
        f"{platform.python_version()}, numpy {numpy.__version__}, scipy {scipy.__version__}, "
        f"scikit-learn {sklearn.__version__}" + (f"; load average {load[0]:.1f}" if load else "")
    )
    rep.line(
        f"  every timed run: a child process pinned to CPU {settings.cpu} (of {allowed}), one "
        "thread per pool (OMP/OPENBLAS/MKL_NUM_THREADS=1); imports not timed"
    )

    rep.line(
        "  detection kernels (mean-shift disc sums, field-of-view test): "
        + (
            "compiled (agent/car/detect/_kernels.c)"
            if kernels.name() == "c"
            else "numpy (the C extension is not built, or PARKAGENT_KERNELS=numpy)"
        )
    )
    for note in settings.notes:
        rep.line(f"  OpenBLAS: {note}")
    if not settings.notes:
        rep.line("  OpenBLAS: OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE not set")
    rep.line(
        "  The machine may be shared: absolute times vary from run to run; the ratios of a "
        "run compare runs made minutes apart on the same CPU."
    )


# -- (a) ------------------------------------------------------------------------------------


def section_clustering(cfg: BenchConfig, settings: ChildSettings, rep: Report) -> None:
    rep.line()
    rep.line(
        "(a) Clustering: agent.car.detect.meanshift.mean_shift vs scikit-learn "
        f"MeanShift(bandwidth={clustering.BANDWIDTH_M:g}, bin_seeding=False, cluster_all=True)"
    )
    rep.line(
        "    points: simulator-like lot rows (two rows of perpendicular stalls, 2.65 m, 70 % "
        f"occupied, along a 7.3 m aisle; each car's face ~{clustering.POINTS_PER_CAR} returns, "
        "radar scatter 0.12 m, 5 % clutter; the row grows with n)"
    )
    rep.line(
        f"    scikit-learn capped at {cfg.limit_s:g} s ('> limit'); '~' = estimated from "
        f"{cfg.estimate_seeds} seeds (t_k * n / k)"
    )
    rows = clustering.run(cfg.ns, cfg.limit_s, settings, cfg.estimate_seeds)
    rep.line(
        f"    {'n':>8}  {'ours':>9}  {'scikit-learn':>22}  {'speedup':>9}  {'clusters':>9}  "
        "agreement"
    )
    speedups: dict[int, tuple[float, str]] = {}
    for r in rows:
        ours = r.get("ours_s")
        if r["sklearn"] == "ok":
            sk = _fmt_s(r["sklearn_s"])
            x = r["sklearn_s"] / ours
            sx = _fmt_x(x)
            speedups[r["n"]] = (x, "measured")
            agree = f"ARI {r['ari']:.3f}, centres within {r['centre_err_m']:.1e} m"
            cl = f"{r['clusters']}/{r['sklearn_clusters']}"
        else:
            est = r.get("estimate_s")
            status = f"> {cfg.limit_s:g} s" if r["sklearn"] == "> limit" else "not run"
            sk = status + (f" (~{_fmt_s(est)})" if est else "")
            if est:
                speedups[r["n"]] = (est / ours, "estimated")
                sx = _fmt_x(est / ours, approx=True)
            else:
                sx = _fmt_x(cfg.limit_s / ours, lower=True) if r["sklearn"] == "> limit" else "-"
            agree = "-"
            cl = f"{r.get('clusters', '-')}"
        rep.line(f"    {r['n']:>8,}  {_fmt_s(ours):>9}  {sk:>22}  {sx:>9}  {cl:>9}  {agree}")
    rep.line(
        "    ('not run': scikit-learn passed the limit at a smaller n; 'agreement': the same "
        "clustering, adjusted Rand index of the labels and the largest centre distance)"
    )
    for n, need in ((10_000, 100.0), (50_000, 1000.0)):
        if n in speedups:
            x, how = speedups[n]
            rep.target(
                f"mean-shift >= {need:,.0f}x scikit-learn at {n:,} points",
                x >= need,
                f"{_fmt_x(x, approx=how == 'estimated')} ({how})",
            )


# -- (b), (c) -------------------------------------------------------------------------------


def _trips(cfg: BenchConfig) -> tuple[list[Trip], Trip | None, Trip | None]:
    """(trips for section b, the short and the long trip for section c)."""
    shipped = [Trip(p.name, p, "shipped") for p in shipped_trips()]
    if cfg.quick:
        # Quick: one shipped trip for the speed, two stand in for the 10- and 60-minute ones.
        by_name = {t.label: t for t in shipped}
        short = by_name.get("pilot") or (shipped[0] if shipped else None)
        long = by_name.get("lot") or (shipped[1] if len(shipped) > 1 else None)
        return [short] if short else [], short, long
    t10 = simulated_trip(SimSpec("long", seed=1, duration_s=600, label="10min"), cfg.work_dir)
    t60 = simulated_trip(SimSpec("long", seed=1, duration_s=3600, label="60min"), cfg.work_dir)
    short = Trip("long, 10 min", t10, "simulated")
    long = Trip("long, 60 min", t60, "simulated")
    return [*shipped, short, long], short, long


def section_replay(
    cfg: BenchConfig, settings: ChildSettings, rep: Report, trips: list[Trip]
) -> dict[str, dict]:
    rep.line()
    rep.line(
        "(b) Replay speed (driving time / processing time, one core): the agent vs the "
        "baseline (python-can LogReader, cantools per frame, pynmea2, scikit-learn MeanShift "
        "and SVC(kernel='linear'); the agent's segmenting and matching)"
    )
    runs = "one run a trip" if cfg.quick else "the agent's best of 3 runs on trips under 5 minutes"
    rep.line(
        "    processing time = the child's CPU time (wall clock in brackets: on a shared "
        f"machine it also holds other processes' turns); {runs}"
    )
    rep.line(
        f"    the baseline is capped at {cfg.limit_s:g} s of CPU per trip (checked each second "
        "of driving): its speed is that of the driving it covered, the whole trip's time "
        "extrapolated from it (*)"
    )
    rep.line(
        f"    {'trip':<24} {'driving':>8}  {'ours':>17} {'speed':>7}  {'baseline':>17} "
        f"{'covered':>8} {'speed':>6}  {'ours/base':>9}  {'stalls':>7}"
    )
    ours_res: dict[str, dict] = {}
    for trip in trips:
        repeats = 1 if cfg.quick else 3
        try:
            o = replay_speed.run_ours(trip.path, settings, repeats=repeats if _short(trip) else 1)
        except ChildError as e:
            rep.line(f"    {trip.label}: the agent's replay failed: {e}")
            ours_res[trip.label] = None
            continue
        ours_res[trip.label] = o
        # quick: the baseline reads the first 15 s of driving only (its one segment would
        # take scikit-learn ten seconds)
        try:
            b = replay_speed.run_baseline(
                trip.path, settings, cfg.limit_s, max_trip_s=15.0 if cfg.quick else None
            )
        except ChildError as e:
            rep.line(f"    {trip.label}: the baseline failed: {e}")
            b = None
        so = replay_speed.speed(o)
        sb = replay_speed.speed(b, "covered_s")
        cov = f"{b['covered_s']:.0f} s" + ("*" if b["capped"] else "") if b else "-"
        same = "-"
        if b and not b["capped"]:
            diff = [k for k in o["stalls"] if b["stalls"].get(k) != o["stalls"][k]]
            same = f"{len(o['stalls']) - len(diff)}/{len(o['stalls'])}"
        ratio = so / sb if so and sb else None
        ours_t = f"{_fmt_s(o['cpu_s'])} ({_fmt_s(o['wall_s'])})"
        base_t = f"{_fmt_s(b['cpu_s'])} ({_fmt_s(b['wall_s'])})" if b else "-"
        rep.line(
            f"    {trip.label + f' ({trip.kind})':<24} {o['trip_s']:>6.0f} s  {ours_t:>17} "
            f"{_fmt_x(so):>7}  {base_t:>17} {cov:>8} {_fmt_x(sb):>6}  {_fmt_x(ratio):>9}  "
            f"{same:>7}"
        )
    rep.line(
        "    (* capped: the baseline would need about driving / its speed for the whole trip; "
        "'stalls': stall states equal to the agent's, of the agent's, on uncapped runs)"
    )
    imp = [o["import_s"] for o in ours_res.values() if o]
    if imp:
        rep.line(
            f"    imports before the clock (not counted): {min(imp):.1f}-{max(imp):.1f} s per "
            "process (numpy, scipy, scikit-learn, cantools, pyproj)"
        )
    pilot = next((t for t in trips if t.kind == "shipped" and t.path.name == "pilot"), None)
    if pilot is not None:
        st = startup.run(pilot.path, settings, runs=3 if cfg.quick else 5)
        rep.line(
            f"    start-up of a replay of {pilot.label} (best of runs): to the first frame "
            f"{st['first_frame_s']:.2f} s + the first fit's loads {st['first_fit_s']:.2f} s = "
            f"{st['startup_s']:.2f} s; a process importing numpy {st['numpy_s']:.2f} s "
            f"(x{st['startup_s'] / st['numpy_s']:.1f})"
            + (f"; it imported {', '.join(st['heavy'])}" if st["heavy"] else "")
        )
        rep.target(
            f"replay start-up < {startup.TARGET_S:g} s, {pilot.label}",
            st["startup_s"] < startup.TARGET_S,
            f"{st['startup_s']:.2f} s",
        )
    for trip in trips:
        o = ours_res[trip.label]
        so = replay_speed.speed(o)
        rep.target(
            f"replay >= {replay_speed.TARGET_X:.0f}x real time, {trip.label}",
            so is not None and so >= replay_speed.TARGET_X,
            f"{_fmt_x(so)} ({o['trip_s']:.0f} s of driving in {_fmt_s(o['cpu_s'])} CPU)"
            if o
            else "the replay failed",
        )
    return {k: v for k, v in ours_res.items() if v}


def _short(trip: Trip) -> bool:
    return trip.kind == "shipped"


def section_memory(
    cfg: BenchConfig,
    settings: ChildSettings,
    rep: Report,
    short: Trip | None,
    long: Trip | None,
    done: dict[str, dict],
) -> None:
    rep.line()
    rep.line(
        "(c) Peak memory of a replay (VmHWM of its own process; 'at start': after the imports, "
        "before the replay)"
    )
    if cfg.quick:
        rep.line("    quick: two shipped trips stand in for the 10- and 60-minute trips")
    if short is None or long is None:
        rep.line("    no trips")
        return
    res = {}
    for trip in (short, long):
        r = done.get(trip.label)
        if r is None or r.get("runs", 1) > 1:
            r = replay_speed.run_ours(trip.path, settings)
        res[trip.label] = r
    rep.line(
        f"    {'trip':<22} {'driving':>8}  {'peak RSS':>9}  {'at start':>9}  {'replay adds':>11}"
    )
    for trip in (short, long):
        r = res[trip.label]
        rep.line(
            f"    {trip.label:<22} {r['trip_s']:>6.0f} s  {r['peak_rss_kb'] / 1024:>6.0f} MB  "
            f"{r['peak_start_kb'] / 1024:>6.0f} MB  "
            f"{(r['peak_rss_kb'] - r['peak_start_kb']) / 1024:>+8.0f} MB"
        )
    j = memory.judge(res[short.label], res[long.label])
    rep.target(
        f"peak memory of '{long.label}' within 10 % of '{short.label}'",
        j["pass"],
        f"ratio {j['ratio']:.3f}",
    )


# -- (d) ------------------------------------------------------------------------------------


def section_latency(cfg: BenchConfig, settings: ChildSettings, rep: Report) -> None:
    rep.line()
    rep.line(
        "(d) Live latency, segment close -> message (the daemon's worker thread: "
        "SegmentProcessor.process + msgpack sink; a FrontEnd fed a trip at live pace meanwhile)"
    )
    shipped = shipped_trips()
    labels: dict[str, str] = {}  # trip directory name -> its resampled segment's row
    if cfg.quick:
        pilot = [t for t in shipped if t.name == "pilot"] or shipped[:1]
        trips = pilot
        live = pilot[0] if pilot else None
        n_max, repeats = 10_000, 1
        rep.line("    quick: the pilot trip's segment, and it resampled to 10,000 points")
    else:
        t10 = simulated_trip(SimSpec("long", seed=1, duration_s=600, label="10min"), cfg.work_dir)
        slow = simulated_trip(
            SimSpec("lot", seed=1, speed_mph=1.0, back_rows=True, label="1mph"), cfg.work_dir
        )
        trips, live, n_max, repeats = [t10, slow], (shipped[0] if shipped else t10), 50_000, 2
        labels = {t10.name: "at speed", slow.name: "1 mph"}
        rep.line(
            "    segments: the long loop's first 10 minutes, a lot pass with back rows at 1 mph, "
            "and each one's largest segment resampled to 50,000 points; each twice"
        )
    if not trips:
        rep.line("    no trips")
        return
    r = latency.run(trips, live, n_max, repeats, settings)
    samples = r["samples"]
    rep.line(
        "    latency = wall clock from the queue to the message written; 'worker CPU' = the "
        "worker thread's CPU time for it (what it takes on a CPU of its own)"
    )
    bins = ((0, 5_000), (5_001, 20_000), (20_001, 50_000))
    rep.line(
        f"    {'points':<16} {'n':>4}  {'p50':>8}  {'p95':>8}  {'max':>8}   "
        f"{'worker CPU p50':>14}  {'p95':>8}  {'max':>8}"
    )

    def row(label: str, sel: list[dict], max_points: int = 50_000) -> None:
        w = latency.summarize(sel, max_points)
        c = latency.summarize(sel, max_points, key="cpu_s")
        rep.line(
            f"    {label:<16} {w['n']:>4}  {_fmt_s(w['p50_s']):>8}  {_fmt_s(w['p95_s']):>8}  "
            f"{_fmt_s(w['max_s']):>8}   {_fmt_s(c['p50_s']):>14}  {_fmt_s(c['p95_s']):>8}  "
            f"{_fmt_s(c['max_s']):>8}"
        )

    for lo, hi in bins:
        sel = [x for x in samples if lo <= x["points"] <= hi]
        if sel:
            row(f"{lo:,}-{hi:,}", sel)
    for trip in sorted({x.get("trip", "") for x in samples if x["reason"] == "densified"}):
        # the resampled segments one by one: a slow pass's (thinned) and one at speed
        label = labels.get(trip, trip)
        sel = [x for x in samples if x["reason"] == "densified" and x.get("trip") == trip]
        # labelled with the size it was resampled to (10,000 in a quick run, not "50k")
        row(f"{n_max // 1000}k, {label}"[:16], sel)
    w = latency.summarize(samples)
    c = latency.summarize(samples, key="cpu_s")
    if w["n"]:
        row(f"all <= {n_max:,}", samples)
        rep.line(
            f"    ({w['n']} messages from segments of {w['points_min']:,} to "
            f"{w['points_max']:,} points)"
        )
    rep.target(
        f"latency p95 <= 200 ms, segments up to {n_max:,} points (worker CPU time)",
        c.get("pass"),
        f"p95 {_fmt_s(c.get('p95_s'))} CPU, {_fmt_s(w.get('p95_s'))} wall; "
        f"p50 {_fmt_s(c.get('p50_s'))} CPU",
    )
    _dense_latency(cfg, settings, rep, row)


def _dense_latency(cfg: BenchConfig, settings: ChildSettings, rep: Report, row) -> None:
    """Issue 14 item 3: the same latency on the dense trip's own segments, and on them closed
    every DENSE_SPLIT points (the trip's aisles give segments of more than that)."""
    passed = DENSE_QUICK_PASSED if cfg.quick else DENSE_PASSED
    split = DENSE_SPLIT_QUICK if cfg.quick else DENSE_SPLIT
    trip = dense_trip(cfg.work_dir, passed)
    rep.line(
        f"    dense trip ({passed:,} stalls, 30-60 objects a sensor cycle; the live load its "
        f"own bus): the agent's segments, and each one over {split:,} points closed again "
        f"every {split:,} points; the free-space judgement included"
    )
    samples = latency.run([trip], trip, 0, 1, settings, split_to=split)["samples"]
    whole = [x for x in samples if x["reason"] != "split"]
    parts = [x for x in samples if x["reason"] == "split"]
    small = [x for x in whole if x["points"] <= split]
    if small:
        row(f"segments <={split // 1000}k", small)
    if parts:
        row(f"closed every {split // 1000}k"[:16], parts)
    big = [x for x in whole if x["points"] > split]
    if big:
        row(f"segments >{split // 1000}k", big, max_points=10**9)  # shown, not in the target
    sel = small + parts
    c = latency.summarize(sel, split, key="cpu_s")
    w = latency.summarize(sel, split)
    if c["n"]:
        row(f"all <= {split:,}", sel)
    pts = [x["points"] for x in whole]
    rep.line(
        f"    ({len(whole)} segment{'s' * (len(whole) != 1)} of {min(pts, default=0):,} to "
        f"{max(pts, default=0):,} "
        f"points (the largest shown apart, not in the target), {len(parts)} closed at "
        f"{split:,} points)"
    )
    rep.target(
        f"issue 14: close -> message p95 <= 200 ms worker CPU, dense trip, segments up to "
        f"{split:,} points",
        c.get("pass"),
        f"p95 {_fmt_s(c.get('p95_s'))} CPU over {c['n']} segments of up to "
        f"{c.get('points_max', 0):,} points, {_fmt_s(w.get('p95_s'))} wall"
        if c["n"]
        else "no segments",
    )


# -- (f) ------------------------------------------------------------------------------------


def section_radars(cfg: BenchConfig, settings: ChildSettings, rep: Report) -> None:
    scene = "pilot" if cfg.quick else "lot"
    rounds = 1 if cfg.quick else radars.ROUNDS
    rep.line()
    rep.line(
        f"(f) Other radars: the '{scene}' trip (seed 1) in each radar's format, replayed "
        "(CPU time of a child on one core, reading the log and the DBC included; the formats "
        f"take turns, {rounds} rounds: the median time, and the median of the rounds' ratios "
        "to the object list)"
    )
    rep.line(
        f"    {'format':<30} {'frames':>9} {'detections':>11}  {'replay':>17}  "
        f"{'vs object list':>14}  {'stalls':>7}"
    )
    # The formats take turns, a child each, and each run is compared with the object list's
    # of its own round: a shared machine's load drifts over a minute, and one format's runs
    # all in a row would carry the drift into the ratio; the median leaves out a round that
    # another process's burst fell on.
    trips = radars.trips(scene, cfg.work_dir)
    runs: dict[str, list[dict]] = {label: [] for label, _ in trips}
    for _ in range(rounds):
        for label, trip in trips:
            runs[label].append(replay_speed.run_ours(trip, settings, repeats=1))
    base_label = trips[0][0]
    base_runs = runs[base_label]
    med = {label: radars.median_run(rs) for label, rs in runs.items()}
    ratios = {label: radars.median_ratio(rs, base_runs) for label, rs in runs.items()}
    base = med[base_label]
    for label, _ in trips:
        r, ratio = med[label], ratios[label]
        same = sum(1 for k, v in r["stalls"].items() if base["stalls"].get(k) == v)
        rep.line(
            f"    {label:<30} {r['frames']:>9,} {r['detections']:>11,}  "
            f"{_fmt_s(r['cpu_s']) + ' (' + _fmt_s(r['wall_s']) + ')':>17}  "
            f"{(f'{ratio:.2f}x' if ratio else '-'):>14}  {same:>3}/{len(base['stalls'])}"
        )
    rep.line("    ('stalls': stall states equal to the object list's trip)")
    slots, ratio = med[radars.SLOTS_FORMAT], ratios[radars.SLOTS_FORMAT]
    spread = radars.ratios(runs[radars.SLOTS_FORMAT], base_runs)
    rep.target(
        f"issue 13 item 6: 64 slots a cycle replay within {radars.TARGET_RATIO:g}x the object "
        "list carrying the same detections",
        ratio is not None
        and ratio <= radars.TARGET_RATIO
        and slots["detections"] == base["detections"],
        f"{ratio:.2f}x median of {len(spread)} rounds ({min(spread):.2f}-{max(spread):.2f}x; "
        f"{_fmt_s(slots['cpu_s'])} vs {_fmt_s(base['cpu_s'])}, "
        f"{slots['detections']} and {base['detections']} detections)",
    )


# -- (g) ------------------------------------------------------------------------------------


def section_stages(cfg: BenchConfig, settings: ChildSettings, rep: Report) -> None:
    passed = DENSE_QUICK_PASSED if cfg.quick else DENSE_PASSED
    rep.line()
    rep.line(
        "(g) Where a replay's time goes (issue 14): CPU ms per stage, per segment and per "
        "1,000 points, the agent beside the baseline, one child each on one core"
    )
    rep.line(
        "    trips: the shipped lot, and the dense one: the simulator's dense lot (a serpentine "
        f"through its aisles, {passed:,} stalls) with its map padded to {DENSE_MAP_STALLS:,} "
        "stalls" + (" (--quick: one aisle)" if cfg.quick else "")
    )
    cap = 15.0 if cfg.quick else None
    rep.line(
        f"    the baseline capped at {cfg.limit_s:g} s CPU"
        + (f" and {cap:g} s of driving" if cap else "")
        + "; 'other': what no timer covers (interleaving, clock sync)"
    )
    shipped = {p.name: p for p in shipped_trips()}
    trips = [(f"lot ({'shipped'})", shipped["lot"])] if "lot" in shipped else []
    dense = dense_trip(cfg.work_dir, passed)
    trips.append(("dense (simulated)", dense))
    for label, path in trips:
        if label.startswith("dense"):
            _dense_line(rep, dense_figures(path))
        o = stage_times.run(path, settings)
        b = stage_times.run(path, settings, baseline=True, max_wall_s=cfg.limit_s, max_trip_s=cap)
        _stage_table(rep, label, o, b)
        if label.startswith("dense"):
            _stage_targets(rep, o)
    nmea_rate.report_row(
        rep, [label for label, _ in trips], nmea_rate.run([p for _, p in trips], settings)
    )


def _dense_line(rep: Report, f: dict) -> None:
    """What the dense trip holds, so that the reader sees it is the trip issue 14 asks for."""
    q = f["objects_per_cycle"]
    rep.line(
        f"    the dense trip: {f['driving_s'] / 60:.1f} min of driving, {f['stalls_passed']:,} "
        f"stalls passed of {f['map_stalls']:,} in the map; objects a sensor cycle: mean "
        f"{q.get('mean', 0):.1f}, median {q.get('p50', 0):.0f}, p5-p95 {q.get('p5', 0):.0f}-"
        f"{q.get('p95', 0):.0f}, max {q.get('max', 0)} ({f['cycles']:,} cycles, "
        f"{f['can_frames']:,} CAN frames)"
    )


def _stage_table(rep: Report, label: str, o: dict, b: dict) -> None:
    def per(r: dict, name: str) -> tuple[float | None, float | None]:
        v = r["stages_s"].get(name)
        if v is None:
            return None, None
        seg = v / r["segments"] * 1e3 if r["segments"] else None
        kpt = v / r["points"] * 1e6 if r["points"] else None
        return seg, kpt

    def ms(x: float | None) -> str:
        return "-" if x is None else (f"{x:,.1f}" if x < 100 else f"{x:,.0f}")

    speed = o["covered_s"] / o["total_s"] if o["total_s"] > 0 else None
    b_speed = b["covered_s"] / b["total_s"] if b["total_s"] > 0 else None
    ratio = speed / b_speed if speed and b_speed else None
    rep.line(
        f"    {label}: {o['segments']} segments, {o['points']:,} points, {o['frames']:,} "
        f"frames, {o['nmea_lines']:,} NMEA lines; ours {_fmt_s(o['total_s'])} "
        f"({_fmt_x(speed)} real time); baseline {_fmt_s(b['total_s'])} over "
        f"{b['covered_s']:.0f} s of driving{' (capped)' if b['capped'] else ''} "
        f"({_fmt_x(b_speed)} real time), {b['segments']} segments; ours/base {_fmt_x(ratio)}"
    )
    rep.line(
        f"      {'stage':<14} {'ours/seg':>10} {'ours/1k pts':>12}  {'base/seg':>10} "
        f"{'base/1k pts':>12}  {'base/ours':>9}"
    )
    for name in stage_times.rows(o):
        os_, ok = per(o, name)
        bs, bk = per(b, name)
        ratio = bk / ok if bk is not None and ok else None
        rep.line(
            f"      {name:<14} {ms(os_):>10} {ms(ok):>12}  {ms(bs):>10} {ms(bk):>12}  "
            f"{(f'{ratio:.1f}x' if ratio else '-'):>9}"
        )
    rep.line(
        f"      {'total':<14} {ms(o['total_s'] / max(o['segments'], 1) * 1e3):>10} "
        f"{ms(o['total_s'] / max(o['points'], 1) * 1e6):>12}  "
        f"{ms(b['total_s'] / max(b['segments'], 1) * 1e3):>10} "
        f"{ms(b['total_s'] / max(b['points'], 1) * 1e6):>12}"
    )


def _stage_targets(rep: Report, o: dict) -> None:
    st = o["stages_s"]
    speed = o["covered_s"] / o["total_s"] if o["total_s"] > 0 else 0.0
    rep.target(
        f"issue 14: replay >= {TARGET_DENSE_X:.0f}x real time, dense trip",
        speed >= TARGET_DENSE_X,
        f"{_fmt_x(speed)} ({o['covered_s']:.0f} s of driving in {_fmt_s(o['total_s'])} CPU)",
    )
    fps = o["frames"] / st["decode"] if st.get("decode") else 0.0
    rep.target(
        f"issue 14: radar decoding >= {TARGET_DECODE_FPS:,.0f} frames/s",
        fps >= TARGET_DECODE_FPS,
        f"{fps:,.0f} frames/s (reading the log: {o['frames'] / st['read']:,.0f} frames/s)"
        if st.get("read")
        else f"{fps:,.0f} frames/s",
    )
    lps = o["nmea_lines"] / st["nmea"] if st.get("nmea") else 0.0
    # the target is the NMEA row's (agent.lab.bench.nmea_rate): here timers wrap every line
    rep.line(f"    NMEA in the stage table: {lps:,.0f} lines/s (the file's reading and timers in)")


# -- the run --------------------------------------------------------------------------------


# -- (e) ------------------------------------------------------------------------------------


def section_mapquery(cfg: BenchConfig, settings: ChildSettings, rep: Report) -> None:
    rep.line()
    rep.line(
        "(e) The fusion service's /free on a 20,000-stall map (100 lots of 200 stalls over "
        "2 km x 2 km, 15,000 with a belief), HTTP on loopback, server and client on one CPU"
    )
    n = 30 if cfg.quick else 200
    r = run_task("mapquery", {"queries": n}, settings, timeout=600)
    if r is None:
        raise RuntimeError("the map query bench did not finish in 600 s")
    rep.line(
        f"    set-up {_fmt_s(r['build_s'])} (map, index, restore); the first query, which "
        f"loads the arrays: {_fmt_s(r['cold_s'])}"
    )
    rep.line(
        f"    {'request':<36} {'n':>4}  {'p50':>8}  {'p95':>8}  {'max':>8}  {'x /healthz':>10}"
    )
    base = r["healthz"]["p50_s"]
    rows = (
        ("/healthz (the HTTP floor, baseline)", r["healthz"]),
        (f"/free 300 m (~{r['in_radius_300']:,} stalls in it)", r["free_300"]),
        (f"/free 2000 m (~{r['in_radius_2000']:,} stalls)", r["free_2000"]),
        ("/free 300 m after a 20-stall commit", r["free_after_commit"]),
        ("ranking only (in process)", r["rank"]),
        ("  its search: k-d tree", r["search_tree"]),
        ("  its search: scan of every stall", r["search_scan"]),
    )
    for label, s in rows:
        rep.line(
            f"    {label:<36} {s['n']:>4}  {_fmt_s(s['p50_s']):>8}  {_fmt_s(s['p95_s']):>8}  "
            f"{_fmt_s(s['max_s']):>8}  {_fmt_x(s['p50_s'] / base):>10}"
        )
    speedup = r["search_scan"]["p50_s"] / r["search_tree"]["p50_s"]
    rep.line(
        f"    the k-d tree finds the stalls in 300 m {_fmt_x(speedup)} faster than the scan "
        "(p50), the same stalls"
    )
    p95 = r["free_300"]["p95_s"]
    rep.target(
        f"/free within 300 m of a 20,000-stall map < {mapquery.TARGET_P95_S * 1e3:.0f} ms p95",
        p95 < mapquery.TARGET_P95_S,
        f"p95 {_fmt_s(p95)}, after a commit {_fmt_s(r['free_after_commit']['p95_s'])}",
    )


def run_bench(cfg: BenchConfig, out: Callable[[str], None] = print) -> int:
    """Runs the chosen sections; returns 0 when every target passed, 1 when one failed, 2
    when a measurement itself failed (the other sections still run)."""
    t0 = time.monotonic()
    rep = Report(out)
    cpu = cfg.cpu if cfg.cpu is not None else default_cpu()
    settings = openblas_policy(cpu)
    _header(cfg, settings, rep)
    ours_res: dict[str, dict] = {}
    want = set(cfg.sections)
    failed = False

    def guarded(name: str, fn, *args):
        # A section whose measurement breaks is reported as such; the others still run.
        nonlocal failed
        try:
            return fn(*args)
        except (ChildError, RuntimeError) as e:
            failed = True
            rep.line(f"    {name}: the measurement failed: {e}")
            rep.target(f"{name} measured", False, str(e)[:200])
            return None

    if "clustering" in want:
        guarded("clustering", section_clustering, cfg, settings, rep)
    if "replay" in want or "memory" in want:
        got = guarded("trips", _trips, cfg)
        if got is not None:
            trips, short, long = got
            if "replay" in want:
                ours_res = guarded("replay", section_replay, cfg, settings, rep, trips) or {}
            if "memory" in want:
                guarded("memory", section_memory, cfg, settings, rep, short, long, ours_res)
    if "latency" in want:
        guarded("latency", section_latency, cfg, settings, rep)
    if "mapquery" in want:
        guarded("mapquery", section_mapquery, cfg, settings, rep)
    if "radars" in want:
        guarded("radars", section_radars, cfg, settings, rep)
    if "stages" in want:
        guarded("stages", section_stages, cfg, settings, rep)
    if "jobs" in want:
        guarded("jobs", jobs.section, cfg, settings, rep)
    rep.line()
    rep.line(f"Summary ({time.monotonic() - t0:.0f} s):")
    for name, ok, detail in rep.verdicts:
        rep.line(f"  {_verdict(ok)}  {name} ({detail})")
    if failed:
        return 2
    return 0 if all(ok or name in rep.unmeasurable for name, ok, _ in rep.verdicts) else 1


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - python -m entry
    return run_bench(BenchConfig(quick="--quick" in (argv or sys.argv[1:])))
