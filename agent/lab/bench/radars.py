"""Section (e): one trip in each radar's format, replayed; the Continental object list is
the baseline.

The same simulated trip (the same cycles and objects) written as the Continental object
list (a status frame and one frame per object), as six Toyota radars (16 TRACK_A slots and
their TRACK_B every cycle), as six Delphi ESRs (all 64 Target slots every cycle, most of
them empty) and as six Mando corner radars (CAN FD point frames), each replayed in a child
process pinned to one CPU (agent.lab.bench.replay_speed), the formats taking turns for a few
rounds. The target (issue 13): a radar that sends every slot every cycle replays within 1.5x
the time of the object list carrying the same detections: the median of the rounds' ratios,
each run over the object list's of its round. The times include reading the log and the
DBC: what a replay costs.
"""

from __future__ import annotations

import statistics
from pathlib import Path

from agent.lab.bench.trips import SimSpec, simulated_trip

EXAMPLES = Path(__file__).resolve().parents[3] / "docs" / "vehicles"
FORMATS = (
    ("Continental object list", None),
    ("Toyota TRACK_A/B, 16 slots", "toyota-track-a.toml"),
    ("Delphi ESR, 64 slots", "delphi-esr.toml"),
    ("Mando corner, CAN FD points", "mando-corner.toml"),
)
SLOTS_FORMAT = "Delphi ESR, 64 slots"
TARGET_RATIO = 1.5
# Rounds of the formats' turns: with five, two rounds that another process's burst fell
# on still leave the median clean (about 12 s a round).
ROUNDS = 5


def trips(scene: str, work_dir: Path) -> list[tuple[str, Path]]:
    """(format, trip directory) of the scene in every format (simulated, cached)."""
    out = []
    for label, example in FORMATS:
        vehicle = None if example is None else str(EXAMPLES / example)
        spec = SimSpec(scene, seed=1, label=(example or "conti").split(".")[0], vehicle=vehicle)
        out.append((label, simulated_trip(spec, work_dir)))
    return out


def ratios(runs: list[dict], base_runs: list[dict]) -> list[float]:
    """Each round's CPU time over the baseline's of the same round."""
    return [r["cpu_s"] / b["cpu_s"] for r, b in zip(runs, base_runs, strict=True) if b["cpu_s"] > 0]


def median_ratio(runs: list[dict], base_runs: list[dict]) -> float | None:
    got = ratios(runs, base_runs)
    return statistics.median(got) if got else None


def median_run(runs: list[dict]) -> dict:
    """The run of median CPU time (the lower middle one of an even number)."""
    order = sorted(runs, key=lambda r: r["cpu_s"])
    return order[(len(order) - 1) // 2]
