"""How the detector holds up where the simulator's defaults do not vary: other radar
layouts, more radar noise, more clutter, a worse or slower GPS receiver.

``python -m agent.lab.sim.robustness [--variants a,b] [--seeds N] [--out DIR] [--no-background]``
simulates the lot, the angled lot and the street under each variant (the same scene seeds
for every variant, so the rows differ only by the variant), replays them through the
pipeline and prints Type I and Type II per variant and scene beside the defaults. The
scenes have their background (agent.lab.sim.background: what stands behind and around real
stalls) unless ``--no-background`` asks for the plain worlds, for comparison. The trips
that an agent is judged on are written by other programs, with other mountings and other
noise: this is where a change to the detector is checked against more than the
simulator's own quirks.

The variants, and why each is plausible:

- ``noise2``: twice the radar's range, azimuth and face-wander noise (an older sensor).
- ``clutter3``: three times the ghosts and ground and kerb clutter (wet road, metal kerbs).
- ``gps2m``: a receiver without corrections, bias 1-2 m rms per axis, 0.3 m jitter.
- ``gps3m``: a poor receiver in a street of trees, bias 1.5-3 m rms per axis (the track
  can sit on the other side of the parked cars for a minute).
- ``gps5hz``: a 5 Hz receiver (the tolerance for a pose grows with it).
- ``gpsbias``: a receiver whose bias stays 2-3 m for the whole trip, drifting with a
  50-70 s correlation time (no corrections, among buildings): the map is a stall or more
  off from where the fixes put the car.
- ``slow``: the stalls passed at 0.5-1 m/s (a driver searching row by row); off-street only.
- ``creep``: 0.5-1 m/s with a stop of 3-10 s somewhere along the row and stretches at
  0.15-0.35 m/s (waiting for a car to back out, reading the signs); off-street only.
- ``corner4``: four corner radars at +-45 and +-135 degrees, 150 degree fields of view,
  30 m range: the most common production layout (blind-spot and cross-traffic radars).
- ``side2``: two side radars only, 120 degrees, 15 m.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.lab.evaluate import Counts, evaluate_messages, pct
from agent.lab.parallel import run_tasks
from agent.lab.sim.gps_model import GpsParams
from agent.lab.sim.radar_model import RadarParams
from agent.lab.sim.scenes import SceneOptions
from agent.lab.sim.trip import simulate_to_dir
from agent.lab.truth import load_truth
from agent.model.vehicle import SensorMount


@dataclass(frozen=True)
class Variant:
    name: str
    radar: dict = field(default_factory=dict)  # RadarParams overrides
    gps: dict = field(default_factory=dict)  # GpsParams overrides
    sensors: tuple[SensorMount, ...] | None = None  # None: the probe's six
    scene: dict = field(default_factory=dict)  # SceneOptions overrides
    scenes: tuple[str, ...] | None = None  # only these scenes (None: all of SCENES)


def _mounts(rows, fov_deg: float, range_m: float) -> tuple[SensorMount, ...]:
    return tuple(
        SensorMount(id=i, x_m=x, y_m=y, yaw_deg=yaw, fov_deg=fov_deg, range_m=range_m)
        for i, x, y, yaw in rows
    )


VARIANTS = {
    v.name: v
    for v in (
        Variant("base"),
        Variant(
            "noise2",
            radar=dict(
                range_sigma_m=0.2, range_sigma_per_m=0.024, az_sigma_deg=1.8, face_jitter_m=0.6
            ),
        ),
        Variant(
            "clutter3",
            radar=dict(ghost_prob=0.045, ground_clutter_per_cycle=0.6, curb_clutter_per_m=0.036),
        ),
        Variant("gps2m", gps=dict(bias_sigma_m=(1.0, 2.0), white_sigma_m=0.3)),
        Variant("gps3m", gps=dict(bias_sigma_m=(1.5, 3.0), white_sigma_m=0.4)),
        Variant("gps5hz", gps=dict(rate_hz=5.0)),
        Variant("gpsbias", gps=dict(bias_m=(2.0, 3.0), bias_tau_s=(50.0, 70.0), white_sigma_m=0.3)),
        # A street is not driven at walking pace for 400 m: its slow case is the stop sign.
        Variant("slow", scene=dict(pass_style="slow"), scenes=("lot", "angled")),
        Variant("creep", scene=dict(pass_style="creep"), scenes=("lot", "angled")),
        Variant(
            "corner4",
            sensors=_mounts(
                (
                    (0, 2.25, 0.76, 45.0),
                    (1, 2.25, -0.76, -45.0),
                    (4, -2.2, 0.76, 135.0),
                    (5, -2.2, -0.76, -135.0),
                ),
                150.0,
                30.0,
            ),
        ),
        Variant(
            "side2", sensors=_mounts(((2, 0.2, 0.92, 90.0), (3, 0.2, -0.92, -90.0)), 120.0, 15.0)
        ),
    )
}
SCENES = ("lot", "angled", "street")


def run_one(variant: str, scene: str, seed: int, out_dir: Path, background: bool = True) -> Counts:
    """Simulates one trip under the variant into ``out_dir``, replays and evaluates it:
    its stall counts as ``parkagent evaluate`` makes them."""
    v = VARIANTS[variant]
    simulate_to_dir(
        scene,
        out_dir,
        SceneOptions(seed=seed, background=background, **v.scene),
        radar=dataclasses.replace(RadarParams(), **v.radar),
        gps=dataclasses.replace(GpsParams(), **v.gps),
        sensors=v.sensors,
    )
    trip = find_trip(out_dir)
    ev = evaluate_messages(replay_trip(trip).messages, load_truth(trip.truth))
    t = ev.total
    return Counts(
        t.occupied_observed, t.occupied_judged_free, t.free_observed, t.free_judged_occupied
    )


def _job(args: tuple[str, str, int, str, bool]) -> tuple[str, str, int, Counts]:
    variant, scene, seed, root, background = args
    return (
        variant,
        scene,
        seed,
        run_one(variant, scene, seed, Path(root) / f"{variant}-{scene}-{seed}", background),
    )


def run(
    variants: list[str],
    seeds: list[int],
    root: Path,
    jobs: int = 1,
    progress: Callable[[str], None] | None = None,
    background: bool = True,
) -> dict[tuple[str, str], Counts]:
    """(variant, scene) -> pooled counts over the seeds."""
    tasks = [
        (v, sc, s, str(root), background)
        for v in variants
        for sc in SCENES
        if VARIANTS[v].scenes is None or sc in VARIANTS[v].scenes
        for s in seeds
    ]
    done = 0

    def on_done() -> None:  # results come in the tasks' order
        nonlocal done
        v, sc, s, _, _ = tasks[done]
        done += 1
        if progress:
            progress(f"[{done}/{len(tasks)}] {v} {sc} seed {s}")

    out: dict[tuple[str, str], Counts] = {}
    for v, sc, _, c in run_tasks(_job, tasks, jobs, on_done):
        out.setdefault((v, sc), Counts()).add(c)
    return out


def format_table(res: dict[tuple[str, str], Counts]) -> list[str]:
    lines = [f"  {'variant':<10} {'scene':<7} {'occ':>5} {'Type I':>7} {'free':>5} {'Type II':>7}"]
    for (v, sc), c in res.items():
        lines.append(
            f"  {v:<10} {sc:<7} {c.occupied_observed:>5} {pct(c.type1):>7} "
            f"{c.free_observed:>5} {pct(c.type2):>7}"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m agent.lab.sim.robustness",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated (default: all)")
    p.add_argument("--seeds", type=int, default=4, help="scene seeds per variant (301, 302, ...)")
    p.add_argument("--jobs", "-j", type=int, default=2)
    p.add_argument(
        "--out", type=Path, default=None, help="keep the trips here (default: a temp dir)"
    )
    p.add_argument(
        "--no-background",
        action="store_true",
        help="the scenes' plain worlds, without what stands behind the stalls (comparison only)",
    )
    args = p.parse_args(argv)
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        p.error(f"unknown variant(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
    seeds = [301 + k for k in range(args.seeds)]
    with tempfile.TemporaryDirectory(prefix="parkagent-robust-") as tmp:
        root = args.out or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        res = run(
            names,
            seeds,
            root,
            args.jobs,
            lambda s: print(s, file=sys.stderr, flush=True),
            background=not args.no_background,
        )
    worlds = "plain worlds, no background" if args.no_background else "with background"
    print(f"detector robustness: {len(seeds)} seeds per scene ({seeds[0]}-{seeds[-1]}), {worlds}")
    print("\n".join(format_table(res)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
