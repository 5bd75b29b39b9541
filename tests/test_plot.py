"""`parkagent plot`: a PNG of sane size for a simulated trip, from a replay or from messages."""

from __future__ import annotations

import struct

import pytest

from agent.cli.main import main


@pytest.fixture(scope="module")
def trip(tmp_path_factory):
    from agent.lab.sim.scenes import SceneOptions
    from agent.lab.sim.trip import simulate_to_dir

    d = tmp_path_factory.mktemp("plot") / "pilot"
    simulate_to_dir("pilot", d, SceneOptions(seed=2, stalls=6, speed_mph=9.0))
    return d


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", data[16:24])  # the IHDR chunk comes first
    return w, h


def test_plot_writes_a_png_of_sane_size(trip, tmp_path, capsys):
    out = tmp_path / "trip.png"
    assert main(["plot", str(trip), "--out", str(out)]) == 0
    w, h = png_size(out)
    assert 800 <= w <= 3000 and 300 <= h <= 4000
    assert 10_000 < out.stat().st_size < 3_000_000
    assert "1 segments" in capsys.readouterr().out


def test_plot_draws_the_messages_given(trip, tmp_path):
    msgs = tmp_path / "m.jsonl"
    assert main(["replay", str(trip), "--out", str(msgs), "--format", "jsonl", "-q"]) == 0
    out = tmp_path / "from_messages.png"
    assert main(["plot", str(trip), "--messages", str(msgs), "--out", str(out)]) == 0
    assert png_size(out)[0] >= 800


def test_plot_of_a_missing_trip_is_a_usage_error(tmp_path, capsys):
    assert main(["plot", str(tmp_path / "nope"), "--out", str(tmp_path / "x.png")]) == 2
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_plot_one_segment_and_a_segment_that_is_not_there(trip, tmp_path, capsys):
    out = tmp_path / "seg.png"
    assert main(["plot", str(trip), "--segment", "1", "--out", str(out)]) == 0
    assert png_size(out)[0] >= 800
    assert main(["plot", str(trip), "--segment", "7", "--out", str(tmp_path / "no.png")]) == 2
    assert "no segment 7" in capsys.readouterr().err
