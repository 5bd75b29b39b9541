"""`parkagent replay`: the main job — recorded trips in, occupancy messages out."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

from agent.model.errors import InputError

SHIPPED = Path(__file__).resolve().parents[2] / "replay_logs"


def add_parser(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="replay recorded trips and write their occupancy messages",
        description=(
            "Replays each trip directory (radar.log, gps.nmea, vehicle.toml, optional "
            "map.geojson) through the pipeline and writes one occupancy message per closed "
            "segment. With no trip given, replays the shipped trips in replay_logs/. A "
            "summary per segment goes to stdout, or to stderr when the messages go to stdout."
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

    def for_vehicle(self, vehicle_id: str):
        from agent.model.signing import message_signer
        from agent.model.state import SeqCounter

        if vehicle_id not in self.signers:
            self.signers[vehicle_id] = message_signer(self.key_file, vehicle_id)
            # block=1: one durable reservation per message (a message per segment is
            # cheap to fsync), so that seq runs 1, 2, 3 across runs without gaps
            self.counters[vehicle_id] = SeqCounter(self.state_dir, vehicle_id, block=1)
        return self.signers[vehicle_id], self.counters[vehicle_id]

    def close(self) -> None:
        for c in self.counters.values():
            c.close()


def run(args: argparse.Namespace) -> int:
    from agent.car.replay import replay_trip
    from agent.car.sinks.file import FileSink
    from agent.car.trip import find_trip
    from agent.cli.progress import replay_progress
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
    to_stdout = args.out == "-"
    report = sys.stderr if to_stdout else sys.stdout
    seq = 1
    with contextlib.ExitStack() as stack:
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
        for trip_dir in trips:
            files = find_trip(trip_dir, args.radar, args.gps, args.vehicle, args.map)
            vehicle = load_vehicle(files.vehicle)
            sign, seq_source = None, None
            if signing is not None:
                sign, counter = signing.for_vehicle(vehicle.vehicle_id)
                seq_source = counter.next
            with contextlib.ExitStack() as trip_stack:
                if to_stdout:
                    stream, path = sys.stdout.buffer, "stdout"
                elif shared_out is not None:
                    stream, path = shared_out, args.out
                else:
                    out_path = Path("out") / f"{files.name}.{args.format}"
                    stream = trip_stack.enter_context(_open_out(out_path, atomic_output))
                    path = str(out_path)
                sink = FileSink(stream, args.format)
                print(f"trip {files.name} ({trip_dir})", file=report)

                def emit(msg: dict, sink=sink, sign=sign) -> None:
                    # Signed before the sink sees it, as the daemon does.
                    sink.write(sign(msg) if sign is not None else msg)
                    if not args.quiet:
                        print(summarize_message(msg), file=report, flush=True)

                t0 = time.perf_counter()
                result = replay_trip(
                    files,
                    emit=emit,
                    vehicle=vehicle,
                    seq_start=seq,
                    seq_source=seq_source,
                    progress=replay_progress(files),
                )
                sink.close()
                elapsed = time.perf_counter() - t0
            seq += len(result.messages)
            speed = result.duration_s / elapsed if elapsed > 0 else float("inf")
            signed = ", signed" if sign is not None else ""
            print(
                f"  {len(result.messages)} messages{signed} -> {path}; {result.frames} frames, "
                f"{result.fixes} fixes, {result.projected} of {result.detections} detections "
                f"placed; {result.duration_s:.0f} s of driving in {elapsed:.1f} s "
                f"({speed:.0f}x real time)",
                file=report,
            )
            print(f"  skipped: {result.skips.summary()}", file=report)
            if sign is not None and result.messages:
                seqs = [m["seq"] for m in result.messages]
                print(f"  seq {min(seqs)}..{max(seqs)} ({counter.path})", file=report)
    return 0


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
