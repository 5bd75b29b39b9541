"""A picture of a trip (`parkagent plot`): why each stall was judged as it was.

One panel per segment (a long one is cut into strips), drawn in the segment's own path
frame, so that a row of stalls runs left to right whatever the street's bearing: the
radar points, the clusters, the free gaps the SVM margins bound, the stalls coloured by
the judged state, and, where the trip has a truth.json, the wrong judgements marked.

The detector registers the map to the detections (it takes the GPS bias out), so its
clusters and gaps are in the map's frame; the points are drawn moved by the same
registration, so that they lie where the detector saw them against the map.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.car.detect.pathframe import PathFrame
from agent.car.points import Segment
from agent.car.radar.detections import DYNPROP_CROSSING_MOVING, DYNPROP_MOVING, DYNPROP_ONCOMING
from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.lab.truth import load_truth
from agent.model.atomic import atomic_output
from agent.model.errors import InputError, SkipCounter
from agent.model.messages import read_occupancy_messages
from agent.model.stallmap import load_stall_map

STRIP_M = 90.0  # along-path length of one strip of a long segment
MAX_PANELS = 10
DPI = 110
COLOR = {
    "occupied": "#f4a582",
    "free": "#92c5de",
    "unobserved": "#ffffff",
    "type1": "#b2182b",
    "type2": "#2166ac",
    "gap": "#1a9850",
    "path": "#4d4d4d",
}


@dataclass
class PanelData:
    """What one segment shows: its points and what was judged from them (UTM m)."""

    title: str
    segment: Segment
    judged: dict[str, bool] = field(default_factory=dict)  # stall id -> occupied
    clusters: list[tuple[tuple[float, float], int]] = field(default_factory=list)
    gaps: list[tuple[tuple[float, float], tuple[float, float], int]] = field(default_factory=list)
    shift_along_m: float = 0.0  # the detector's registration (the GPS bias taken out)
    shift_left_m: float = 0.0


def panel_from_result(title: str, segment: Segment, result) -> PanelData:
    reg = result.diagnostics.get("registration", {}) if result is not None else {}
    return PanelData(
        title=title,
        segment=segment,
        judged={s.id: bool(s.occupied) for s in result.stalls} if result is not None else {},
        clusters=[(c.center_xy, c.points) for c in result.clusters] if result is not None else [],
        gaps=[(g.start_xy, g.end_xy, g.free_spaces) for g in result.gaps]
        if result is not None
        else [],
        shift_along_m=float(reg.get("shift_along_m", 0.0)),
        shift_left_m=float(reg.get("shift_left_m", 0.0)),
    )


def panel_from_message(
    title: str, segment: Segment, msg: dict, projection, result=None
) -> PanelData:
    """A message's judgement (what was sent) over the replayed segment's points."""

    def utm(lonlat) -> tuple[float, float]:
        x, y = projection.forward(float(lonlat[1]), float(lonlat[0]))
        return float(x), float(y)

    p = panel_from_result(title, segment, result)
    p.judged = {str(s["id"]): bool(s["occupied"]) for s in msg.get("stalls", [])}
    p.clusters = [(utm(c["center"]), int(c.get("points", 0))) for c in msg.get("clusters", [])]
    p.gaps = [
        (utm(g["start"]), utm(g["end"]), int(g.get("free_spaces", 0))) for g in msg.get("gaps", [])
    ]
    return p


def _moving(points) -> np.ndarray:
    dyn = np.isin(points.dyn_prop, (DYNPROP_MOVING, DYNPROP_ONCOMING, DYNPROP_CROSSING_MOVING))
    gs = points.ground_speed_mps
    return dyn | (np.isfinite(gs) & (gs > 1.0))


def draw(
    panels: list[PanelData],
    stall_map,
    truth,
    path: Path,
    title: str,
) -> Path:
    """Draws the panels into a PNG at ``path``."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    frames = [
        (p, PathFrame.from_poses(p.segment.poses)) for p in panels if len(p.segment.poses) >= 2
    ]
    strip_m = strip_length([f.length_m for _, f in frames])
    strips = []  # (panel, frame, s0, s1, strips of the panel)
    for p, frame in frames:
        # Every strip shows strip_m metres at the same scale; the last one may end early.
        n = max(1, int(np.ceil(frame.length_m / strip_m - 0.02)))
        for k in range(n):
            strips.append((p, frame, k * strip_m, (k + 1) * strip_m, n))
    truncated = len(strips) > MAX_PANELS
    strips = strips[:MAX_PANELS]
    if not strips:
        fig = Figure(figsize=(8, 3))
        ax = fig.subplots()
        ax.text(0.5, 0.5, "no segment with a GPS track", ha="center", va="center")
        ax.set_axis_off()
        _save(fig, path)
        return path

    # Stalls in each strip's frame, the lateral extent of a panel from what it shows.
    heights = []
    prepared = []
    for p, frame, a, b, n in strips:
        pts = p.segment.points
        s, left = frame.project(pts.x_m, pts.y_m)
        s = s - p.shift_along_m
        left = left - p.shift_left_m
        keep = (s >= a - 2) & (s <= b + 2) & (np.abs(left) <= 14)
        stalls = []
        if stall_map is not None and len(stall_map):
            cs, cl = frame.project(stall_map.centers_m[:, 0], stall_map.centers_m[:, 1])
            for i in np.flatnonzero((cs >= a - 3) & (cs <= b + 3) & (np.abs(cl) <= 16)):
                poly = np.asarray(stall_map.polygons_m[i], float)
                ps, pl = frame.project(poly[:, 0], poly[:, 1])
                stalls.append((stall_map.ids[i], np.column_stack([ps, pl])))
        # How far across to show: the stalls, the clusters and the gaps (what was judged),
        # and the path; stray returns out to the radars' 10 m range are clipped. Without a
        # map, the bulk of the points.
        lat = [q[:, 1] for _, q in stalls] + [np.array([-2.5, 2.5])]
        for xy, _ in p.clusters:
            lat.append(frame.project(np.array([xy[0]]), np.array([xy[1]]))[1])
        for g0, g1, _ in p.gaps:
            lat.append(frame.project(np.array([g0[0], g1[0]]), np.array([g0[1], g1[1]]))[1])
        if not stalls and keep.sum() >= 20:
            lat.append(np.percentile(left[keep], [2, 98]))
        lat = np.concatenate(lat)
        lo, hi = max(float(lat.min()), -14.0) - 1.5, min(float(lat.max()), 14.0) + 1.5
        prepared.append(
            (p, frame, a, b, n, s[keep], left[keep], _moving(pts)[keep], stalls, lo, hi)
        )
        heights.append(hi - lo)
    width_in = 14.0
    scale = (width_in - 1.2) / strip_m  # inches per metre, the same in every panel
    fig_h = sum(h * scale + 0.75 for h in heights) + 1.3
    fig = Figure(figsize=(width_in, fig_h), layout="constrained")
    axes = np.atleast_1d(
        fig.subplots(len(prepared), 1, height_ratios=[h * scale + 0.75 for h in heights])
    )
    fig.suptitle(title, fontsize=11)
    n_type1 = n_type2 = 0
    for ax, (p, frame, a, b, n, s, left, moving, stalls, lo, hi) in zip(
        axes, prepared, strict=True
    ):
        for sid, q in stalls:
            state = p.judged.get(sid)
            fc = COLOR["unobserved"] if state is None else COLOR["occupied" if state else "free"]
            ax.add_patch(Polygon(q, closed=True, fc=fc, ec="0.55", lw=0.6, zorder=1))
            if state is not None and truth is not None:
                occ = truth.occupied_at(sid, p.segment.t_start, p.segment.t_end)
                if occ is not None and occ != state:
                    kind = "type1" if occ else "type2"
                    n_type1 += kind == "type1"
                    n_type2 += kind == "type2"
                    ax.add_patch(
                        Polygon(q, closed=True, fill=False, ec=COLOR[kind], lw=2.4, zorder=5)
                    )
                    cx, cy = q.mean(axis=0)
                    ax.text(
                        cx,
                        cy,
                        "I" if occ else "II",
                        color=COLOR[kind],
                        ha="center",
                        va="center",
                        fontsize=9,
                        fontweight="bold",
                        zorder=6,
                        clip_on=True,
                    )
        ax.scatter(s[moving], left[moving], s=2, color="#fdb863", linewidths=0, zorder=2)
        ax.scatter(s[~moving], left[~moving], s=2, color="0.25", linewidths=0, zorder=3)
        # the probe's path (the frame's own line) and its direction
        ax.plot([a, min(b, frame.length_m)], [0, 0], color=COLOR["path"], lw=1.0, ls="--", zorder=2)
        ax.annotate(
            "",
            xy=(a + 6, 0),
            xytext=(a + 1, 0),
            arrowprops={"arrowstyle": "->", "color": COLOR["path"], "lw": 1.2},
        )
        for gxy0, gxy1, free in p.gaps:
            gs, gl = frame.project(np.array([gxy0[0], gxy1[0]]), np.array([gxy0[1], gxy1[1]]))
            if max(gs) < a - 5 or min(gs) > b + 5:
                continue
            ax.plot(gs, gl, color=COLOR["gap"], lw=3.0, solid_capstyle="butt", zorder=4)
            for x0, y0 in zip(gs, gl, strict=True):  # the margin lines, across the row
                ax.plot([x0, x0], [y0 - 0.9, y0 + 0.9], color=COLOR["gap"], lw=1.2, zorder=4)
            if free:
                ax.text(
                    float(np.mean(gs)),
                    float(np.mean(gl)) + 1.1 * np.sign(np.mean(gl) or 1),
                    f"{free} free",
                    color=COLOR["gap"],
                    ha="center",
                    va="center",
                    fontsize=7,
                    zorder=6,
                    clip_on=True,
                )
        if p.clusters:
            c = np.array([xy for xy, _ in p.clusters], float)
            cs, cl = frame.project(c[:, 0], c[:, 1])
            inside = (cs >= a - 2) & (cs <= b + 2)
            ax.scatter(cs[inside], cl[inside], marker="x", s=45, c="k", linewidths=1.6, zorder=7)
        part = f" (part {int(round(a / strip_m)) + 1} of {n})" if n > 1 else ""
        ax.set_title(f"{p.title}{part}", fontsize=9.5, loc="left")
        ax.set_xlim(a - 2, b + 2)
        ax.set_ylim(lo, hi)
        ax.set_aspect("equal")
        ax.set_ylabel("left of path (m)")
        ax.grid(alpha=0.2)
    axes[-1].set_xlabel("along the probe's path (m)")
    handles = [
        Patch(fc=COLOR["occupied"], ec="0.55", label="stall judged occupied"),
        Patch(fc=COLOR["free"], ec="0.55", label="stall judged free"),
        Patch(fc=COLOR["unobserved"], ec="0.55", label="stall not observed"),
        Line2D([], [], marker="o", ls="", color="0.25", ms=3, label="radar point, stationary"),
        Line2D([], [], marker="o", ls="", color="#fdb863", ms=3, label="radar point, moving"),
        Line2D([], [], marker="x", ls="", color="k", ms=7, mew=1.6, label="cluster centre"),
        Line2D([], [], color=COLOR["gap"], lw=3, label="free gap between SVM margins"),
        Line2D([], [], color=COLOR["path"], lw=1, ls="--", label="probe's path"),
    ]
    if truth is not None:
        handles += [
            Patch(
                fill=False,
                ec=COLOR["type1"],
                lw=2.4,
                label=f"Type I: occupied, judged free ({n_type1})",
            ),
            Patch(
                fill=False,
                ec=COLOR["type2"],
                lw=2.4,
                label=f"Type II: free, judged occupied ({n_type2})",
            ),
        ]
    fig.legend(handles=handles, loc="outside lower center", ncol=5, fontsize=8, frameon=False)
    if truncated:
        fig.text(
            0.99, 0.005, f"first {MAX_PANELS} strips only", ha="right", fontsize=7, color="0.4"
        )
    path = Path(path)
    _save(fig, path)
    return path


def _save(fig, path: Path) -> None:
    """Written under a temporary name and renamed when complete: a failed plot leaves an
    older picture as it was."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_output(path) as f:
        fig.savefig(f, dpi=DPI, format=fmt)


def strip_length(lengths_m: list[float]) -> float:
    """The along-path length of a strip: at most STRIP_M, and such that the strips the
    segments are cut into waste the least empty width (a 127 m pass in two strips of 64 m
    rather than one of 90 m and one nearly empty)."""
    if not lengths_m:
        return STRIP_M
    longest = max(lengths_m)
    if longest <= STRIP_M:
        return max(longest, 20.0)
    best, best_total = STRIP_M, np.inf
    for c in np.arange(50.0, STRIP_M + 0.1, 1.0):
        total = sum(np.ceil(length / c - 0.02) * c for length in lengths_m)
        if total < best_total - 1e-6:
            best, best_total = float(c), total
    return best


def _segment_title(i: int, seg: Segment, judged: dict[str, bool]) -> str:
    n_occ = sum(judged.values())
    return (
        f"segment {i + 1}: {seg.t_end - seg.t_start:.0f} s, {len(seg.points)} points, "
        f"{len(judged)} stalls observed ({n_occ} occupied, {len(judged) - n_occ} free)"
    )


def plot_trip_results(trip, path: Path, params=None) -> Path:
    """The picture of a study trip (agent.lab.study.data.StudyTrip), re-detected with
    ``params`` when given."""
    panels = []
    for rec in trip.segments:
        res = trip.detect(rec, params) if params is not None else rec.result
        judged = {s.id: bool(s.occupied) for s in res.stalls}
        panels.append(
            panel_from_result(_segment_title(rec.index, rec.segment, judged), rec.segment, res)
        )
    panels = _useful(panels)
    return draw(panels, trip.stall_map, trip.truth, Path(path), f"Trip {trip.name}")


def _useful(panels: list[PanelData]) -> list[PanelData]:
    """The segments that judged stalls (a U-turn between two rows judges none); without
    any (no map), those with points; a trip of nothing keeps them all."""
    keep = [p for p in panels if p.judged]
    return keep or [p for p in panels if len(p.segment.points) >= 50] or panels


def _match_message(seg: Segment, messages: list[dict]) -> dict | None:
    """The message whose time span overlaps the segment's the most."""
    best, best_ov = None, 0.0
    for m in messages:
        s = m.get("segment", {})
        ov = min(seg.t_end, float(s.get("t_end", 0))) - max(seg.t_start, float(s.get("t_start", 0)))
        if ov > best_ov:
            best, best_ov = m, ov
    return best


def plot_trip(
    trip_dir: str | Path,
    out: str | Path,
    messages_path: str | Path | None = None,
    detect_params=None,
    segment: int | None = None,
) -> tuple[Path, dict]:
    """Replays the trip (for its points, and its judgements unless messages are given) and
    draws it (only the ``segment``-th segment, counted from 1, when given). Returns the
    PNG's path and a summary."""
    files = find_trip(trip_dir)
    messages = read_occupancy_messages(messages_path) if messages_path is not None else None
    rr = replay_trip(files, keep_results=True, detect_params=detect_params)
    pipe = rr.pipeline
    proj = pipe.front.projection
    stall_map = None
    if files.map is not None and proj is not None:
        stall_map = load_stall_map(files.map, SkipCounter()).to_utm(proj)
    truth = load_truth(files.truth) if files.truth is not None else None
    panels = []
    if segment is not None and not 1 <= segment <= len(pipe.results):
        raise InputError(
            files.radar, f"no segment {segment}: the trip has {len(pipe.results)} segments"
        )
    for i, (seg, res, _msg) in enumerate(pipe.results):
        if segment is not None and i != segment - 1:
            continue
        if messages is not None:
            m = _match_message(seg, messages)
            if m is None:
                continue
            judged = {str(s["id"]): bool(s["occupied"]) for s in m.get("stalls", [])}
            panels.append(panel_from_message(_segment_title(i, seg, judged), seg, m, proj, res))
        else:
            judged = {s.id: bool(s.occupied) for s in res.stalls}
            panels.append(panel_from_result(_segment_title(i, seg, judged), seg, res))
    if segment is None:
        panels = _useful(panels)
    src = f"messages {Path(messages_path).name}" if messages_path is not None else "replayed"
    path = draw(panels, stall_map, truth, Path(out), f"Trip {files.name} ({src})")
    return path, {"segments": len(panels), "points": rr.projected, "truth": truth is not None}
