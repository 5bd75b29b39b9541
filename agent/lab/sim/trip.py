"""One simulated trip from a scene name and a seed: the models run in order, the files written.

Every model draws from its own numpy Generator seeded from (seed, model), so the trip is
the same bytes for the same seed and options, and changing one model (say, the GPS
parameters) leaves the others' draws as they were.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from agent.car.radar.profile import CONTI, load_radars
from agent.lab.sim.canbus import BusParams, Frames, build_frames
from agent.lab.sim.encoders import vendor_frames
from agent.lab.sim.gps_model import GpsOutput, GpsParams, simulate_gps
from agent.lab.sim.radar_model import (
    RadarCycles,
    RadarParams,
    RadarReports,
    RadarSimulator,
    stalls_passed,
)
from agent.lab.sim.scenes import Scene, SceneOptions, build_scene
from agent.lab.sim.writer import write_trip
from agent.model.vehicle import SensorMount, VehicleConfig, load_vehicle


def _version() -> str:
    try:
        return importlib.metadata.version("parkagent")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


_STREAM = {"radar": 10, "bus": 11, "gps": 12, "clock": 13}


@dataclass
class SimResult:
    scene: Scene
    cycles: RadarCycles
    reports: RadarReports
    frames: Frames
    gps: GpsOutput
    passed: list[str]
    host_offset_s: float
    meta: dict = field(default_factory=dict)
    sizes: dict[str, int] = field(default_factory=dict)


def _rng(seed: int, stream: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), _STREAM[stream]])


def simulate(
    scene_name: str,
    opt: SceneOptions,
    radar: RadarParams | None = None,
    bus: BusParams | None = None,
    gps: GpsParams | None = None,
    sensors: tuple[SensorMount, ...] | None = None,
    vehicle: VehicleConfig | None = None,
) -> SimResult:
    """Runs the scene's models (no files). ``sensors``: another radar layout than the
    probe's six (agent.lab.sim.probe), written to the trip's vehicle.toml as well. ``vehicle``:
    another car altogether (a vehicle file's): its sensors, antenna and radar profile; the
    radar frames are then encoded in its profile's format (agent.lab.sim.encoders)."""
    bus = bus or BusParams()
    gps = gps or GpsParams()
    scene = build_scene(scene_name, opt)
    # the scene's own radar setting (the dense scene's), unless the caller gives one
    radar = radar or RadarParams(**scene.radar)
    if vehicle is not None:
        scene.vehicle = vehicle
    if sensors is not None:
        scene.vehicle = dataclasses.replace(scene.vehicle, sensors=tuple(sensors))
    traj = scene.trajectory
    # The host's clock runs a constant few tens of ms off UTC (NTP-less or badly synced).
    clk = _rng(opt.seed, "clock")
    host_offset = float(clk.choice([-1.0, 1.0]) * clk.uniform(0.015, 0.060))
    cycles, reports = RadarSimulator(scene, radar).run(_rng(opt.seed, "radar"))
    te = np.arange(traj.t_start, traj.t_end, 0.01)
    _, _, _, v, w = traj.at(te)
    if scene.vehicle.radar.name == CONTI:
        sensors_ = scene.vehicle.sensors
        named = all(sm.channel for sm in sensors_)
        frames = build_frames(
            cycles, reports, te, v, w, traj.t_start, traj.t_end, host_offset,
            _rng(opt.seed, "bus"), bus, dbc_path=scene.vehicle.radar.dbc,
            channel_of={sm.id: sm.channel for sm in sensors_} if named else None,
        )  # fmt: skip
    else:
        setup = load_radars(scene.vehicle.radar, scene.vehicle.sensors)
        frames = vendor_frames(
            scene.vehicle, setup, cycles, reports, host_offset, _rng(opt.seed, "bus"), bus
        )
    g = simulate_gps(
        traj,
        scene.vehicle.antenna_x_m,
        scene.vehicle.antenna_y_m,
        scene.proj,
        host_offset,
        _rng(opt.seed, "gps"),
        gps,
    )
    passed = stalls_passed(scene)
    n_occ = sum(1 for s in scene.stalls if s.occupied)
    meta = {
        "simulated": True,
        "generator": f"parkagent {_version()} (agent.lab.sim)",
        "scene": scene_name,
        "description": scene.description,
        "seed": opt.seed,
        "parameters": scene.params,
        "radar": asdict(radar),
        "radar_profile": scene.vehicle.radar.name,
        "bus": asdict(bus),
        "gps": asdict(gps),
        "utm_epsg": scene.proj.epsg,
        "host_clock_offset_s": round(host_offset, 6),
        "t_start_utc": traj.t_start,
        "t_end_utc": traj.t_end,
        "driving_s": round(traj.t_end - traj.t_start, 3),
        "path_m": round(traj.length_m, 2),
        "counts": {
            "stalls": len(scene.stalls),
            "stalls_occupied_at_some_time": n_occ,
            "stalls_passed": len(passed),
            "static_objects": len(scene.objects),
            "moving_objects": len(scene.movers),
            "radar_cycles": int(cycles.t_meas.size),
            "radar_objects": len(reports),
            "objects_per_cycle": _per_cycle(cycles.n_objects),
            "can_frames": len(frames),
            "gps_epochs": int(g.t_utc.size),
            "nmea_lines": len(g.lines),
            "nmea_lines_damaged": len(g.corrupted_lines),
        },
    }
    return SimResult(scene, cycles, reports, frames, g, passed, host_offset, meta)


def _per_cycle(n: np.ndarray) -> dict:
    """Objects a sensor reported per cycle: mean and percentiles over the cycles."""
    if n.size == 0:
        return {"mean": 0.0, "p5": 0, "p50": 0, "p95": 0, "max": 0}
    p5, p50, p95 = np.percentile(n, [5, 50, 95])
    return {
        "mean": round(float(n.mean()), 2),
        "p5": float(p5),
        "p50": float(p50),
        "p95": float(p95),
        "max": int(n.max()),
    }


def simulate_to_dir(
    scene_name: str,
    out_dir: str | Path,
    opt: SceneOptions,
    radar: RadarParams | None = None,
    bus: BusParams | None = None,
    gps: GpsParams | None = None,
    sensors: tuple[SensorMount, ...] | None = None,
    vehicle_file: str | Path | None = None,
) -> SimResult:
    """Simulates and writes the trip directory. ``vehicle_file``: the car (see simulate);
    the file is copied into the trip as its vehicle.toml, and its DBC beside it."""
    vehicle = load_vehicle(vehicle_file) if vehicle_file is not None else None
    res = simulate(scene_name, opt, radar, bus, gps, sensors, vehicle)
    res.sizes = write_trip(
        Path(out_dir), res.scene, res.frames, res.gps.lines, res.passed, res.meta,
        vehicle_file=None if vehicle_file is None or sensors is not None else Path(vehicle_file),
    )  # fmt: skip
    return res
