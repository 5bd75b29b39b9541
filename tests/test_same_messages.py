"""The messages of the shipped and second-opinion trips stay what they were: speed work
(issue 14) must not change a single judgement, gap or probability. The golden files in
tests/golden/ are the replay's JSON Lines output; a change that is meant to alter the
detector rewrites them with ``PARKAGENT_WRITE_GOLDEN=1`` and says why in its commit."""

from __future__ import annotations

import io
import json
import os

import pytest
from conftest import DATA, REPO

from agent.car.replay import replay_trip
from agent.car.sinks.file import FileSink
from agent.car.trip import find_trip

GOLDEN = REPO / "tests" / "golden"
TRIPS = {
    **{f"shipped-{d.name}": d for d in sorted((REPO / "replay_logs").iterdir()) if d.is_dir()},
    **{
        f"second-opinion-{d.name}": d
        for d in sorted((DATA / "second-opinion").iterdir())
        if d.is_dir()
    },
}


def replay_jsonl(trip_dir) -> list[str]:
    out = io.BytesIO()
    sink = FileSink(out, "jsonl")
    replay_trip(find_trip(trip_dir), emit=sink.write)
    sink.close()
    return out.getvalue().decode().splitlines()


def test_every_trip_has_a_golden_file():
    assert len(TRIPS) == 9
    if not os.environ.get("PARKAGENT_WRITE_GOLDEN"):
        missing = [n for n in TRIPS if not (GOLDEN / f"{n}.jsonl").is_file()]
        assert not missing


@pytest.mark.parametrize("name", sorted(TRIPS))
def test_messages_unchanged(name):
    lines = replay_jsonl(TRIPS[name])
    path = GOLDEN / f"{name}.jsonl"
    if os.environ.get("PARKAGENT_WRITE_GOLDEN"):
        path.write_text("".join(line + "\n" for line in lines))
    expected = path.read_text().splitlines()
    assert len(lines) == len(expected), f"{name}: {len(lines)} messages, golden {len(expected)}"
    for i, (got, want) in enumerate(zip(lines, expected, strict=True)):
        g, w = json.loads(got), json.loads(want)
        for key in sorted(set(g) | set(w)):
            assert g.get(key) == w.get(key), f"{name} message {i + 1}: '{key}' differs"
