"""`parkagent messages`: occupancy messages read back (replay output, a car's spool, what
the fusion service was sent): shown as JSON Lines or a table, filtered, converted between
msgpack and JSON Lines, their signatures checked."""

from __future__ import annotations

import argparse
import sys
from datetime import UTC, datetime
from pathlib import Path

from agent.errors import InputError

# Signature verdicts, as the table shows them and the summary counts them.
OK, FORGED, UNSIGNED, NO_KEY = "ok", "FORGED", "unsigned", "no key"


def add_parser(sub) -> None:
    p = sub.add_parser(
        "messages",
        help="show, filter, convert and verify occupancy messages",
        description=(
            "Reads occupancy messages (msgpack or JSON Lines, told apart by their first "
            "byte; a directory is read as a spool) and writes them as JSON Lines (the "
            "default), msgpack or a table for people. Filters keep the messages of some "
            "vehicles, those that report a stall, or those whose segment overlaps a time "
            "span. With --keys every message's HMAC is checked, and the exit status is 1 "
            "when one is forged, unsigned or from a vehicle without a key."
        ),
        epilog=(
            "examples:\n"
            "  parkagent messages out/lot.msgpack --format table\n"
            "  parkagent messages out/lot.msgpack --stall A-007 --format table\n"
            "  parkagent messages spool/ --since 2024-05-14T14:00:00Z --out day.jsonl\n"
            "  parkagent messages day.jsonl --format msgpack --out day.msgpack\n"
            "  parkagent messages signed.msgpack --keys keys.toml --format table"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="message files, or spool directories")
    p.add_argument(
        "--format",
        choices=("jsonl", "msgpack", "table"),
        default="jsonl",
        help="what to write: JSON Lines (default), msgpack, or a table with one line a message",
    )
    p.add_argument(
        "--out", metavar="FILE", help="write here instead of stdout (replaced only when done)"
    )
    p.add_argument(
        "--vehicle", action="append", metavar="ID", help="only this vehicle's (repeatable)"
    )
    p.add_argument(
        "--stall",
        action="append",
        metavar="ID",
        help="only messages that report this stall (repeatable); the table then shows its "
        "judgement",
    )
    p.add_argument(
        "--since",
        metavar="TIME",
        help="only segments that end at or after TIME (epoch seconds or ISO 8601, UTC "
        "unless it says otherwise)",
    )
    p.add_argument("--until", metavar="TIME", help="only segments that start at or before TIME")
    p.add_argument(
        "--keys",
        metavar="FILE",
        help="verify every message's HMAC-SHA256 against this key file (`parkagent fuse` "
        "format); a summary goes to stderr",
    )
    p.set_defaults(func=run)


def parse_time(text: str, flag: str) -> float:
    """Epoch seconds, or an ISO 8601 date or time (UTC unless it has an offset)."""
    from agent.cli.times import parse_utc

    t = parse_utc(text)
    if t is None:
        raise InputError(
            None, f"{flag} {text!r}: give epoch seconds or ISO 8601 (2024-05-14T14:00:00Z)"
        )
    return t


def read_all(paths: list[str]) -> list[tuple[str, dict]]:
    """(where, message) of every file in turn; a directory is a spool (a torn tail there is
    reported, not fatal, as the fusion service takes it)."""
    from agent.errors import SkipCounter
    from agent.messages import read_occupancy_messages
    from agent.sinks.spool import read_spool

    out = []
    for p in map(Path, paths):
        if p.is_dir():
            skips = SkipCounter()
            msgs = read_spool(p, skips)
            if skips.total():
                print(f"parkagent messages: {p}: {skips.summary()}", file=sys.stderr)
            if not msgs:
                raise InputError(p, "no messages in this spool directory")
        else:
            msgs = read_occupancy_messages(p)
        out += [(str(p), m) for m in msgs]
    return out


def keep(msg: dict, args, since: float | None, until: float | None) -> bool:
    seg = msg.get("segment") or {}
    if args.vehicle and msg.get("vehicle_id") not in args.vehicle:
        return False
    if args.stall:
        ids = {s.get("id") for s in msg.get("stalls") or [] if isinstance(s, dict)}
        if not ids & set(args.stall):
            return False
    t0, t1 = seg.get("t_start"), seg.get("t_end")
    if since is not None and not (isinstance(t1, int | float) and t1 >= since):
        return False
    return until is None or (isinstance(t0, int | float) and t0 <= until)


def verdict(msg: dict, keys: dict[str, bytes]) -> str:
    from agent.fusion.auth import FIELD, verify

    if FIELD not in msg:
        return UNSIGNED
    key = keys.get(msg.get("vehicle_id"))
    if key is None:
        return NO_KEY
    return OK if verify(msg, key) else FORGED


def _utc(t) -> str:
    if not isinstance(t, int | float):
        return "-"
    return datetime.fromtimestamp(t, UTC).strftime("%Y-%m-%d %H:%M:%S")


def table_lines(rows: list[tuple[dict, str | None]], stalls: list[str] | None) -> list[str]:
    head = f"{'vehicle':<16} {'seq':>7}  {'start (UTC)':<19} {'s':>6} {'points':>7}  "
    head += f"{'stalls':>6} {'occ':>4} {'free':>4} {'gaps':>4}"
    if stalls:
        head += "  " + "  ".join(f"{s:>12}" for s in stalls)
    signed = any(v is not None for _, v in rows)
    if signed:
        head += "  signature"
    lines = [head]
    for msg, v in rows:
        seg = msg.get("segment") or {}
        judged = msg.get("stalls") or []
        occ = sum(1 for s in judged if s.get("occupied") is True)
        t0, t1 = seg.get("t_start"), seg.get("t_end")
        dur = (
            f"{t1 - t0:6.1f}"
            if isinstance(t0, int | float) and isinstance(t1, int | float)
            else "-"
        )
        line = (
            f"{str(msg.get('vehicle_id'))[:16]:<16} {msg.get('seq', '-')!s:>7}  {_utc(t0):<19} "
            f"{dur:>6} {seg.get('points', '-')!s:>7}  {len(judged):>6} {occ:>4} "
            f"{len(judged) - occ:>4} {len(msg.get('gaps') or []):>4}"
        )
        if stalls:
            by_id = {s.get("id"): s for s in judged}
            cells = []
            for sid in stalls:
                s = by_id.get(sid)
                if s is None:
                    cells.append("-")
                else:
                    state = "occupied" if s.get("occupied") else "free"
                    p = s.get("p_occupied")
                    cells.append(f"{state} {p:.2f}" if isinstance(p, int | float) else state)
            line += "  " + "  ".join(f"{c:>12}" for c in cells)
        if signed:
            line += f"  {v}"
        lines.append(line)
    return lines


def run(args: argparse.Namespace) -> int:
    from agent.io.atomic import atomic_output
    from agent.messages import encode

    since = parse_time(args.since, "--since") if args.since else None
    until = parse_time(args.until, "--until") if args.until else None
    keys = None
    if args.keys:
        from agent.fusion.auth import load_keys

        keys = load_keys(args.keys)
    msgs = [m for _, m in read_all(args.files) if keep(m, args, since, until)]
    verdicts = [verdict(m, keys) if keys is not None else None for m in msgs]
    if args.format == "table":
        data = "\n".join(table_lines(list(zip(msgs, verdicts, strict=True)), args.stall)) + "\n"
        data = data.encode()
    else:
        data = b"".join(encode(m, args.format) for m in msgs)
    if args.out:
        out = Path(args.out)
        try:
            with atomic_output(out) as f:
                f.write(data)
        except OSError as e:
            raise InputError(out, f"cannot write: {e.strerror or e}") from None
    else:
        if args.format == "msgpack" and sys.stdout.isatty():
            raise InputError(None, "msgpack is binary: give --out FILE or pipe it")
        sys.stdout.buffer.write(data)
        sys.stdout.flush()
    print(f"parkagent messages: {len(msgs)} messages", file=sys.stderr, end="")
    if keys is None:
        print(file=sys.stderr)
        return 0
    counts = {k: verdicts.count(k) for k in (OK, FORGED, UNSIGNED, NO_KEY)}
    print(
        "; signatures: " + ", ".join(f"{n} {k}" for k, n in counts.items() if n),
        file=sys.stderr,
    )
    return 0 if counts[OK] == len(msgs) else 1
