"""Where occupancy messages go: the durable spool, datagram targets, stdout, and the file a
replay writes (agent.car.sinks.file).

Every sink has the same three methods (``Sink``). ``MultiSink`` fans one message out to
several, spool first: a message is on disk (fsync'ed) before any copy leaves the vehicle,
so whatever the network does, the spool has it. ``sinks_from_config`` builds the fan-out
from the ``[sinks]`` table of the daemon's config file (systemd/parkagent.toml.example).
"""

from __future__ import annotations

import contextlib
import errno as errno_mod
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Protocol, runtime_checkable

from agent.model.errors import InputError

# The [sinks] table's keys (systemd/parkagent.toml.example); agent.car.config checks a file
# against them (with the line and the nearest key) before the sinks are built.
SINK_KEYS = frozenset(
    {
        "spool",
        "spool_dir",
        "spool_max_bytes",
        "spool_file_bytes",
        "spool_fsync",
        "udp",
        "unix",
        "stdout",
        "max_datagram",
    }
)


@runtime_checkable
class Sink(Protocol):
    def write(self, msg: dict) -> None:
        """Deliver one message. Transient delivery failures are counted, not raised."""

    def flush(self) -> None: ...

    def close(self) -> None: ...


def errno_name(e: OSError) -> str:
    """'ECONNREFUSED' rather than 111: counters are read by people."""
    if e.errno is None:
        return type(e).__name__
    return errno_mod.errorcode.get(e.errno, f"errno {e.errno}")


class MultiSink:
    """Writes each message to every sink in order. An OSError from one sink (a full disk
    under the spool) is counted under that sink's name and does not keep the message from
    the others: the agent keeps running and the counters tell the operator."""

    def __init__(self, sinks: list[tuple[str, Sink]]):
        self.sinks = list(sinks)
        self.errors: Counter[str] = Counter()
        self.written = 0

    def write(self, msg: dict) -> None:
        for name, sink in self.sinks:
            try:
                sink.write(msg)
            except OSError as e:
                self.errors[f"{name}: {errno_name(e)}"] += 1
        self.written += 1

    def flush(self) -> None:
        for name, sink in self.sinks:
            try:
                sink.flush()
            except OSError as e:
                self.errors[f"{name}: {errno_name(e)}"] += 1

    def close(self) -> None:
        for _, sink in self.sinks:
            # Closing is best effort: nothing more can be delivered anyway.
            with contextlib.suppress(OSError):
                sink.close()

    def stats(self) -> dict:
        """Counters of every sink, for the daemon's STATUS= line and its summary."""
        out: dict = {"written": self.written, "errors": dict(self.errors)}
        for name, sink in self.sinks:
            sink_stats = getattr(sink, "stats", None)
            if callable(sink_stats):
                out[name] = sink_stats()
        return out

    def __enter__(self) -> MultiSink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _as_list(value, key: str, where: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return list(value)
    raise InputError(where, f"[sinks] {key} must be a string or a list of strings")


def sinks_from_config(
    cfg: Mapping, state_dir: str | Path, where: str = "agent.toml", stdout=None
) -> MultiSink:
    """Builds the sinks of a ``[sinks]`` table (keys in systemd/parkagent.toml.example).

    ``spool_dir`` is relative to ``state_dir`` unless absolute; ``spool = false`` turns the
    spool off (the messages then exist only on the wire). A bad key or target is an
    InputError naming ``where``, so a typo stops the daemon at start, not silently later.
    """
    # (a) here: the sinks' modules import this package (a cycle at the top)
    from agent.car.sinks.datagram import DEFAULT_MAX_DATAGRAM, open_datagram_sink
    from agent.car.sinks.spool import DEFAULT_FILE_BYTES, DEFAULT_MAX_BYTES, SpoolSink
    from agent.car.sinks.stdout import StdoutSink

    unknown = sorted(set(cfg) - SINK_KEYS)
    if unknown:
        raise InputError(where, f"[sinks] unknown key(s): {', '.join(unknown)}")

    def _int(key: str, default: int) -> int:
        v = cfg.get(key, default)
        if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
            raise InputError(where, f"[sinks] {key} must be a positive integer")
        return v

    def _bool(key: str, default: bool) -> bool:
        v = cfg.get(key, default)
        if not isinstance(v, bool):
            raise InputError(where, f"[sinks] {key} must be true or false")
        return v

    sinks: list[tuple[str, Sink]] = []
    built: list[Sink] = []
    try:
        if _bool("spool", True):
            spool_dir = Path(cfg.get("spool_dir", "spool"))
            if not spool_dir.is_absolute():
                spool_dir = Path(state_dir) / spool_dir
            try:
                spool = SpoolSink(
                    spool_dir,
                    max_file_bytes=_int("spool_file_bytes", DEFAULT_FILE_BYTES),
                    max_total_bytes=_int("spool_max_bytes", DEFAULT_MAX_BYTES),
                    fsync=_bool("spool_fsync", True),
                )
            except ValueError as e:
                raise InputError(where, f"[sinks] {e}") from None
            built.append(spool)
            sinks.append(("spool", spool))
        max_datagram = _int("max_datagram", DEFAULT_MAX_DATAGRAM)
        for key in ("udp", "unix"):
            for url in _as_list(cfg.get(key), key, where):
                if not url.startswith(f"{key}://"):
                    raise InputError(where, f"[sinks] {key} target {url!r} must start {key}://")
                try:
                    sink = open_datagram_sink(url, max_datagram=max_datagram)
                except ValueError as e:
                    raise InputError(where, f"[sinks] {e}") from None
                built.append(sink)
                sinks.append((url, sink))
        if _bool("stdout", False):
            sinks.append(("stdout", StdoutSink(stdout)))
    except BaseException:
        for sink in built:
            sink.close()
        raise
    return MultiSink(sinks)
