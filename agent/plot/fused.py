"""A picture of the fused map (`parkagent plot --fused map.geojson`): the page's, as a PNG.

Reads the fusion service's GeoJSON (its ``--geojson`` file or ``/map.geojson``, see
``agent.fusion.geojson``) and draws what the map page shows: each stall's outline filled
with its P(occupied) on the page's diverging scale and faded by the age of its last
observation (``agent.fusion.mapview``: the same tables), stalls never observed faint and
dashed, the map's aisles and curbs, the legend, and the counts per lot or street.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from agent.errors import InputError
from agent.fusion.geojson import SCHEMA
from agent.fusion.mapview import (
    AGE_LABELS,
    AGE_OPACITY,
    P_COLOURS,
    P_EDGES,
    UNSEEN_OPACITY,
    colour_class,
    count_by_group,
    groups_code,
    opacity,
    to_local,
)

DPI = 110
WIDTH_IN = 11.0
MAX_MAP_HEIGHT_IN = 11.0


def load_fused(path: str | Path) -> dict:
    """The fused map document; InputError for a file that is not one."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {getattr(e, 'strerror', None) or e}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(path, f"not JSON: {e.msg} (column {e.colno})", line=e.lineno) from None
    except RecursionError:
        raise InputError(path, "not JSON: nested too deep") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise InputError(
            path, f"not a fused map ({SCHEMA}: parkagent fuse --geojson, or /map.geojson)"
        )
    if not isinstance(doc.get("features"), list):
        raise InputError(path, "a FeatureCollection needs a 'features' list")
    return doc


def _num(v) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def _stalls(doc: dict) -> tuple[list[dict], list[np.ndarray], int]:
    """(the properties of the stalls with an outline, their rings (lon, lat), the number
    of stalls without one: reported but not in the map)."""
    props, rings, without = [], [], 0
    for f in doc["features"]:
        if not isinstance(f, dict) or not isinstance(f.get("properties"), dict):
            continue
        geom = f.get("geometry")
        try:
            ring = np.asarray(geom["coordinates"][0], dtype=float)[:, :2]
        except (TypeError, KeyError, IndexError, ValueError):
            without += 1
            continue
        if not isinstance(geom, dict) or geom.get("type") != "Polygon" or len(ring) < 3:
            without += 1
            continue
        if not np.isfinite(ring).all():
            without += 1
            continue
        props.append(f["properties"])
        rings.append(ring)
    return props, rings, without


def _lines(doc: dict) -> list[tuple[str, np.ndarray]]:
    out = []
    for f in doc.get("lines") or []:
        try:
            kind = f["properties"]["kind"]
            xy = np.asarray(f["geometry"]["coordinates"], dtype=float)[:, :2]
        except (TypeError, KeyError, IndexError, ValueError):
            continue
        if len(xy) >= 2 and np.isfinite(xy).all():
            out.append((str(kind), xy))
    return out


def plot_fused(src: str | Path, out: str | Path) -> dict:
    """Draws the fused map in ``src`` into the PNG ``out``; returns what was drawn."""
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch, Polygon

    doc = load_fused(src)
    props, rings, not_in_map = _stalls(doc)
    lines = _lines(doc)
    out = Path(out)
    p = np.array([_num(pr.get("p_occupied")) for pr in props])
    p = np.where(np.isfinite(p), np.clip(p, 0.0, 1.0), 0.5)
    age = np.array(
        [_num(pr.get("age_s")) if pr.get("last_seen") is not None else math.nan for pr in props]
    )
    seen = ~np.isnan(age)
    groups = [str(pr.get("group") or "-") for pr in props]
    names, code = groups_code(groups)
    counts = count_by_group(names, code, p, seen)

    pts = np.vstack(rings + [xy for _, xy in lines]) if rings or lines else np.zeros((1, 2))
    origin = (
        float(pts[:, 0].min() + pts[:, 0].max()) / 2,
        float(pts[:, 1].min() + pts[:, 1].max()) / 2,
    )
    rings_m = [to_local(r, origin) for r in rings]
    lines_m = [(k, to_local(xy, origin)) for k, xy in lines]
    allm = to_local(pts, origin)
    (x0, y0), (x1, y1) = allm.min(axis=0), allm.max(axis=0)
    pad = max(x1 - x0, y1 - y0, 10.0) * 0.04 + 2.0
    w_m, h_m = x1 - x0 + 2 * pad, y1 - y0 + 2 * pad
    map_h = min(max(WIDTH_IN * h_m / w_m, 3.0), MAX_MAP_HEIGHT_IN)
    table_h = 0.9 + 0.24 * (len(names) + 2)
    fig = Figure(figsize=(WIDTH_IN, map_h + table_h + 0.6))
    ax = fig.add_axes(
        (0.07, (table_h + 0.1) / fig.get_figheight(), 0.8, map_h / fig.get_figheight())
    )
    ax.set_facecolor("#eceef1")
    for kind, xy in lines_m:
        if kind == "aisle":
            ax.plot(xy[:, 0], xy[:, 1], color="#cfd3d8", lw=6, solid_capstyle="round", zorder=1)
        else:
            ax.plot(xy[:, 0], xy[:, 1], color="#6b7078", lw=1.2, zorder=2)
    fills = colour_class(p)
    alphas = opacity(age)
    for ring, k, a, s in zip(rings_m, fills, alphas, seen, strict=True):
        face = (*_rgb(P_COLOURS[k]), float(a))
        dash = "-" if s else (0, (3, 2))
        ax.add_patch(Polygon(ring, closed=True, facecolor=face, edgecolor="none", zorder=3))
        ax.add_patch(
            Polygon(ring, closed=True, fill=False, edgecolor="#3b3b3b", lw=0.5, ls=dash, zorder=4)
        )
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("m east")
    ax.set_ylabel("m north")
    t_utc = doc.get("t_utc") or "?"
    observed = int(seen.sum())
    ax.set_title(
        f"Fused parking map at {t_utc}: {len(rings)} stalls, {observed} observed"
        + (f" ({not_in_map} reported stalls not in the map)" if not_in_map else ""),
        fontsize=11,
    )
    # the legend: the P(occupied) classes and the fades by age
    cax = fig.add_axes(
        (
            0.89,
            (table_h + 0.1) / fig.get_figheight() + 0.05,
            0.02,
            map_h / fig.get_figheight() * 0.8,
        )
    )
    from matplotlib.cm import ScalarMappable

    bounds = [0.0, *P_EDGES, 1.0]
    mappable = ScalarMappable(BoundaryNorm(bounds, len(P_COLOURS)), ListedColormap(P_COLOURS))
    cb = fig.colorbar(mappable, cax=cax, ticks=[0.0, 0.5, 1.0])
    cb.ax.set_yticklabels(["0 free", "0.5", "1 occupied"])
    cax.set_title("P(occupied)", fontsize=9, loc="left")
    handles = [
        Patch(facecolor=(*_rgb(P_COLOURS[8]), op), edgecolor="#3b3b3b", label=lab)
        for op, lab in zip(AGE_OPACITY, AGE_LABELS, strict=True)
    ]
    handles.append(
        Patch(
            facecolor=(*_rgb(P_COLOURS[8]), UNSEEN_OPACITY),
            edgecolor="#3b3b3b",
            linestyle="--",
            label="never",
        )
    )
    tax = fig.add_axes((0.03, 0.02, 0.94, (table_h - 0.1) / fig.get_figheight()))
    tax.set_axis_off()
    tax.legend(
        handles=handles,
        title="last seen",
        loc="upper right",
        ncol=2,
        fontsize=8,
        title_fontsize=9,
        frameon=False,
    )
    header = ["lot / street", "free", "occupied", "unseen", "expected free", "stalls"]
    cells = [
        [
            c["group"],
            c["free"],
            c["occupied"],
            c["unseen"],
            f"{c['expected_free']:.1f}",
            c["stalls"],
        ]
        for c in [*counts["groups"], counts["total"]]
    ]
    table = tax.table(
        cellText=cells,
        colLabels=header,
        loc="upper left",
        cellLoc="right",
        colLoc="right",
        bbox=(0.0, 0.0, 0.7, 1.0),
    )
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    for (r, c), cell in table.get_celld().items():
        cell.set_edgecolor("#d9d9d9")
        cell.visible_edges = "B"
        if c == 0:
            cell.get_text().set_horizontalalignment("left")
        if r == 0 or r == len(cells):
            cell.get_text().set_fontweight("bold")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    return {
        "stalls": len(rings),
        "observed": observed,
        "groups": len(names),
        "not_in_map": not_in_map,
        "lines": len(lines),
        "counts": counts,
    }


def _rgb(hex_colour: str) -> tuple[float, float, float]:
    return tuple(int(hex_colour[k : k + 2], 16) / 255.0 for k in (1, 3, 5))
