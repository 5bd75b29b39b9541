"""Regenerates the shipped trips in replay_logs/: ``python -m agent.lab.sim.make_replay_logs``.

The same as ``parkagent simulate SCENE --out replay_logs/SCENE --seed 1`` for the pilot, lot
and street scenes (see replay_logs/README.md).
"""

from __future__ import annotations

import sys
from pathlib import Path

from agent.lab.sim.scenes import SceneOptions
from agent.lab.sim.trip import simulate_to_dir

SHIPPED = ("pilot", "lot", "street")
SEED = 1
ROOT = Path(__file__).resolve().parents[3] / "replay_logs"


def main(argv: list[str] | None = None) -> int:
    root = Path(argv[0]) if argv else ROOT
    for name in SHIPPED:
        res = simulate_to_dir(name, root / name, SceneOptions(seed=SEED))
        total = sum(res.sizes.values())
        print(f"{root / name}: {res.meta['driving_s']:.1f} s, {total / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
