"""The fusion load benchmark (agent.lab.bench.fusion_load) runs and loses nothing: a check of
the benchmark itself on a small load, not of its figures (a timed test would fail on a
loaded machine; the figures are in docs/reliability.md)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("transport", ["unix", "mqtt", "udp"])
def test_the_load_benchmark_loses_nothing(transport):
    if transport == "mqtt" and not (
        shutil.which("mosquitto") or Path("/usr/sbin/mosquitto").exists()
    ):
        if os.environ.get("CI"):
            pytest.fail("mosquitto is not installed: tests/run.sh installs it (apt-get)")
        pytest.skip("mosquitto is not installed (tests/run.sh installs it)")
    p = subprocess.run(
        [sys.executable, "-m", "agent.lab.bench.fusion_load", "--quick", "--transport", transport],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert p.returncode == 0, p.stdout + p.stderr[-2000:]
    rows = [ln.split() for ln in p.stdout.splitlines() if ln.startswith(("fuse", transport))]
    assert len(rows) == 3, p.stdout  # the transport alone, flat out, paced
    assert "lost: none uncounted" in p.stdout
