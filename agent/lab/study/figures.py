"""The study's pictures (PNG). matplotlib's object API only (no pyplot): no global state,
no display needed, safe in any thread."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.lab.study import bandwidth as bw_mod
from agent.lab.study import steps as steps_mod
from agent.lab.study.data import OFF_STREET, ON_STREET, SETTINGS
from agent.lab.study.scoring import pooled
from agent.lab.study.segments import Regression, rates, usable
from agent.lab.study.stepone import METHOD_LABEL, METHODS, RowData, _centres

DPI = 110
SETTING_COLOR = {OFF_STREET: "#1f77b4", ON_STREET: "#d62728"}


def new_figure(w_in: float, h_in: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w_in, h_in), layout="constrained")


def save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


# ------------------------------------------------------------------ step one (Fig. 3)


def _label_colors(labels: np.ndarray):
    from matplotlib import colormaps

    cmap = colormaps["tab20"]
    # Neighbouring clusters along the row get far-apart colours: 0, 2, 4 ... then 1, 3 ...
    order = np.r_[0:20:2, 1:20:2]
    return np.array([cmap(order[k % 20]) if k >= 0 else (0.6, 0.6, 0.6, 1.0) for k in labels])


def fig_stepone(row: RowData | None, path: Path, methods: tuple[str, ...] = METHODS) -> Path:
    n = len(methods)
    if row is None or row.z.shape[0] == 0:
        fig = new_figure(11, 3)
        _empty(fig.subplots(), "no training row with points and known cars")
        return save(fig, path)
    z = row.z
    lo, hi = float(z[:, 0].min()) - 2.0, float(z[:, 0].max()) + 2.0
    across = (
        np.concatenate([z[:, 1], row.car_poly[..., 1].ravel()]) if row.car_poly.size else z[:, 1]
    )
    a_lo, a_hi = float(across.min()) - 0.5, float(across.max()) + 0.5
    panel_h = max(1.2, 10.4 * (a_hi - a_lo) / (hi - lo)) + 0.55
    fig = new_figure(11, panel_h * n + 0.6)
    axes = fig.subplots(n, 1, sharex=True, sharey=True)
    axes = np.atleast_1d(axes)
    fig.suptitle(
        f"Step one on one training pass ({row.trip}, {row.kind} row, {row.car_s.size} parked "
        f"cars): each colour is one cluster",
        fontsize=11,
    )
    from matplotlib.patches import Polygon

    for ax, m, letter in zip(axes, methods, "abcdefgh", strict=False):
        for poly in row.car_poly:
            ax.add_patch(Polygon(poly, closed=True, fill=True, fc="0.92", ec="0.45", lw=0.8))
        lab = row.labels.get(m)
        if lab is None:
            continue
        ax.scatter(z[:, 0], z[:, 1], s=3, c=_label_colors(lab), linewidths=0)
        cen = _centres(z, lab)
        if cen.size:
            ax.scatter(cen[:, 0], cen[:, 1], marker="x", s=40, c="k", linewidths=1.5)
        sc = row.scores[m]
        extra = f", h = {row.bandwidth_m:g} m" if m in ("msc", "ours") else ""
        sel = row.selection.get(m, {})
        if sel.get("k") is not None and sel.get("k") == sel.get("k_max"):
            extra += f" (criterion at its cap of {sel['k_max']})"
        ax.set_title(
            f"({letter}) {METHOD_LABEL[m]}{extra}: {sc.clusters} clusters for {sc.cars} cars, "
            f"{sc.matched} within half a stall",
            fontsize=9.5,
            loc="left",
        )
        ax.set_aspect("equal")
        ax.set_ylabel("across (m)")
        ax.set_xlim(lo, hi)
        ax.set_ylim(a_lo, a_hi)
        ax.grid(alpha=0.25)
    axes[-1].set_xlabel("along the row (m)")
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [
        Patch(fc="0.92", ec="0.45", label="parked car (truth)"),
        Line2D(
            [], [], marker="o", ls="", color="tab:blue", ms=4, label="radar point (colour: cluster)"
        ),
        Line2D([], [], marker="x", ls="", color="k", ms=7, mew=1.5, label="cluster centre"),
    ]
    axes[0].legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9)
    return save(fig, path)


# ------------------------------------------------------------------ bandwidth (Fig. 4a)


def fig_bandwidth(
    sweeps: dict[str, bw_mod.Sweep], chosen: dict[str, dict[str, float | None]], path: Path
):
    """``chosen``: variant -> setting -> the bandwidth chosen."""
    fig = new_figure(11, 4.2)
    axes = fig.subplots(1, 2)
    for ax, setting in zip(axes, SETTINGS, strict=True):
        sw = sweeps.get(setting)
        if sw is None or not sw.points:
            _empty(ax, f"no {setting} trips")
            ax.set_title(setting)
            continue
        # The paper's method first, dashed with open markers, so that where both curves
        # agree the solid one on top still shows the other's markers around it.
        for variant, ls, mfc, ms in (("paper", "--", "none", 9), ("ours", "-", None, 5)):
            cur = sw.curve(variant)
            x = [p.bandwidth_m for p in cur]
            t1 = [100 * (p.type1 or 0.0) for p in cur]
            t2 = [100 * (p.type2 or 0.0) for p in cur]
            short = "ours" if variant == "ours" else "paper's method (plain mean-shift)"
            kw = {"ms": ms} if mfc is None else {"ms": ms, "mfc": mfc}
            ax.plot(x, t1, ls, marker="o", color="tab:red", label=f"Type I, {short}", **kw)
            ax.plot(x, t2, ls, marker="s", color="tab:blue", label=f"Type II, {short}", **kw)
        lo, hi = bw_mod.PAPER_RANGE_M
        xs = [p.bandwidth_m for p in sw.points]
        if min(xs) < lo:
            ax.axvspan(min(xs) - 0.2, lo, color="0.9", zorder=0)
        if max(xs) > hi:
            ax.axvspan(
                hi,
                max(xs) + 0.2,
                color="0.9",
                zorder=0,
                label="outside the paper's range (car width to length)",
            )
        ax.set_xlim(min(xs) - 0.2, max(xs) + 0.2)
        for variant, ls in (("ours", "-"), ("paper", "--")):
            c = chosen.get(variant, {}).get(setting)
            if c is not None:
                who = "ours" if variant == "ours" else "paper's method"
                ax.axvline(c, color="k", lw=1.2, ls=ls, label=f"chosen, {who}: {c:g} m")
        ax.axvline(
            bw_mod.PAPER_OPTIMUM_M[setting],
            color="0.5",
            ls=":",
            lw=1.5,
            label=f"paper's optimum: {bw_mod.PAPER_OPTIMUM_M[setting]:g} m",
        )
        n_seg = len(sw.points[0].scores) if sw.points else 0
        ax.set_title(f"{setting} ({len(sw.trips)} trips, {n_seg} segments)")
        ax.set_xlabel("mean-shift bandwidth h (m)")
        ax.set_ylabel("error rate (%)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7.5, loc="upper left")
    fig.suptitle("Type I and Type II error against the flat kernel's bandwidth (training trips)")
    return save(fig, path)


# ------------------------------------------------------------------ one step vs two


def fig_steps(results: list[steps_mod.StepsResult], path: Path) -> Path:
    fig = new_figure(11, 4.4)
    axes = fig.subplots(1, 2, sharey=True)
    groups = [r for r in results if any(r.scores.values())]
    if not groups:
        for ax in axes:
            _empty(ax, "no trips with truth")
        return save(fig, path)
    colors = ("#fdae6b", "#e6550d", "#9ecae1", "#3182bd")
    width = 0.8 / len(steps_mod.VARIANTS)
    x = np.arange(len(groups))
    for ax, which, title in zip(axes, ("type1", "type2"), ("Type I", "Type II"), strict=True):
        for i, v in enumerate(steps_mod.VARIANTS):
            vals = [getattr(pooled(g.scores[v]), which) for g in groups]
            h = [100 * (val or 0.0) for val in vals]
            bars = ax.bar(
                x + (i - 1.5) * width, h, width, color=colors[i], label=steps_mod.VARIANT_LABEL[v]
            )
            for b, val in zip(bars, vals, strict=True):
                ax.text(
                    b.get_x() + b.get_width() / 2,
                    b.get_height() + 0.5,
                    _pct(val).replace(" %", ""),
                    ha="center",
                    va="bottom",
                    fontsize=6.5,
                    rotation=90,
                )
        ax.set_xticks(x, [f"{g.role}\n{g.setting}" for g in groups])
        ax.set_title(f"{title} error (pooled over stalls)")
        ax.set_ylabel("error rate (%)")
        ax.grid(axis="y", alpha=0.3)
    top = max(ax.get_ylim()[1] for ax in axes)
    axes[0].set_ylim(0, top * 1.18 + 2)
    axes[0].legend(fontsize=7.5, loc="upper left")
    fig.suptitle(
        "One step (clusters put on the map) against two steps (SVM margins between clusters)"
    )
    return save(fig, path)


# ------------------------------------------------------------------ histograms (Fig. 6, 7)


def fig_histograms(scores, setting: str, path: Path, fig_no: int, paper_scores=None) -> Path:
    """This detector's per-segment rates as bars, the paper's method's as an outline."""
    fig = new_figure(11, 3.8)
    axes = fig.subplots(1, 2)
    bins = np.linspace(0, 100, 21)
    for ax, which, title, color in (
        (axes[0], "type1", "Type I (occupied judged free)", "tab:red"),
        (axes[1], "type2", "Type II (free judged occupied)", "tab:blue"),
    ):
        r = rates(scores, setting, which)
        if r.size == 0:
            _empty(ax, f"no {setting} test segments")
            ax.set_title(title)
            continue
        ax.hist(100 * r, bins=bins, color=color, alpha=0.75, edgecolor="white", label="ours")
        ax.axvline(100 * r.mean(), color="k", lw=1.2, label=f"ours: mean {100 * r.mean():.1f} %")
        if paper_scores is not None:
            rp = rates(paper_scores, setting, which)
            if rp.size:
                ax.hist(
                    100 * rp,
                    bins=bins,
                    histtype="step",
                    color="0.2",
                    lw=1.4,
                    ls="--",
                    label="paper's method",
                )
                ax.axvline(
                    100 * rp.mean(),
                    color="0.2",
                    lw=1.2,
                    ls=":",
                    label=f"paper's method: mean {100 * rp.mean():.1f} %",
                )
        ax.set_xlabel("error rate of the segment (%)")
        ax.set_ylabel("segments")
        ax.set_title(f"{title}, {r.size} segments")
        ax.set_xlim(0, 100)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Per-segment error rates, {setting} test trips (cf. the paper's Fig. {fig_no})")
    return save(fig, path)


# ------------------------------------------------------------------ speed (Fig. 8)


def fig_regression(scores, reg: Regression, path: Path) -> Path:
    fig = new_figure(8, 5)
    ax = fig.subplots()
    pts = [s for s in usable(scores) if s.error_rate is not None]
    if not pts:
        _empty(ax, "no test segments")
        return save(fig, path)
    all_v = np.array([s.speed_mph for s in pts])
    for setting in SETTINGS:
        mine = [s for s in pts if s.setting == setting]
        if not mine:
            continue
        v = np.array([s.speed_mph for s in mine])
        y = np.array([100 * s.error_rate for s in mine])
        fit = reg.within.get(setting)
        lab = f"{setting} segments (n = {len(mine)})"
        if fit is not None:
            lab += f"; slope p = {fit.p_of('speed_mph'):.2g}"
        ax.scatter(v, y, s=22, color=SETTING_COLOR[setting], alpha=0.8, label=lab)
        if fit is not None:
            xs = np.linspace(v.min(), v.max(), 2)
            ax.plot(
                xs,
                100 * (fit.coef_of("intercept") + fit.coef_of("speed_mph") * xs),
                color=SETTING_COLOR[setting],
                lw=1.5,
            )
    if reg.pooled is not None:
        xs = np.linspace(all_v.min(), all_v.max(), 2)
        ax.plot(
            xs,
            100 * (reg.pooled.coef_of("intercept") + reg.pooled.coef_of("speed_mph") * xs),
            "k--",
            lw=1.2,
            label=f"pooled fit; slope p = {reg.pooled.p_of('speed_mph'):.2g}",
        )
    if reg.pooled_setting is not None:
        ps = reg.pooled_setting
        ax.plot(
            [],
            [],
            " ",
            label=(
                f"with an on-street term: speed p = {ps.p_of('speed_mph'):.2g}, "
                f"on-street p = {ps.p_of('on_street'):.2g}"
            ),
        )
    ax.set_xlabel("driving speed of the segment (mph, mean while moving)")
    ax.set_ylabel("error rate of the segment (%)\n(Type I + Type II errors / stalls judged)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("Detection error rate against speed, test segments (cf. the paper's Fig. 8)")
    return save(fig, path)
