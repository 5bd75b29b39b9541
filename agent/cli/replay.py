"""`parkagent replay`: the main job — recorded trips in, occupancy messages out."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from agent.model.errors import InputError

if TYPE_CHECKING:  # the command's modules are imported when it runs (--help stays light)
    from agent.car.trip import TripFiles
    from agent.model.vehicle import VehicleConfig

SHIPPED = Path(__file__).resolve().parents[2] / "replay_logs"


def add_parser(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="replay recorded trips and write their occupancy messages",
        description=(
            "Replays each trip directory (radar.log, gps.nmea, vehicle.toml, optional "
            "map.geojson) through the pipeline and writes one occupancy message per closed "
            "segment. With no trip given, replays the shipped trips in replay_logs/. A "
            "summary per segment goes to stdout, or to stderr when the messages go to stdout. "
            "--jobs N replays several trips at once and writes the same."
        ),
    )
    p.add_argument("trips", nargs="*", metavar="TRIP_DIR", help="trip directories")
    p.add_argument(
        "--out",
        metavar="FILE",
        help="where the messages go ('-' for stdout); default: out/<trip>.<format> for each trip",
    )
    p.add_argument(
        "--format",
        choices=("msgpack", "jsonl"),
        default="msgpack",
        help="msgpack (default: what the car sends) or JSON Lines",
    )
    p.add_argument("--vehicle", metavar="FILE", help="vehicle file instead of the trip's")
    p.add_argument("--map", metavar="FILE", help="stall map instead of the trip's")
    p.add_argument("--radar", metavar="FILE", help="radar log instead of the trip's")
    p.add_argument("--gps", metavar="FILE", help="NMEA log instead of the trip's")
    p.add_argument(
        "--key",
        metavar="FILE",
        help="sign every message with the vehicle's HMAC-SHA256 key from this key file "
        "(`parkagent fuse --keys FILE --add-key ID` makes one), as the live agent does; seq "
        "then continues from the vehicle's seq state, so that `parkagent fuse` accepts the "
        "messages of every run",
    )
    p.add_argument(
        "--state-dir",
        metavar="DIR",
        help="where --key keeps each vehicle's seq state (default $XDG_STATE_HOME/parkagent "
        "or ~/.local/state/parkagent)",
    )
    p.add_argument(
        "--jobs",
        "-j",
        type=jobs_arg,
        default=1,
        metavar="N",
        help="replay up to N trips at once, each in a worker process (default 1: one after "
        "another in this process; 0 or 'auto': one per CPU this process may use). The "
        "messages, their seq and signatures, and every file or stream written are the same "
        "as with 1: the workers only replay, and this process numbers, signs and writes the "
        "messages and prints the summaries in trip order, each trip once it and those "
        "before it are done. Progress: a line on stderr per trip replayed. Ctrl-C or "
        "SIGTERM ends the workers; an output not yet finished is left as it was",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no per-segment summary")
    p.set_defaults(func=run)


def shipped_trips() -> list[Path]:
    if not SHIPPED.is_dir():
        return []
    return sorted(d for d in SHIPPED.iterdir() if (d / "vehicle.toml").is_file())


def summarize_message(msg: dict) -> str:
    seg = msg["segment"]
    stalls = msg.get("stalls", [])
    occ = sum(1 for s in stalls if s["occupied"])
    free_spaces = sum(g.get("free_spaces", 0) for g in msg.get("gaps", []))
    return (
        f"  {seg['id']}  {seg['t_end'] - seg['t_start']:6.1f} s  {seg['points']:6d} points  "
        f"heading {seg['heading_deg']:5.1f}  stalls {len(stalls):3d} "
        f"({occ} occupied, {len(stalls) - occ} free)  clusters {len(msg.get('clusters', [])):3d}  "
        f"gaps {len(msg.get('gaps', [])):3d} ({free_spaces} free spaces)"
    )


def default_state_dir() -> Path:
    """Where a signed replay keeps its seq state: $XDG_STATE_HOME/parkagent, else
    ~/.local/state/parkagent (the XDG base directory rule for state that outlives a run)."""
    base = os.environ.get("XDG_STATE_HOME")
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".local" / "state"
    return root / "parkagent"


class Signing:
    """The signers and durable seq counters of a signed replay, one per vehicle id, open
    for the whole run (the counter holds the vehicle's seq lock meanwhile)."""

    def __init__(self, key_file: Path, state_dir: Path):
        self.key_file = key_file
        self.state_dir = state_dir
        self.signers: dict = {}
        self.counters: dict = {}

    def signer(self, vehicle_id: str):
        """The vehicle's signer; a key file without the vehicle is an InputError."""
        from agent.model.signing import message_signer

        if vehicle_id not in self.signers:
            self.signers[vehicle_id] = message_signer(self.key_file, vehicle_id)
        return self.signers[vehicle_id]

    def counter(self, vehicle_id: str):
        """The vehicle's seq counter, opened (and its lock taken) at the first call."""
        from agent.model.state import SeqCounter

        if vehicle_id not in self.counters:
            # block=1: one durable reservation per message (a message per segment is
            # cheap to fsync), so that seq runs 1, 2, 3 across runs without gaps
            self.counters[vehicle_id] = SeqCounter(self.state_dir, vehicle_id, block=1)
        return self.counters[vehicle_id]

    def close(self) -> None:
        for c in self.counters.values():
            c.close()


@dataclass
class Prepared:
    """A trip ready to replay: its files, its vehicle, its signer (None: unsigned)."""

    trip_dir: Path
    files: TripFiles
    vehicle: VehicleConfig
    sign: Callable[[dict], dict] | None


def jobs_arg(text: str) -> int:
    """--jobs: a count of worker processes; 0 or 'auto' (returned as 0): one per usable CPU."""
    if text.strip().lower() == "auto":
        return 0
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a number of processes, or 'auto'") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"{n}: at least 0 (0: one per CPU)")
    return n


def run(args: argparse.Namespace) -> int:
    from agent.car.message import renumber
    from agent.car.replay_pool import TripPool, can_fork, replay_one, usable_cpus
    from agent.car.sinks.file import FileSink
    from agent.car.trip import find_trip
    from agent.cli.progress import pool_progress, replay_progress
    from agent.model.atomic import atomic_output
    from agent.model.vehicle import load_vehicle

    trips = [Path(t) for t in args.trips]
    if not trips:
        trips = shipped_trips()
        if not trips:
            raise InputError(SHIPPED, "no trips given and no shipped trips found")
        print(f"no trip given: replaying the shipped trips in {SHIPPED}", file=sys.stderr)
    if args.key:
        key_file = Path(args.key)
        if not key_file.is_file():
            raise InputError(key_file, "no such key file")
    elif args.state_dir:
        raise InputError(None, "--state-dir keeps the seq of signed messages: give --key too")
    jobs = args.jobs or usable_cpus()
    parallel = jobs > 1 and len(trips) > 1
    if parallel and not can_fork():
        print("parkagent: no fork on this platform: one trip after another", file=sys.stderr)
        parallel = False
    to_stdout = args.out == "-"
    report = sys.stderr if to_stdout else sys.stdout
    next_seq = 1  # unsigned: seq counts across the run's trips
    with contextlib.ExitStack() as stack:
        stack.enter_context(_sigterm_unwinds())
        signing = None
        if args.key:
            state_dir = Path(args.state_dir) if args.state_dir else default_state_dir()
            signing = Signing(key_file, state_dir)
            stack.callback(signing.close)
        shared_out = None
        if args.out and not to_stdout:
            # Written under a temporary name, renamed over FILE when every trip is done:
            # a run that fails leaves FILE as it was.
            shared_out = stack.enter_context(_open_out(Path(args.out), atomic_output))

        def prepare(trip_dir: Path) -> Prepared:
            files = find_trip(trip_dir, args.radar, args.gps, args.vehicle, args.map)
            vehicle = load_vehicle(files.vehicle)
            sign = signing.signer(vehicle.vehicle_id) if signing is not None else None
            return Prepared(trip_dir, files, vehicle, sign)

        def write_trip(prep: Prepared, replay: Callable) -> None:
            """One trip's messages numbered, signed and written, and its summary;
            ``replay(emit)`` hands them to ``emit`` and returns the TripRun."""
            counter = signing.counter(prep.vehicle.vehicle_id) if signing is not None else None
            with contextlib.ExitStack() as trip_stack:
                if to_stdout:
                    stream, path = sys.stdout.buffer, "stdout"
                elif shared_out is not None:
                    stream, path = shared_out, args.out
                else:
                    out_path = Path("out") / f"{prep.files.name}.{args.format}"
                    stream = trip_stack.enter_context(_open_out(out_path, atomic_output))
                    path = str(out_path)
                sink = FileSink(stream, args.format)

                def emit(msg: dict) -> None:
                    nonlocal next_seq
                    # The run's seq, given here in trip order whoever replayed the trip;
                    # signed before the sink sees it, as the daemon does.
                    if counter is not None:
                        renumber(msg, counter.next())
                    else:
                        renumber(msg, next_seq)
                        next_seq += 1
                    sink.write(prep.sign(msg) if prep.sign is not None else msg)
                    if not args.quiet:
                        print(summarize_message(msg), file=report, flush=True)

                result = replay(emit)
                if result.error is not None:
                    raise result.error
                sink.close()
            _print_summary(result, path, prep.sign is not None, counter, report)

        def header(prep: Prepared) -> None:
            print(f"trip {prep.files.name} ({prep.trip_dir})", file=report)

        if not parallel:
            for trip_dir in trips:
                prep = prepare(trip_dir)

                def here(emit, prep=prep):
                    header(prep)
                    return replay_one(
                        prep.files, prep.vehicle, emit, progress=replay_progress(prep.files)
                    )

                write_trip(prep, here)
            return 0
        # Every trip prepared up front, in order, up to the first that cannot be: the pool
        # replays those before it, which are written before its error, as one by one.
        preps, bad = [], None
        for trip_dir in trips:
            try:
                preps.append(prepare(trip_dir))
            except InputError as e:
                bad = e
                break
        if preps:
            workers = min(jobs, len(preps))
            print(f"parkagent: {len(preps)} trips, {workers} worker processes", file=sys.stderr)
            pool = stack.enter_context(
                TripPool([(p.files, p.vehicle) for p in preps], workers, progress=pool_progress())
            )
            for i, prep in enumerate(preps):

                def from_pool(emit, i=i, prep=prep):
                    result = pool.result(i)
                    header(prep)
                    for msg in result.messages:
                        emit(msg)
                    return result

                write_trip(prep, from_pool)
        if bad is not None:
            raise bad
    return 0


def _print_summary(result, path: str, signed: bool, counter, report) -> None:
    speed = result.duration_s / result.elapsed_s if result.elapsed_s > 0 else float("inf")
    print(
        f"  {len(result.messages)} messages{', signed' if signed else ''} -> {path}; "
        f"{result.frames} frames, {result.fixes} fixes, {result.projected} of "
        f"{result.detections} detections placed; {result.duration_s:.0f} s of driving in "
        f"{result.elapsed_s:.1f} s ({speed:.0f}x real time)",
        file=report,
    )
    print(f"  skipped: {result.skips.summary()}", file=report)
    if signed and result.messages:
        seqs = [m["seq"] for m in result.messages]
        print(f"  seq {min(seqs)}..{max(seqs)} ({counter.path})", file=report)


@contextlib.contextmanager
def _sigterm_unwinds():
    """SIGTERM raises SystemExit(143) while the run lasts, so that its ``with`` blocks unwind
    as on Ctrl-C: the atomic outputs' temporaries removed, the worker processes ended."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers belong to the main thread (a test may run us elsewhere)
        return

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def _open_out(path: Path, atomic_output):
    """The output file, written under a temporary name and renamed over ``path`` only when
    the block ends without an error; a write error names the file (exit status 2)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(path) as stream:
            yield stream
    except OSError as e:
        raise InputError(path, f"cannot write: {e.strerror or e}") from None
