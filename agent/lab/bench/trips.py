"""The bench's trips: the shipped ones, and simulated ones kept in a cache directory.

A simulated trip is written by ``parkagent simulate`` in a child process (a 60-minute trip
takes ~20 s and several hundred MB to simulate; the bench's own process stays small) and
kept under the work directory, keyed by the scene, its options and a hash of the
simulator's sources and the DBC, so that a changed simulator never reuses a stale trip.
"""

from __future__ import annotations

import hashlib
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
    for p in sorted((_REPO / "agent" / "sim").glob("*.py")) + sorted((_REPO / "dbc").glob("*")):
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
