"""Section (e): one trip in each radar's format, replayed; the Continental object list is
the baseline.

The same simulated trip (the same cycles and objects) written as the Continental object
list (a status frame and one frame per object), as six Toyota radars (16 TRACK_A slots and
their TRACK_B every cycle), as six Delphi ESRs (all 64 Target slots every cycle, most of
them empty) and as six Mando corner radars (CAN FD point frames), each replayed in a child
process pinned to one CPU (agent.lab.bench.replay_speed). The target (issue 13): a radar that
sends every slot every cycle replays within 1.5x the time of the object list carrying the
same detections. The times include reading the log and the DBC: what a replay costs.
"""

from __future__ import annotations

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


def trips(scene: str, work_dir: Path) -> list[tuple[str, Path]]:
    """(format, trip directory) of the scene in every format (simulated, cached)."""
    out = []
    for label, example in FORMATS:
        vehicle = None if example is None else str(EXAMPLES / example)
        spec = SimSpec(scene, seed=1, label=(example or "conti").split(".")[0], vehicle=vehicle)
        out.append((label, simulated_trip(spec, work_dir)))
    return out
