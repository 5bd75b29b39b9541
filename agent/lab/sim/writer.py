"""Writes a simulated trip directory (docs/formats.md §3 (trip directory)) and nothing else.

radar.log (candump -L), gps.nmea (host-time prefixed lines), vehicle.toml, map.geojson,
truth.json (with the "passed" extension), and simulation.json: how the trip was made (the
scene, the seed, the resolved parameters), so that a person can tell it is simulated and
reproduce it.
"""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import numpy as np

from agent.car.io.candump import write_candump
from agent.lab.sim.canbus import Frames
from agent.model.stallmap import StallMap, write_stall_map
from agent.model.vehicle import vehicle_to_toml

FILES = ("radar.log", "gps.nmea", "vehicle.toml", "map.geojson", "truth.json", "simulation.json")


def write_radar_log(path: Path, frames: Frames) -> int:
    """The frames as candump -L, each on its own bus's interface name."""
    return write_candump(
        path, frames.t, frames.can_id, frames.data, dlc=frames.dlc, iface=frames.iface(),
        fd=frames.fd,
    )  # fmt: skip


def copy_vehicle_file(vehicle_file: Path, out_dir: Path) -> None:
    """vehicle.toml as the file is, and the DBC it names where it will look for it (the
    name relative to the vehicle file; an absolute one stays where it is)."""
    text = Path(vehicle_file).read_text(encoding="utf-8")
    (out_dir / "vehicle.toml").write_text(text, encoding="utf-8")
    dbc = tomllib.loads(text).get("radar", {}).get("dbc")
    if isinstance(dbc, str) and not Path(dbc).is_absolute():
        src = Path(vehicle_file).parent / dbc
        dst = out_dir / dbc
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)


def write_nmea(path: Path, lines: list[str]) -> int:
    # NMEA 0183 ends sentences with CR LF; a log written by a host keeps one line per
    # sentence with a plain newline, as gpsd's and the corpus's logs do.
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return len(lines)


def stall_map_geojson(scene) -> dict:
    """The stalls as GeoJSON Polygons in (lon, lat), closed rings, counter-clockwise."""
    feats = []
    for st in scene.stalls:
        ring = np.vstack([st.polygon_m, st.polygon_m[:1]])
        lon, lat = scene.proj.inverse(ring[:, 0], ring[:, 1])
        coords = [[round(float(a), 8), round(float(b), 8)] for a, b in zip(lon, lat, strict=True)]
        feats.append(
            {
                "type": "Feature",
                "properties": {"id": st.id, "kind": st.kind},
                "geometry": {"type": "Polygon", "coordinates": [coords]},
            }
        )
    return {"type": "FeatureCollection", "features": feats}


def write_map(path: Path, scene) -> None:
    # the detection helper's writer: one GeoJSON dialect in the repo
    polys = []
    for st in scene.stalls:
        lon, lat = scene.proj.inverse(st.polygon_m[:, 0], st.polygon_m[:, 1])
        polys.append(np.stack([lon, lat], -1))
    write_stall_map(
        path, StallMap([s.id for s in scene.stalls], [s.kind for s in scene.stalls], polys)
    )


def truth_doc(scene, passed: list[str]) -> dict:
    """docs/formats.md §7 (truth). A stall that changes during the trip gets its occupied
    intervals (clipped to the trip) and, in "stalls", the state it had for most of it.
    Which stalls a vehicle occupies (a motorcycle; a car over a line; a van reaching into
    the next stall) is agent.lab.sim.stall_truth's rule, applied when the scene was built."""
    t0, t1 = scene.trajectory.t_start, scene.trajectory.t_end
    stalls, intervals = [], []
    for st in scene.stalls:
        spans = [(max(a, t0), min(b, t1)) for a, b in st.occupied if b > t0 and a < t1]
        occ_time = sum(b - a for a, b in spans)
        changes = bool(spans) and not (len(spans) == 1 and spans[0] == (t0, t1))
        stalls.append({"id": st.id, "occupied": bool(occ_time >= 0.5 * (t1 - t0))})
        if changes:
            intervals.append(
                {"id": st.id, "occupied": [[round(a, 3), round(b, 3)] for a, b in spans]}
            )
    doc: dict = {"stalls": stalls}
    if intervals:
        doc["intervals"] = intervals
    doc["passed"] = list(passed)
    return doc


def write_truth(path: Path, scene, passed: list[str]) -> None:
    path.write_text(json.dumps(truth_doc(scene, passed), indent=1) + "\n", encoding="utf-8")


def write_trip(
    out_dir: Path,
    scene,
    frames: Frames,
    gps_lines: list[str],
    passed: list[str],
    meta: dict,
    vehicle_file: Path | None = None,
) -> dict[str, int]:
    """Writes the trip; returns the size in bytes of each file written. ``vehicle_file``:
    the vehicle file to copy as vehicle.toml (byte for byte), with the DBC it names."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_radar_log(out_dir / "radar.log", frames)
    write_nmea(out_dir / "gps.nmea", gps_lines)
    if vehicle_file is not None:
        copy_vehicle_file(vehicle_file, out_dir)
    else:
        (out_dir / "vehicle.toml").write_text(vehicle_to_toml(scene.vehicle), encoding="utf-8")
    write_map(out_dir / "map.geojson", scene)
    write_truth(out_dir / "truth.json", scene, passed)
    (out_dir / "simulation.json").write_text(
        json.dumps(meta, indent=1, sort_keys=True) + "\n", encoding="utf-8"
    )
    return {f: (out_dir / f).stat().st_size for f in FILES}
