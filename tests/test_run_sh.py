"""tests/run.sh runs every stage even when one fails, and lists every failure at the end.

The stages are stand-ins here (a lint that fails, a host suite that fails, a VM stage that
records that it ran): what is tested is the script's control flow, not the tools."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _stub(path: Path, body: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("#!/usr/bin/env bash\n" + body + "\n")
    path.chmod(0o755)


def _fake_repo(tmp_path: Path, ruff_check_rc: int, pytest_rc: int) -> Path:
    root = tmp_path / "repo"
    (root / "tests" / "vcan").mkdir(parents=True)
    shutil.copy(REPO / "tests" / "run.sh", root / "tests" / "run.sh")
    _stub(root / ".venv/bin/ruff", f'[ "$1" = check ] && exit {ruff_check_rc}; exit 0')
    _stub(root / ".venv/bin/pytest", f'echo "pytest $*" >> "$MARKS"; exit {pytest_rc}')
    _stub(root / "tests/vcan/run_vm_tests.sh", 'echo "vm ran" >> "$MARKS"; exit 0')
    return root


def _run(root: Path, tmp_path: Path) -> tuple[subprocess.CompletedProcess, str]:
    marks = tmp_path / "marks"
    env = dict(os.environ, PARKAGENT_RUN_INSTALL="0", MARKS=str(marks))
    r = subprocess.run(
        ["bash", str(root / "tests" / "run.sh")],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    return r, marks.read_text() if marks.exists() else ""


def test_every_stage_runs_and_every_failure_is_reported(tmp_path):
    root = _fake_repo(tmp_path, ruff_check_rc=1, pytest_rc=1)
    r, marks = _run(root, tmp_path)
    assert r.returncode != 0
    # the stages after the failing lint still ran, the VM one included
    assert "pytest -q -m not vcan" in marks and "vm ran" in marks, (marks, r.stdout)
    tail = r.stdout[r.stdout.index("== FAILED") :]
    assert "ruff check (exit 1)" in tail and "pytest (host) (exit 1)" in tail
    assert "ruff format" not in tail and "VM" not in tail


def test_all_stages_passing_exits_0(tmp_path):
    root = _fake_repo(tmp_path, ruff_check_rc=0, pytest_rc=0)
    r, marks = _run(root, tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "vm ran" in marks and "== all stages passed" in r.stdout
