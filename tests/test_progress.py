"""A replay that takes a while says how far it is, at a terminal and in a log alike."""

from __future__ import annotations

import io
from pathlib import Path

from agent.cli import progress
from agent.replay import replay_trip
from agent.trip import find_trip

PILOT = Path(__file__).resolve().parents[1] / "replay_logs" / "pilot"


def test_a_log_gets_progress_lines(monkeypatch):
    monkeypatch.setattr(progress, "PROGRESS_EVERY_S", 0.0)  # every call, for the test
    out = io.StringIO()  # not a terminal
    files = find_trip(PILOT)
    replay_trip(files, progress=progress.replay_progress(files, out))
    lines = out.getvalue().splitlines()
    assert lines and all(ln.startswith("parkagent: pilot: about ") for ln in lines)
    pcts = [int(ln.split("about ")[1].split("%")[0]) for ln in lines]
    assert pcts == sorted(pcts) and pcts[-1] > 50 and "\r" not in out.getvalue()


def test_a_short_run_in_a_log_is_quiet():
    out = io.StringIO()
    files = find_trip(PILOT)
    show = progress.replay_progress(files, out)
    show(100)  # well within the first 10 s
    assert out.getvalue() == ""
