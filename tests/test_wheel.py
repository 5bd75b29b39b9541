"""One install story: a wheel built from the repository installs the agent with its DBC
(the data file the default radar profile reads), and the installed console script replays a
trip from outside the clone."""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(argv, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run(argv, capture_output=True, text=True, timeout=900, **kw)
    assert r.returncode == 0, f"{argv}:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


def test_a_wheel_from_the_repository_installs_with_its_dbc(tmp_path):
    # A copy of what git tracks, so the build leaves nothing in the clone.
    src = tmp_path / "src"
    files = _run(["git", "ls-files", "-z"], cwd=REPO).stdout.split("\0")
    for name in filter(None, files):
        if (REPO / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, src / name)
    wheels = tmp_path / "wheels"
    _run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(wheels), str(src)]
    )
    (wheel,) = wheels.glob("parkagent-*.whl")
    names = _run([sys.executable, "-m", "zipfile", "-l", str(wheel)]).stdout
    assert "data/share/parkagent/dbc/conti_ars_srr.dbc" in names

    # A fresh venv: the wheel without its dependencies, which come from this environment's
    # site-packages through a .pth (a plain path: the clone's editable install stays off).
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    py = venv / "bin" / "python"
    site = Path(
        _run(
            [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]
        ).stdout.strip()
    )
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(py),
            "install",
            "--quiet",
            "--no-deps",
            str(wheel),
        ]
    )
    where = tmp_path / "elsewhere"
    where.mkdir()
    probe = (
        "import agent, sys; from agent.radar.profile import default_dbc_path; "
        "p = default_dbc_path(); print(agent.__file__); print(p); print(p.is_file())"
    )
    out = _run([str(py), "-c", probe], cwd=where).stdout.split()
    assert out[0].startswith(str(venv)), out  # the installed package, not the clone
    assert out[1] == str(venv / "share" / "parkagent" / "dbc" / "conti_ars_srr.dbc")
    assert out[2] == "True"
    trip = where / "pilot"
    shutil.copytree(REPO / "replay_logs" / "pilot", trip)
    r = _run(
        [str(venv / "bin" / "parkagent"), "replay", str(trip), "--out", "m.msgpack"], cwd=where
    )
    assert "1 messages -> m.msgpack" in r.stdout, r.stdout
