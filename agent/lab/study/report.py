"""The study's report: report.md (tables, the figures linked) and results.json (the same
numbers for scripts)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from agent.lab.evaluate import reliability
from agent.lab.study import bandwidth as bw_mod
from agent.lab.study import steps as steps_mod
from agent.lab.study.data import OFF_STREET, ON_STREET, SETTINGS
from agent.lab.study.paper import comparison_rows
from agent.lab.study.scoring import MIN_SEGMENT_STALLS, mean_rate, pooled
from agent.lab.study.segments import usable
from agent.lab.study.stepone import METHOD_LABEL, METHODS, best_paper_method
from agent.model.atomic import write_atomic


def _pct(v: float | None, digits: int = 1) -> str:
    return "-" if v is None else f"{100 * v:.{digits}f} %"


def _num(v: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _img(R, key: str, alt: str) -> str:
    p = R.figures.get(key)
    if p is None:
        return f"*({alt}: not drawn)*"
    return f"![{alt}]({Path(p).name})"


def _data_section(R) -> str:
    lines = []
    by = {}
    for t in R.trips:
        k = (t.role, t.setting, t.scene or "given")
        by.setdefault(k, []).append(t)
    rows = []
    for (role, setting, scene), ts in sorted(by.items()):
        n_seg = sum(len(t.segments) for t in ts)
        speeds = [r.speed_mph for t in ts for r in t.segments if np.isfinite(r.speed_mph)]
        sp = f"{min(speeds):.1f}-{max(speeds):.1f}" if speeds else "-"
        seeds = ", ".join(str(t.seed) for t in ts if t.seed is not None) or "-"
        rows.append([role, setting, scene, str(len(ts)), str(n_seg), sp, seeds])
    lines.append(
        table(["role", "setting", "scene", "trips", "segments", "speed (mph)", "seeds"], rows)
    )
    if R.simulated:
        lines.append(
            "\nAll trips are simulated (`agent.lab.sim`: six 80-degree SRRs on the CAN bus through "
            "the project's DBC, 10 Hz NMEA with a drifting GPS bias), written as trip "
            "directories and replayed through the same pipeline as recorded trips. Training: "
            "the paper's pilot (13 cars in 17 perpendicular stalls, passed at 80 in, 5-10 mph) "
            "and, because the pilot has no parallel row, short streets (16 stalls) to tune the "
            "on-street bandwidth. Test: an off-street lot (two rows of 20-25 perpendicular "
            "stalls, down the aisle and back) and a street (36-45 parallel stalls, traffic, a "
            "stop, 13-20 mph). Training and test never share a seed."
        )
    else:
        lines.append(
            "\nThe trips given on the command line, replayed through the pipeline. A trip whose "
            "simulation.json names the pilot scene is a training trip, every other one a test "
            "trip; the setting is on-street where most of its stalls are parallel."
        )
    if R.train_fallback:
        lines.append(
            "\n**No training trip:** step one and the bandwidth sweep ran on all the trips, "
            "so the bandwidth was chosen on the data it is tested on."
        )
    if R.test_fallback:
        lines.append("\n**No test trip:** the test parts ran on all the trips.")
    return "\n".join(lines)


def _stepone_section(R) -> str:
    out = []
    for setting, summ in R.step_summary.items():
        rows = []
        for m in METHODS:
            s = summ.get(m)
            if s is None:
                continue
            rows.append(
                [
                    METHOD_LABEL[m],
                    str(s.rows),
                    _pct(s.correct_rate, 0),
                    _num(s.mean_abs_count_error, "{:.1f}"),
                    _num(s.signed_count_error / s.rows if s.rows else None, "{:+.1f}"),
                    _pct(s.recall, 0),
                    _pct(s.precision, 0),
                    _num(s.mean_along_err_m),
                    _num(s.seconds / s.rows if s.rows else None),
                ]
            )
        best = best_paper_method(summ)
        out.append(
            f"**{setting} training rows** (best of the paper's four: "
            f"{METHOD_LABEL.get(best, '-')})\n"
        )
        out.append(
            table(
                [
                    "model",
                    "rows",
                    "right count and places",
                    "mean abs(clusters - cars)",
                    "mean clusters - cars",
                    "cars found",
                    "clusters on a car",
                    "centroid error along row (m)",
                    "s per row",
                ],
                rows,
            )
        )
        capped = _capped(R, setting)
        if capped:
            out.append("\n" + capped)
        out.append("")
    if not R.step_summary:
        out.append("*No training row with points and known cars.*")
    return "\n".join(out)


def _capped(R, setting: str) -> str:
    parts = []
    for m in ("gmm", "gmm_along", "kmeans"):
        rows = [r for r in R.step_rows if m in r.selection and _setting(R, r.trip) == setting]
        if not rows:
            continue
        at_cap = sum(r.selection[m].get("k") == r.selection[m].get("k_max") for r in rows)
        parts.append(f"{METHOD_LABEL[m]}: {at_cap} of {len(rows)}")
    if not parts:
        return ""
    return (
        "The criterion chose the largest number allowed (a car in every stall of the row, plus "
        "two) in: " + "; ".join(parts) + ". AIC and BIC keep falling as components are "
        "added: thousands of returns from the same few faces are not independent draws."
    )


def _setting(R, trip: str) -> str:
    for t in R.trips:
        if t.name == trip:
            return t.setting
    return OFF_STREET


def _bandwidth_section(R) -> str:
    out = []
    for setting in SETTINGS:
        sw = R.sweeps.get(setting)
        if sw is None:
            continue
        rows = []
        for variant in bw_mod.VARIANTS:
            for p in sw.curve(variant):
                c = pooled(p.scores)
                rows.append(
                    [
                        bw_mod.VARIANT_LABEL[variant],
                        f"{p.bandwidth_m:g}",
                        _pct(c.type1),
                        _pct(c.type2),
                        str(c.occupied_observed + c.free_observed),
                    ]
                )
        chosen = ", ".join(
            f"{bw_mod.VARIANT_LABEL[v]}: **{R.chosen[v][setting]:g} m**"
            for v in bw_mod.VARIANTS
            if R.chosen.get(v, {}).get(setting) is not None
        )
        free = [
            f"{bw_mod.VARIANT_LABEL[v]} {R.unconstrained[v][setting]:g} m"
            for v in bw_mod.VARIANTS
            if R.unconstrained.get(v, {}).get(setting) is not None
            and R.unconstrained[v][setting] != R.chosen.get(v, {}).get(setting)
        ]
        lo, hi = bw_mod.PAPER_RANGE_M
        out.append(
            f"**{setting}** ({len(sw.trips)} training trips; paper's optimum "
            f"{bw_mod.PAPER_OPTIMUM_M[setting]:g} m; chosen, least Type I + Type II within "
            f"the paper's range {lo:g}-{hi:g} m: {chosen})"
            + (f"; over the whole sweep the least would be at: {'; '.join(free)}" if free else "")
            + "\n"
        )
        out.append(table(["detector", "bandwidth (m)", "Type I", "Type II", "stalls"], rows))
        out.append("")
    if not R.sweeps:
        out.append("*No training trips.*")
    return "\n".join(out)


def _steps_section(R) -> str:
    rows = []
    for r in R.steps:
        for v in steps_mod.VARIANTS:
            sc = r.scores[v]
            c = pooled(sc)
            rows.append(
                [
                    f"{r.role} {r.setting}",
                    steps_mod.VARIANT_LABEL[v],
                    _pct(c.type1),
                    _pct(c.type2),
                    f"{c.occupied_observed}/{c.free_observed}",
                ]
            )
    if not rows:
        return "*No trips with truth.*"
    return table(["data", "detector", "Type I", "Type II", "occupied/free stalls"], rows)


def _segments_section(R) -> str:
    rows = []
    for variant, label in (("paper", "paper's method"), ("ours", "ours")):
        scores = usable(R.test_scores.get(variant, []))
        for setting in SETTINGS:
            mine = [s for s in scores if s.setting == setting]
            if not mine:
                continue
            rows.append(
                [
                    label,
                    setting,
                    str(len(mine)),
                    _pct(mean_rate(mine, "type1")),
                    _pct(mean_rate(mine, "type2")),
                    _pct(pooled(mine).type1),
                    _pct(pooled(mine).type2),
                ]
            )
    head = [
        "detector",
        "setting",
        "segments",
        "mean Type I",
        "mean Type II",
        "pooled Type I",
        "pooled Type II",
    ]
    text = table(head, rows) if rows else "*No test segments.*"
    return (
        f"Segments that observed at least {MIN_SEGMENT_STALLS} stalls (a U-turn or a stretch "
        f"past a row's end says little about a rate). Mean: the average of the segments' "
        f"rates; pooled: over all their stalls.\n\n" + text
    )


def _reliability_section(R) -> str:
    """p_occupied's bins against the share of their stalls truly occupied (the test
    trips, this detector): where p means what it says, the share lies inside its bin."""
    rows = []
    for setting in SETTINGS:
        judged = [
            ("", p, occ)
            for sc in R.test_scores.get("ours", [])
            if sc.setting == setting
            for p, occ in sc.judged
        ]
        for lo, hi, n, share, right in reliability(judged):
            rows.append([setting, f"{lo:.1f}-{hi:.1f}", str(n), _pct(share), _pct(right)])
    if not rows:
        return "*No test stalls with truth.*"
    return table(["setting", "p_occupied", "stalls", "truly occupied", "judged right"], rows)


def _regression_section(R) -> str:
    rows = []
    for variant, label in (("paper", "paper's method"), ("ours", "ours")):
        for resp, rname in (("error", "error rate"), ("type1", "Type I")):
            reg = R.regression.get(variant, {}).get(resp)
            if reg is None:
                continue
            fits = [(s, reg.within.get(s)) for s in SETTINGS] + [("pooled", reg.pooled)]
            for name, fit in fits:
                if fit is None:
                    rows.append(
                        [label, rname, f"{name}: y ~ speed", str(reg.n.get(name, 0)), "-", "-", "-"]
                    )
                    continue
                rows.append(
                    [
                        label,
                        rname,
                        f"{name}: y ~ speed",
                        str(fit.n),
                        f"{fit.coef_of('speed_mph'):+.4f}",
                        f"{fit.p_of('speed_mph'):.2g}",
                        f"{fit.r2:.2f}",
                    ]
                )
            ps = reg.pooled_setting
            if ps is not None:
                rows.append(
                    [
                        label,
                        rname,
                        "pooled: y ~ speed + on-street",
                        str(ps.n),
                        f"{ps.coef_of('speed_mph'):+.4f} "
                        f"(on-street {ps.coef_of('on_street'):+.3f})",
                        f"{ps.p_of('speed_mph'):.2g} (on-street {ps.p_of('on_street'):.2g})",
                        f"{ps.r2:.2f}",
                    ]
                )
    if not rows:
        return "*No test segments.*"
    return (
        "Ordinary least squares per segment (rates as fractions, speed in mph; two-sided "
        "t-test p-values of the slope).\n\n"
        + table(["detector", "response", "model", "n", "slope per mph", "p", "R²"], rows)
    )


def _params_section(R) -> str:
    base = R.base_params
    tuned = R.tuned_params.get("ours", base)
    lines = [
        f"- base detector: bandwidth {base.clustering.bandwidth_perpendicular_m:g} m "
        f"perpendicular, {base.clustering.bandwidth_parallel_m:g} m parallel "
        "(agent.car.detect.params.ClusterParams defaults)",
        f"- tested with the bandwidths chosen on the training trips: "
        f"{tuned.clustering.bandwidth_perpendicular_m:g} m perpendicular, "
        f"{tuned.clustering.bandwidth_parallel_m:g} m parallel (ours); "
        f"{R.tuned_params.get('paper', base).clustering.bandwidth_perpendicular_m:g} m / "
        f"{R.tuned_params.get('paper', base).clustering.bandwidth_parallel_m:g} m "
        "(paper's method)",
        "- step one: positions in the true frame (the simulator's GPS error taken out of every "
        "point; for a recorded trip, the detector's registration against the map); a cluster "
        "is on a car when the one-to-one pairing along the row puts it within half a stall "
        "pitch of the car's centre",
    ]
    t = ", ".join(f"{k} {v:.0f} s" for k, v in R.timings.items())
    lines.append(f"- run time {R.elapsed_s:.0f} s ({t})" + (" — quick run" if R.quick else ""))
    return "\n".join(lines)


def write_report(R) -> Path:
    out = Path(R.out_dir)
    cmp_rows = [[r.quantity, r.paper, r.ours_paper_method, r.ours] for r in comparison_rows(R)]
    md = [
        "# parkagent study: the seed paper's evaluation on this agent",
        "",
        "Luo, Saigal, Hampshire and Wu, *A Statistical Method for Parking Spaces Occupancy "
        "Detection via Automotive Radars*: its model selection, tuning and test, repeated with "
        "this agent's pipeline (`parkagent study`).",
        "",
        "## Data",
        "",
        _data_section(R),
        "",
        "## The paper's numbers beside ours",
        "",
        "Ours in two columns: the paper's method (plain flat-kernel mean-shift, then SVM "
        "margins between neighbouring clusters) and this project's detector (its mean-shift "
        "clusters are also split where the row has an empty stretch), each at the bandwidth "
        "it chose on the training trips. Both run inside this agent's pipeline (the same "
        "filters, map registration and stall matching), so the difference between the two "
        "columns is step one alone.",
        "",
        table(["", "paper", "ours, paper's method", "ours, this detector"], cmp_rows),
        "",
        "## a. Step one: four clustering models (cf. the paper's Fig. 3)",
        "",
        "The same points (the detector's filters and persistence test, per side of the path) "
        "clustered by each model; the criterion is the paper's: the right number of clusters "
        "and centroids where the parked cars are.",
        "",
        _stepone_section(R),
        "",
        _img(R, "stepone", "step one, four models"),
        "",
        "## b. Bandwidth sweep (cf. the paper's Fig. 4a)",
        "",
        _bandwidth_section(R),
        "",
        _img(R, "bandwidth", "Type I and II against bandwidth"),
        "",
        "## c. One step against two steps",
        "",
        "One step: a stall holding a cluster centre is occupied, every other observed stall "
        "free. Two steps: the free gaps between neighbouring clusters from linear soft-margin "
        "SVMs decide.",
        "",
        _steps_section(R),
        "",
        _img(R, "steps", "one step against two"),
        "",
        "## d. Per-segment error rates (cf. the paper's Fig. 6 and 7) and speed (Fig. 8)",
        "",
        _segments_section(R),
        "",
        _img(R, "hist_on", "per-segment error rates on-street"),
        "",
        _img(R, "hist_off", "per-segment error rates off-street"),
        "",
        _regression_section(R),
        "",
        _img(R, "speed", "error rate against speed"),
        "",
        "## e. Does p_occupied mean what it says? (reliability)",
        "",
        "Each stall judged on the test trips by this detector, binned by its p_occupied, "
        "against the share of the bin's stalls truly occupied: calibrated, that share lies "
        "inside the bin, and of the stalls judged with p >= 0.9 or < 0.1 at least 95 % are "
        "right.",
        "",
        _reliability_section(R),
        "",
        "## A test trip, stall by stall (`parkagent plot`)",
        "",
        _img(R, "trip", "a test trip"),
        "",
        "## How this was made",
        "",
        _params_section(R),
        "",
    ]

    # whole or not at all: a study that fails leaves the last report as it was
    path = out / "report.md"
    results = json.dumps(results_json(R), indent=1, default=float) + "\n"
    write_atomic(out / "results.json", results.encode("utf-8"), fsync=False)
    write_atomic(path, "\n".join(md).encode("utf-8"), fsync=False)
    return path


def results_json(R) -> dict:
    def cdict(scores):
        c = pooled(scores)
        return {
            "type1": c.type1,
            "type2": c.type2,
            "occupied": c.occupied_observed,
            "free": c.free_observed,
            "segments": len(scores),
        }

    doc: dict = {
        "elapsed_s": round(R.elapsed_s, 1),
        "timings_s": {k: round(v, 1) for k, v in R.timings.items()},
        "quick": R.quick,
        "trips": [
            {
                "name": t.name,
                "role": t.role,
                "setting": t.setting,
                "scene": t.scene,
                "seed": t.seed,
                "segments": len(t.segments),
            }
            for t in R.trips
        ],
        "step_one": {
            setting: {
                m: {
                    "rows": s.rows,
                    "correct_rate": s.correct_rate,
                    "mean_abs_count_error": s.mean_abs_count_error,
                    "recall": s.recall,
                    "precision": s.precision,
                    "mean_along_err_m": s.mean_along_err_m,
                }
                for m, s in summ.items()
            }
            for setting, summ in R.step_summary.items()
        },
        "bandwidth": {
            setting: {
                "chosen": {v: R.chosen.get(v, {}).get(setting) for v in bw_mod.VARIANTS},
                "curve": [
                    {"variant": p.variant, "bandwidth_m": p.bandwidth_m, **cdict(p.scores)}
                    for p in sw.points
                ],
            }
            for setting, sw in R.sweeps.items()
        },
        "steps": [
            {"role": r.role, "setting": r.setting, **{v: cdict(r.scores[v]) for v in r.scores}}
            for r in R.steps
        ],
        "paper_comparison": [
            {
                "quantity": r.quantity,
                "paper": r.paper,
                "ours_paper_method": r.ours_paper_method,
                "ours": r.ours,
            }
            for r in comparison_rows(R)
        ],
        "figures": {k: Path(v).name for k, v in R.figures.items()},
    }
    return doc


__all__ = ["ON_STREET", "results_json", "table", "write_report"]
