"""The bench's trips: the shipped ones, and simulated ones kept in a cache directory.

A simulated trip is written by ``parkagent simulate`` in a child process (a 60-minute trip
takes ~20 s and several hundred MB to simulate; the bench's own process stays small) and
kept under the work directory, keyed by the scene, its options and a hash of the
simulator's sources and the DBC, so that a changed simulator never reuses a stale trip.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

_REPO = Path(__file__).resolve().parents[3]
SHIPPED = _REPO / "replay_logs"


@dataclass(frozen=True)
class SimSpec:
    scene: str
    seed: int = 1
    duration_s: float | None = None
    speed_mph: float | None = None
    back_rows: bool = False
    stalls: int | None = None
    label: str = ""
    vehicle: str | None = None  # a vehicle file: the trip in its radar's format

    def argv(self) -> list[str]:
        a = [self.scene, "--seed", str(self.seed), "--quiet"]
        if self.duration_s is not None:
            a += ["--duration", f"{self.duration_s:g}"]
        if self.speed_mph is not None:
            a += ["--speed-mph", f"{self.speed_mph:g}"]
        if self.stalls is not None:
            a += ["--stalls", str(self.stalls)]
        if self.back_rows:
            a.append("--back-rows")
        if self.vehicle is not None:
            a += ["--vehicle", self.vehicle]
        return a


def default_work_dir() -> Path:
    env = os.environ.get("PARKAGENT_BENCH_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "parkagent" / "bench"


def shipped_trips() -> list[Path]:
    if not SHIPPED.is_dir():
        return []
    return sorted(d for d in SHIPPED.iterdir() if (d / "vehicle.toml").is_file())


def _sources_hash() -> str:
    h = hashlib.sha256()
    for p in sorted((_REPO / "agent" / "lab" / "sim").glob("*.py")) + sorted(
        (_REPO / "dbc").glob("*")
    ):
        if p.is_file():
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def simulated_trip(spec: SimSpec, work_dir: Path) -> Path:
    """The trip directory for ``spec``, simulated now unless the cache has it."""
    extra = Path(spec.vehicle).read_text() if spec.vehicle else ""
    key = hashlib.sha256((repr(spec.argv()) + _sources_hash() + extra).encode()).hexdigest()[:12]
    name = f"{spec.scene}{('-' + spec.label) if spec.label else ''}-{key}"
    out = Path(work_dir) / name
    if (out / "simulation.json").is_file():
        return out
    tmp = Path(work_dir) / (name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(_REPO), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])]
    )
    cmd = [sys.executable, "-m", "agent.cli.main", "simulate", *spec.argv(), "--out", str(tmp)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=str(_REPO))
    if done.returncode != 0 or not (tmp / "simulation.json").is_file():
        msg = (done.stderr or done.stdout).strip().splitlines()
        raise RuntimeError(f"simulate {' '.join(spec.argv())}: {msg[-1] if msg else 'failed'}")
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


DENSE_MAP_STALLS = 20_000
DENSE_PASSED = 2_000  # stalls the dense trip passes (issue 14)
DENSE_QUICK_PASSED = 40  # --quick: one aisle through both blocks, ~40 s of driving


def dense_trip(
    work_dir: Path, passed: int = DENSE_PASSED, stalls: int = DENSE_MAP_STALLS, seed: int = 3
) -> Path:
    """Issue 14's dense trip: the simulator's dense lot (agent.lab.sim.scenes.build_dense: a
    serpentine through every aisle, ``passed`` stalls, 30-60 objects a sensor cycle), its map
    padded to ``stalls`` stalls with a town's worth of mapped rows that the trip never passes
    (the map's index is what they load)."""
    base = simulated_trip(
        SimSpec("dense", seed=seed, stalls=passed, label=f"passed{passed}"), work_dir
    )
    out = Path(work_dir) / f"{base.name}-map{stalls}"
    if (out / "map.geojson").is_file():
        return out
    tmp = Path(work_dir) / (out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for f in base.iterdir():
        if f.name != "map.geojson" and f.is_file():
            os.link(f, tmp / f.name)
    fc = json.loads((base / "map.geojson").read_text())
    fc["features"] += _padding_stalls(fc["features"], stalls - len(fc["features"]))
    (tmp / "map.geojson").write_text(json.dumps(fc))
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


def dense_figures(trip: Path) -> dict:
    """What makes the trip dense, from its simulation.json and map: driving time, stalls
    passed, stalls in the map, objects per sensor cycle (mean, p5, p50, p95, max)."""
    meta = json.loads((Path(trip) / "simulation.json").read_text())
    fc = json.loads((Path(trip) / "map.geojson").read_text())
    c = meta["counts"]
    return {
        "driving_s": meta["driving_s"],
        "stalls_passed": c["stalls_passed"],
        "map_stalls": len(fc["features"]),
        "objects_per_cycle": c.get("objects_per_cycle", {}),
        "cycles": c["radar_cycles"],
        "can_frames": c["can_frames"],
    }


def _padding_stalls(features: list[dict], n: int) -> list[dict]:
    """``n`` perpendicular stalls (2.7 x 5.5 m) in rows of 50 on a grid 300 m to 3 km from
    the mapped ones, double rows 20 m apart: mapped, never passed."""
    lon0 = min(c[0] for f in features for c in f["geometry"]["coordinates"][0])
    lat0 = min(c[1] for f in features for c in f["geometry"]["coordinates"][0])
    m_lat = 1.0 / 111_320.0  # degrees per metre
    m_lon = m_lat / math.cos(math.radians(lat0))
    out = []
    for i in range(max(n, 0)):
        row, k = divmod(i, 50)
        x0 = k * 2.7 + (row % 20) * 150.0  # 20 rows of blocks eastwards...
        y0 = -300.0 - (row // 20) * 20.0  # ...then the next band southwards
        ring = [(x0, y0), (x0 + 2.7, y0), (x0 + 2.7, y0 + 5.5), (x0, y0 + 5.5), (x0, y0)]
        coords = [[round(lon0 + x * m_lon, 9), round(lat0 + y * m_lat, 9)] for x, y in ring]
        out.append(
            {
                "type": "Feature",
                "properties": {"id": f"X-{i + 1:05d}", "kind": "perpendicular"},
                "geometry": {"type": "Polygon", "coordinates": [coords]},
            }
        )
    return out
