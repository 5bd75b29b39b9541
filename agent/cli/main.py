"""The `parkagent` command: one module per subcommand, like cantools' CLI."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

from agent import __version__
from agent.model.errors import InputError

# Subcommand modules, each with add_parser(subparsers) and run(args) -> int. Imported
# lazily where they are heavy, so `parkagent --help` stays quick.
SUBCOMMANDS = (
    "replay",
    "evaluate",
    "messages",
    "inspect",
    "simulate",
    "run",
    "record",
    "harness",
    "fuse",
    "calibrate",
    "study",
    "plot",
    "bench",
)


class _Summary(Exception):
    """Raised by _SummaryOnly to stop a subcommand's add_parser after its first call."""


class _SummaryOnly:
    """Stands in for the subparsers action while the parser is built for another command:
    a module's add_parser starts with ``sub.add_parser(name, help=...)``; that call's help
    line is kept and the rest of add_parser, which may import heavy modules for its
    defaults (scenes, the fleet), does not run. `parkagent --help` and `parkagent replay`
    then import only what they use."""

    def __init__(self):
        self.help: str | None = None

    def add_parser(self, name: str, **kwargs):
        self.help = kwargs.get("help")
        raise _Summary


def _selected(argv: list[str]) -> str | None:
    """The subcommand named on the command line: the first word that is not an option (the
    top-level options take no value)."""
    for word in argv:
        if not word.startswith("-"):
            return word
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The whole parser; given ``argv``, every subcommand but the one it names is only a
    name and a help line (see _SummaryOnly)."""
    selected = _selected(argv) if argv is not None else None
    parser = argparse.ArgumentParser(
        prog="parkagent",
        description=(
            "Parking-space occupancy from ADAS short-range radar object lists and GPS: "
            "replay recorded trips, simulate trips, evaluate error rates."
        ),
    )
    parser.add_argument("--version", action="version", version=f"parkagent {__version__}")
    parser.add_argument("--debug", action="store_true", help="show a traceback on internal errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            mod = importlib.import_module(f"agent.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"agent.cli.{name}":
                raise
            continue
        if argv is not None and name != selected:
            summary = _SummaryOnly()
            try:
                mod.add_parser(summary)
            except _Summary:
                sub.add_parser(name, help=summary.help)
                continue
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        print(f"parkagent: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("parkagent: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of our stdout went away (`| head`): not an error of ours.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as e:  # noqa: BLE001 - the last line of defence: one line, exit 1
        if args.debug or os.environ.get("PARKAGENT_DEBUG"):
            traceback.print_exc()
        print(f"parkagent: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
