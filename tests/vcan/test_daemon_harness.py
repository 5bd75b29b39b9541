"""The bench harness on real SocketCAN: the shipped pilot trip (the shortest, 47 s) played
with canplayer onto vcan0 and its NMEA through a pty, at the recorded pace, through the
live daemon, gives the same stalls with the same states as the offline replay
(`parkagent harness replay_logs/pilot`, run in-process so the test can read its report).
PARKAGENT_HARNESS_RATE slows it down (a time-stretched copy, see agent/lab/harness/files.py) on a
machine too slow for the recorded pace."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from agent.lab.harness.trip_mode import run_trip

pytestmark = pytest.mark.vcan
PILOT = Path(__file__).resolve().parents[2] / "replay_logs" / "pilot"


def test_pilot_through_vcan_matches_the_offline_replay(vcan, can_utils, tmp_path):
    rate = float(os.environ.get("PARKAGENT_HARNESS_RATE", "1.0"))
    report = run_trip(PILOT, rate=rate, channel=vcan, work=tmp_path / "work", timeout_s=600)
    print(report.text)
    d = report.data
    assert report.passed, report.text
    assert d["daemon_exit"] == 0
    assert d["frames_received"] == d["frames_expected"] > 10000
    assert d["socket_drops"] == 0 and d["queue_drops"] == 0
    assert d["messages_live"] == d["messages_offline"] >= 1
    assert len(d["stalls"]) >= 10
    # What may differ at all is only what the offline replay itself changes under a clock
    # shifted by the measured timing error (the harness's rule); here: nothing else.
    assert set(d["differ"]) <= set(d["allowed"])
