"""The command line tells the truth about itself: every option of every command has help,
options a run cannot do without say so, no internal references in what a user reads, and
`parkagent --help` does not import the heavy libraries."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys

import pytest

from agent.cli.main import SUBCOMMANDS, build_parser


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_every_option_has_help(name):
    p = _subparsers()[name]
    missing = [
        "/".join(a.option_strings) or a.dest
        for a in p._actions
        if not isinstance(a, argparse._HelpAction) and not (a.help and a.help.strip())
    ]
    assert not missing, f"parkagent {name}: no help for {missing}"


@pytest.mark.parametrize(
    "name, option", [("simulate", "--out"), ("fuse", "--calibration"), ("fuse", "--keys")]
)
def test_options_a_run_needs_say_they_are_required(name, option):
    p = _subparsers()[name]
    action = next(a for a in p._actions if option in a.option_strings)
    assert action.required or "required" in action.help, action.help


def test_no_internal_references_in_user_facing_text():
    internal = re.compile(r"\bissue \d+|\bissue's|interfaces\.md", re.I)
    for name, p in _subparsers().items():
        texts = [p.description or "", p.epilog or "", p.format_help()]
        for t in texts:
            assert not internal.search(t), f"parkagent {name}: {internal.search(t).group(0)}"


def test_help_imports_no_heavy_library():
    code = (
        "import sys; from agent.cli.main import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('numpy', 'scipy', 'sklearn', 'matplotlib', 'pyproj', 'cantools',"
        " 'can') if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout, r.stdout[-500:]
    assert "replay" in r.stdout and "messages" in r.stdout


def test_replay_imports_no_plotting_library():
    code = (
        "import sys; from agent.cli.main import main\n"
        "main(['replay', 'replay_logs/pilot', '--out', '/dev/null', '-q'])\n"
        "print('LOADED', [m for m in ('matplotlib',) if m in sys.modules])\n"
    )
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=repo
    )
    assert r.returncode == 0, r.stderr
    assert "LOADED []" in r.stdout
