"""Ingestion: occupancy messages in, checked, fused and stored; rejects counted by kind.

Every message, whatever carried it, goes through ``Ingestor.submit`` and gets one verdict:

- ``malformed``: not one msgpack map, or not an occupancy message (docs/formats.md
  §6 (messages): schema, vehicle_id, seq, segment times, stall judgements) — the reason is
  counted too;
- ``unknown_vehicle``: its vehicle_id has no key in the key file;
- ``forged``: no ``hmac`` or a wrong one (``agent.model.auth``);
- ``stale``: genuine but too old to be fused: its segment ended more than ``max_age_s``
  before the clock (a message dated 1970), or before what the map still keeps of one of
  its stalls (``BeliefMap.retains``: fusing it would rebuild the stall's belief from less
  than the map knows). A late message within that window is fused in its place in time:
  it never overwrites a newer belief (``BeliefMap.observe``);
- ``replayed``: a report with this (vehicle_id, seq) is stored already (seq counts up per
  vehicle and never repeats, docs/formats.md §6 (messages), so a second one is a replay, or the
  same message once over the air and once from the spool);
- ``accepted``: stored, and its stall judgements fused into the beliefs.

The checks run in that order, so an unsigned or forged message cannot make a genuine
report count as a replay, and nothing a forger sends reaches the beliefs.

Sources: ``DatagramSource`` (a bound UDP or Unix datagram socket: one message per
datagram, as ``agent.car.sinks.datagram`` sends them) and ``SpoolReader`` (spool files, as
``agent.car.sinks.spool`` writes them on the vehicle, copied or synced into a directory the
service watches; read incrementally, the read offset kept in the database).
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import sqlite3
import stat
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from agent.backend.store import FusionStore
from agent.model import auth
from agent.model.belief import Belief, BeliefMap
from agent.model.bounds import MAX_RECORD_BYTES, frame_records, starts_map, unpack_record
from agent.model.errors import InputError
from agent.model.messages import validate_message

MAX_DATAGRAM = 65536
KINDS = ("accepted", "malformed", "unknown_vehicle", "forged", "replayed", "stale")
# Sources whose records are durable (a file, a broker's queue): a record that cannot be
# processed is kept in the quarantine table, or it would come back at every start.
DURABLE_SOURCES = frozenset(("spool", "mqtt"))
# A spool file is read this much at a time: a record is at most bounds.MAX_RECORD_BYTES.
READ_WINDOW_BYTES = 4 * MAX_RECORD_BYTES
QUARANTINE_BYTES = 65536  # what is kept of a damaged spool file's rest


# ---------------------------------------------------------------------- validation


def validate(msg, tree_checked: bool = False) -> str | None:
    """None for a well-formed occupancy message, else why not (``agent.model.messages``)."""
    return validate_message(msg, tree_checked)


def decode_datagram(data: bytes) -> tuple[object, str | None]:
    """(the one msgpack object of a datagram, None) or (None, why it is not one): decoded
    with ``agent.model.bounds``' size, depth and type limits, so nothing after it recurses or
    allocates beyond the datagram's own size."""
    if not data:
        return None, "empty datagram"
    return unpack_record(data)


# ------------------------------------------------------------------------ ingestor


@dataclass(frozen=True)
class Verdict:
    kind: str  # one of KINDS
    reason: str = ""
    vehicle_id: str | None = None
    seq: int | None = None


class Ingestor:
    """Checks, stores and fuses messages. ``submit`` must run inside
    ``store.transaction()``; what it counted becomes visible (and durable) at commit.

    ``keys`` (vehicle_id -> key) may be replaced at any time (a reloaded key file).
    ``stall_ids``: the map's stalls; a judgement of any other stall is still fused (the
    map may be older than the vehicles') and counted as "stall not in map".
    ``max_future_s``: a segment ending further than this ahead of ``clock()`` is malformed
    (a vehicle with a broken clock would otherwise pin the beliefs in the future).
    ``max_age_s``: a segment ending longer than this before ``clock()`` is stale (None:
    no age limit, for replays of old trips and simulations on their own clock).
    """

    def __init__(
        self,
        store: FusionStore,
        keys: dict[str, bytes],
        beliefs: BeliefMap,
        stall_ids: set[str] | None = None,
        clock: Callable[[], float] = time.time,
        max_future_s: float | None = 600.0,
        max_age_s: float | None = None,
    ):
        self.store = store
        self.keys = keys
        self.beliefs = beliefs
        beliefs.keep_revisions = True  # earlier observations weighed again are stored
        self.stall_ids = stall_ids
        self.clock = clock
        self.max_future_s = max_future_s
        self.max_age_s = max_age_s
        self.session: Counter[str] = Counter()  # this process's verdicts (committed or not)
        self.failures = 0  # messages whose processing raised (isolated, quarantined)
        self.last_failure: str | None = None
        self.changed: set[str] = set()  # stalls whose stored belief changed (take_changed)

    def restore(self) -> int:
        """Loads the beliefs and their recent history from the database (after a start)."""
        n = 0
        for sid, p, t, nobs, last_judged, _, _ in self.store.beliefs():
            b = Belief(
                float(p),
                None if t is None else float(t),
                int(nobs),
                None if last_judged is None else bool(last_judged),
            )
            horizon = self.beliefs.model_for(sid).markov.horizon_s()
            hist = []
            if b.t is not None:
                since = b.t - horizon if math.isfinite(horizon) else -math.inf
                hist = self.store.history(sid, since)
            self.beliefs.restore(sid, b, hist)
            n += 1
        # The recent messages, to be weighed again when later ones come.
        latest = max((b.t for b in self.beliefs.beliefs.values() if b.t is not None), default=None)
        if latest is not None:
            horizons = [
                self.beliefs.model_for(sid).markov.horizon_s() for sid in self.beliefs.beliefs
            ]
            since = latest - min(max(horizons, default=0.0), 86400.0)
            for key, (t, stalls) in self.store.recent_messages(since).items():
                self.beliefs.restore_message(key, t, stalls)
        return n

    def take_changed(self) -> set[str]:
        """The stalls whose stored belief changed since the last call (the service calls
        it after each commit: the map page's change cursor)."""
        out, self.changed = self.changed, set()
        return out

    def _count(self, kind: str, reason: str = "") -> None:
        self.store.bump(kind)
        if reason:
            self.store.bump(f"{kind}: {reason}")
        self.session[kind] += 1

    def reject(self, kind: str, reason: str, vid=None, seq=None) -> Verdict:
        self._count(kind, reason)
        return Verdict(kind, reason, vid, seq)

    def quarantine(self, source: str, reason: str, data: bytes) -> None:
        """Keeps a record that could not be processed (counted as "quarantined")."""
        self.store.quarantine(self.clock(), source, reason, data)
        self.store.bump("quarantined")

    def rebuild(self) -> None:
        """The in-memory beliefs again from what the database holds (after a rollback):
        they must never hold what the database does not."""
        self.beliefs.clear()
        self.restore()

    def _replay_reason(self, msg: dict) -> str:
        """A copy of the stored report (the same report over the air and from the spool,
        or a captured message sent again) or, worse, the seq used again for other content
        (a vehicle whose seq counter went back, or a leaked key)."""
        body = self.store.report_body(msg["vehicle_id"], msg["seq"])
        stored = unpack_record(body)[0] if body is not None else None
        same = stored is not None and stored == msg
        return "copy of a stored report" if same else "seq reused for other content"

    def submit(self, data: bytes, source: str, decode_error: str | None = None) -> Verdict:
        """One message: its bytes as received (``decode_error``: the source could not even
        frame them). Whatever the bytes, this returns a verdict: a message whose processing
        fails (a bug of ours, or input nothing above foresaw) is rolled back alone, counted
        as malformed and quarantined; the other messages of the batch stay. A storage
        error (sqlite3.Error: a full disk) is the batch's, and is raised."""
        self.store.savepoint()
        try:
            verdict = self._submit(data, source, decode_error)
        except sqlite3.Error:
            raise
        except Exception as e:  # noqa: BLE001 - isolate whatever one message does
            self.store.rollback_savepoint()
            self.failures += 1
            self.last_failure = f"{type(e).__name__}: {e}"[:200]
            self.rebuild()  # the beliefs may have been half updated
            reason = f"unprocessable ({type(e).__name__})"
            self.quarantine(source, reason, data)
            return self.reject("malformed", reason)
        self.store.release_savepoint()
        return verdict

    def _submit(self, data: bytes, source: str, decode_error: str | None) -> Verdict:
        if decode_error is None:
            msg, decode_error = decode_datagram(data)
        if decode_error is None:
            decode_error = validate(msg, tree_checked=True)
        if decode_error is not None:
            if source in DURABLE_SOURCES:
                self.quarantine(source, decode_error, data)
            return self.reject("malformed", decode_error)
        vid, seq = msg["vehicle_id"], msg["seq"]
        seg = msg["segment"]
        t_end = float(seg["t_end"])
        if self.max_future_s is not None and t_end > self.clock() + self.max_future_s:
            return self.reject("malformed", "segment ends in the future", vid, seq)
        key = self.keys.get(vid)
        if key is None:
            return self.reject("unknown_vehicle", "no key for the vehicle", vid, seq)
        if auth.FIELD not in msg:
            return self.reject("forged", "not signed", vid, seq)
        if not auth.verify(msg, key):
            return self.reject("forged", "bad hmac", vid, seq)
        if self.max_age_s is not None and t_end < self.clock() - self.max_age_s:
            return self.reject("stale", "older than the age limit", vid, seq)
        if not all(self.beliefs.retains(s["id"], t_end) for s in msg["stalls"]):
            return self.reject("stale", "older than the map keeps of its stalls", vid, seq)
        stalls = msg["stalls"]
        if not self.store.insert_report(
            vid, seq, self.clock(), float(seg["t_start"]), t_end, source, len(stalls), data
        ):
            return self.reject("replayed", self._replay_reason(msg), vid, seq)
        # A late message (older than a stall's newest observation) is fused in its place in
        # time; the stall's last judgement and vehicle stay the newest message's.
        newest = {s["id"]: self.beliefs.belief(s["id"]).t for s in stalls}
        obs, rows, late = [], [], []
        for s, f in zip(stalls, self.beliefs.fuse_message(msg), strict=True):
            b = f.belief
            obs.append(
                (f.stall_id, t_end, int(s["occupied"]), s.get("p_occupied"), vid, seq)
                + (f.l_occ, f.l_free, f.weight)
            )
            t_before = newest[f.stall_id]
            if t_before is not None and t_end < t_before:
                late.append((b.p_occupied, b.t, b.observations, f.stall_id))
            else:
                rows.append(
                    (f.stall_id, b.p_occupied, b.t, b.observations, int(s["occupied"]), vid, seq)
                )
        self.store.insert_observations(obs)
        self.store.put_beliefs(rows)
        if late:
            self.store.revise_beliefs(late)
            self.store.bump("late", 1)
        self.changed.update(r[0] for r in rows)
        self.changed.update(r[3] for r in late)
        revs = self.beliefs.take_revisions()
        if revs:
            # Earlier messages weighed again: their observations and their stalls' beliefs.
            self.store.revise_observations(
                (r.l_occ, r.l_free, r.weight, r.stall_id, r.t, r.key[0], r.key[1]) for r in revs
            )
            mine = {s["id"] for s in stalls}
            revised = sorted({r.stall_id for r in revs} - mine)
            self.changed.update(revised)
            self.store.revise_beliefs(
                (b.p_occupied, b.t, b.observations, sid)
                for sid in revised
                for b in [self.beliefs.belief(sid)]
            )
        if self.stall_ids is not None:
            unknown = sum(1 for s in stalls if s["id"] not in self.stall_ids)
            if unknown:
                self.store.bump("stalls not in map", unknown)
        self.store.bump("observations", len(stalls))
        self._count("accepted")
        return Verdict("accepted", "", vid, seq)


# ------------------------------------------------------------------ datagram sources


def parse_udp_address(text: str) -> tuple[int, tuple]:
    """'HOST:PORT', '[V6]:PORT' or udp://... -> (family, sockaddr). Numeric hosts only."""
    spec = text if "://" in text else f"udp://{text}"
    parts = urlsplit(spec)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme != "udp" or parts.hostname is None or port is None:
        raise ValueError(f"{text}: expected HOST:PORT (numeric host), e.g. 127.0.0.1:5005")
    try:
        info = socket.getaddrinfo(
            parts.hostname, port, 0, socket.SOCK_DGRAM, 0, socket.AI_NUMERICHOST
        )
    except socket.gaierror:
        raise ValueError(f"{text}: the host must be a numeric IP address") from None
    return info[0][0], info[0][4]


def _unix_address(text: str) -> str | bytes:
    spec = text[len("unix://") :] if text.startswith("unix://") else text
    if spec.startswith("@"):
        return b"\0" + spec[1:].encode()
    if not spec:
        raise ValueError(f"{text}: expected a socket path or @abstract-name")
    return spec


# Linux's values (the socket module names neither).
SO_RXQ_OVFL = 40  # each datagram carries the socket's count of datagrams dropped so far
SO_RCVBUFFORCE = 33  # SO_RCVBUF beyond net.core.rmem_max, with CAP_NET_ADMIN
# The receive queue: a fleet's spools flushed at once must wait there, not be dropped.
# 16 MiB holds ~16,000 messages of 1 KB (the kernel counts twice the payload).
DEFAULT_RCVBUF = 16 << 20
_OVFL_SPACE = socket.CMSG_SPACE(4)


class DatagramSource:
    """A bound datagram socket, read without blocking. ``rcvbuf_bytes`` is the receive
    queue the kernel granted (``net.core.rmem_max`` caps what an unprivileged process
    gets); ``dropped`` the datagrams the kernel dropped because it was full (SO_RXQ_OVFL:
    the count rides along with each datagram read, so it is known at the next one)."""

    def __init__(self, kind: str, spec: str, rcvbuf: int = DEFAULT_RCVBUF):
        self.kind = kind
        self.spec = spec
        self.received = 0
        self.dropped = 0
        self._path: str | None = None
        if kind == "udp":
            family, addr = parse_udp_address(spec)
            sock = socket.socket(family, socket.SOCK_DGRAM)
        elif kind == "unix":
            addr = _unix_address(spec)
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            if isinstance(addr, str):
                with contextlib.suppress(FileNotFoundError):
                    if stat.S_ISSOCK(os.lstat(addr).st_mode):
                        os.unlink(addr)  # a socket file left by an earlier run
                self._path = addr
        else:
            raise ValueError(f"unknown datagram source kind {kind!r}")
        try:
            self.rcvbuf_bytes = _size_rcvbuf(sock, rcvbuf)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            sock.bind(addr)
            sock.setblocking(False)
        except OSError as e:
            sock.close()
            raise InputError(spec, f"cannot bind the {kind} socket: {e.strerror}") from None
        self.sock = sock

    def update_drops(self) -> int:
        """The drops counted so far, the kernel asked again (a UDP socket's count is in
        /proc at once; SO_RXQ_OVFL's arrives with the next datagram)."""
        if self.kind == "udp":
            n = _proc_drops(self.sock)
            if n is not None:
                self.dropped = max(self.dropped, n)
        return self.dropped

    @property
    def address(self) -> str:
        """The bound address as a person (or a test) would name it."""
        a = self.sock.getsockname()
        if self.kind == "udp":
            host, port = a[0], a[1]
            return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        if isinstance(a, bytes):
            return "@" + a[1:].decode(errors="replace")
        return a

    def fileno(self) -> int:
        return self.sock.fileno()

    def recv_batch(self, max_n: int) -> list[tuple[bytes, bool]]:
        """Up to ``max_n`` waiting datagrams: (bytes, truncated)."""
        out = []
        for _ in range(max_n):
            try:
                data, anc, flags, _ = self.sock.recvmsg(MAX_DATAGRAM, _OVFL_SPACE)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break  # ECONNREFUSED from an ICMP error on a UDP socket: nothing to read
            for level, typ, value in anc:
                if level == socket.SOL_SOCKET and typ == SO_RXQ_OVFL and len(value) >= 4:
                    self.dropped = max(self.dropped, int.from_bytes(value[:4], "little"))
            out.append((data, bool(flags & socket.MSG_TRUNC)))
        self.received += len(out)
        return out

    def close(self) -> None:
        self.sock.close()
        if self._path is not None:
            with contextlib.suppress(OSError):
                os.unlink(self._path)


def _proc_drops(sock: socket.socket) -> int | None:
    """The kernel's count of datagrams dropped at this UDP socket (/proc/net/udp's
    ``drops``, found by the socket's inode), or None where there is no such file."""
    try:
        inode = str(os.fstat(sock.fileno()).st_ino)
    except OSError:
        return None
    for name in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(name) as f:
                next(f, None)
                for line in f:
                    parts = line.split()
                    if len(parts) >= 13 and parts[9] == inode:
                        return int(parts[12])
        except (OSError, ValueError):
            continue
    return None


def _size_rcvbuf(sock: socket.socket, want: int) -> int:
    """Asks for a receive queue of ``want`` bytes (beyond rmem_max where the process may)
    and returns what the kernel granted (it doubles the value for its bookkeeping)."""
    for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, want)
            break
        except OSError:
            continue
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


# ---------------------------------------------------------------------- spool files


class SpoolReader:
    """Reads new records from the spool files under some directories.

    A file is read from where the last scan stopped (``spool_progress`` in the database,
    committed with the reports it yielded). A record cut off at the end of a file is left
    for the next scan, since the writer may be writing it; if the file has not changed for
    ``settle_s`` the tail is torn for good (a crash on the vehicle) and counted once as
    malformed. A record that is not a map, or bytes that are not msgpack, end the file's
    usable part (the spool writer starts a new file after a failed write): counted once as
    malformed, and the first 64 KiB of it quarantined. A map record that cannot be
    processed (nesting, key types or sizes beyond ``agent.model.bounds``' limits, an invalid
    message) is malformed and quarantined on its own, and the next record read. A file
    replaced by another of the same name (new inode) or truncated is read again from the
    start; its records then count as replays.
    """

    def __init__(self, directories: list[Path], settle_s: float = 60.0, batch: int = 500):
        self.directories = [Path(d) for d in directories]
        self.settle_s = settle_s
        self.batch = batch
        self.files_seen = 0

    def _read_file(
        self, ingestor: Ingestor, path: Path, offset: int, done: int
    ) -> tuple[int, bool, int]:
        """Submits the file's whole records from ``offset`` (a window of the file at a
        time: memory is bounded whatever the file's size) until the batch is full.
        Returns (bytes consumed after offset, torn for good, records done)."""
        pos = 0
        try:
            f = open(path, "rb")  # noqa: SIM115 - closed below
        except OSError:
            return 0, False, done
        with f:
            while done < self.batch:
                try:
                    f.seek(offset + pos)
                    data = f.read(READ_WINDOW_BYTES)
                except OSError:
                    return pos, False, done
                if not data:
                    return pos, False, done
                spans, broken = frame_records(data, self.batch - done)
                used = 0
                for start, end in spans:
                    if not starts_map(data, start):
                        broken = True  # not a record of ours: the zeros of a torn file
                        break
                    ingestor.submit(data[start:end], "spool")
                    used = end
                    done += 1
                pos += used
                too_big = not spans and len(data) == READ_WINDOW_BYTES
                if broken or too_big:
                    # The rest of the file does not frame: the spool writer starts a new
                    # file after a failed write, so nothing good follows in this one.
                    why = "spool: damaged record"
                    ingestor.quarantine("spool", why, data[used : used + QUARANTINE_BYTES])
                    ingestor.reject("malformed", why)
                    return pos, True, done
                if used == 0 or len(data) < READ_WINDOW_BYTES:
                    return pos, False, done  # the end of what is written (so far)
        return pos, False, done

    def files(self) -> list[Path]:
        out = []
        for d in self.directories:
            try:
                out.extend(p for p in d.rglob("*.msgpack") if p.is_file())
            except OSError:
                continue  # the directory vanished (an unmounted share): next scan
        return sorted(out)

    def scan(self, ingestor: Ingestor, now: float | None = None) -> int:
        """Processes up to ``batch`` records; returns how many. Run inside a transaction.
        Call again while it returns ``batch``."""
        store = ingestor.store
        now = time.time() if now is None else now
        done = 0
        files = self.files()
        self.files_seen = len(files)
        for path in files:
            if done >= self.batch:
                break
            try:
                st = path.stat()
            except OSError:
                continue
            key = str(path.resolve())
            prog = store.spool_progress(key)
            offset, torn = 0, False
            if prog is not None:
                dev, ino, p_off, p_size, p_torn = prog
                if (dev, ino) == (st.st_dev, st.st_ino) and st.st_size >= p_off:
                    offset, torn = p_off, bool(p_torn)
                    if torn or (st.st_size == p_size and offset == st.st_size):
                        continue
            if st.st_size == offset:
                continue
            pos, torn, done = self._read_file(ingestor, path, offset, done)
            # An incomplete record at the end: the writer's next bytes, or torn for good
            # once the file has stopped changing.
            tail = not torn and offset + pos < st.st_size and done < self.batch
            if tail and now - st.st_mtime > self.settle_s:
                ingestor.reject("malformed", "spool: torn tail")
                torn = True
            store.set_spool_progress(key, st.st_dev, st.st_ino, offset + pos, st.st_size, torn)
        return done
