"""The README's "Other radars" section shows the vendor examples' [radar] tables verbatim
from the files in docs/vehicles/, and those files load as vehicle files with their DBCs."""

from __future__ import annotations

import re
from pathlib import Path

from agent.car.radar.profile import load_radars
from agent.model.vehicle import load_vehicle

REPO = Path(__file__).resolve().parents[1]


def _section() -> str:
    text = (REPO / "README.md").read_text()
    start = text.index("## Other radars")
    return text[start : text.index("\n## ", start + 1)]


def test_the_readme_shows_each_vendor_file_verbatim_and_each_loads():
    found = re.findall(
        r"\(`(docs/vehicles/[\w.-]+\.toml)`\):\n\n```toml\n(.*?)```", _section(), re.S
    )
    assert {Path(name).stem for name, _ in found} == {
        "toyota-track-a",
        "delphi-esr",
        "mando-corner",
    }, found
    for name, block in found:
        path = REPO / name
        assert block.startswith("[radar]\n")
        assert block in path.read_text(), f"README's block differs from {name}"
        vehicle = load_vehicle(path)
        setup = load_radars(vehicle.radar, vehicle.sensors)
        assert len(setup.buses) >= 1 and vehicle.radar.name in block
