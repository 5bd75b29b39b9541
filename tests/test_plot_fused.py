"""`parkagent plot --fused`: the fused map as a PNG, its stalls in the colours of their
beliefs, its counts per lot; bad input is exit 2 with the file named."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from agent.cli.main import main
from agent.errors import SkipCounter
from agent.fusion.belief import BeliefMap
from agent.fusion.calibration import calibration_from_counts
from agent.fusion.geojson import build_geojson, rows_from_beliefs, write_geojson
from agent.fusion.mapview import P_COLOURS, colour_class
from agent.io.stallmap import load_stall_map

REPO = Path(__file__).resolve().parents[1]
T = 1_715_695_200.0


@pytest.fixture(scope="module")
def lot():
    return load_stall_map(REPO / "replay_logs" / "lot" / "map.geojson", SkipCounter())


def fused_file(lot, path: Path, occupied: bool) -> tuple[Path, dict]:
    """Row A seen a minute ago, every stall in one state; row B never seen."""
    counts = {
        "perpendicular": {
            "occupied_observed": 99,
            "occupied_judged_free": 1,
            "free_observed": 99,
            "free_judged_occupied": 1,
        }
    }
    model_for = calibration_from_counts(counts, turnover_per_h=1.0).model_lookup(lot.kind_by_id())
    bm = BeliefMap(model_for)
    row_a = [s for s in lot.ids if s.startswith("A-")]
    bm.observe_message(
        {
            "segment": {"t_start": T - 90, "t_end": T - 60},
            "stalls": [{"id": s, "occupied": occupied} for s in row_a],
        }
    )
    doc = build_geojson(rows_from_beliefs(bm.beliefs), lot, model_for, T)
    write_geojson(path, doc)
    return path, doc


def pixels_of(png: Path, hex_colour: str) -> int:
    import matplotlib.image

    img = (matplotlib.image.imread(png)[:, :, :3] * 255).round().astype(int)
    rgb = [int(hex_colour[k : k + 2], 16) for k in (1, 3, 5)]
    return int(np.all(img == rgb, axis=2).sum())


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_plot_fused_draws_the_beliefs_and_counts(lot, tmp_path, capsys):
    pictures = {}
    for occupied in (True, False):
        src, doc = fused_file(lot, tmp_path / f"fused-{occupied}.geojson", occupied)
        out = tmp_path / f"fused-{occupied}.png"
        assert main(["plot", "--fused", str(src), "--out", str(out)]) == 0
        said = capsys.readouterr().out
        assert f"{out}: 45 stalls, 23 observed, 2 lots or streets" in said
        w, h = png_size(out)
        assert 800 <= w <= 2000 and 400 <= h <= 2000
        p = next(f["properties"]["p_occupied"] for f in doc["features"] if f["id"] == "A-001")
        pictures[occupied] = (out, P_COLOURS[int(colour_class(p))])
    (occ_png, red), (free_png, blue) = pictures[True], pictures[False]
    assert red in P_COLOURS[5:] and blue in P_COLOURS[:5]
    # the row's 23 stalls fill thousands of pixels with their class's colour; the legend's
    # colour bar holds a few hundred of each
    assert pixels_of(occ_png, red) > 3 * pixels_of(free_png, red) + 2000
    assert pixels_of(free_png, blue) > 3 * pixels_of(occ_png, blue) + 2000


def test_plot_fused_of_the_services_file_with_aisles(lot, tmp_path, capsys):
    src, doc = fused_file(lot, tmp_path / "fused.geojson", True)
    ring = lot.polygons_lonlat[0]
    doc["lines"] = [
        {
            "type": "Feature",
            "properties": {"kind": "aisle"},
            "geometry": {"type": "LineString", "coordinates": ring[:2].tolist()},
        }
    ]
    doc["features"].append(
        {"type": "Feature", "id": "X-1", "properties": {"id": "X-1"}, "geometry": None}
    )
    src.write_text(json.dumps(doc))
    out = tmp_path / "out.png"
    assert main(["plot", "--fused", str(src), "--out", str(out)]) == 0
    assert "1 not in the map" in capsys.readouterr().out
    assert out.stat().st_size > 20_000


@pytest.mark.parametrize(
    "text, why",
    [
        ("{not json", "fused.geojson:1: not JSON"),
        ('{"type": "FeatureCollection", "features": []}', "not a fused map"),
        ('{"schema": "parkagent.fusedmap/1", "features": 5}', "'features' list"),
    ],
)
def test_plot_fused_bad_input_is_exit_2(tmp_path, capsys, text, why):
    src = tmp_path / "fused.geojson"
    src.write_text(text)
    assert main(["plot", "--fused", str(src), "--out", str(tmp_path / "x.png")]) == 2
    assert why in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_plot_needs_a_trip_or_a_fused_map(tmp_path, capsys):
    assert main(["plot"]) == 2
    assert "TRIP_DIR, or --fused" in capsys.readouterr().err
    assert main(["plot", str(tmp_path), "--fused", str(tmp_path / "m.geojson")]) == 2
    assert main(["plot", "--fused", str(tmp_path / "missing.geojson")]) == 2
    assert "no such file" in capsys.readouterr().err
