"""``parkagent fuse``: the fusion service in one process.

One thread ingests: it waits on the datagram sockets, drains what is queued (up to a
batch), checks and fuses each message and commits the batch in one SQLite transaction;
every ``spool_interval_s`` it reads new records from the spool directories the same way.
A second thread serves HTTP (``agent.backend.http``: the map page, ``/free``, the GeoJSON)
from read-only views of the database: after each commit the ingest thread records which
stalls changed (``mapview.ChangeLog``); a request first brings the page's belief arrays
(``mapview.BeliefTable``) up to date by reading those stalls' rows. The GeoJSON file is
rewritten (atomically) every ``geojson_interval_s`` while anything changes, and at exit.

Signals: SIGTERM / SIGINT stop after the current batch; SIGHUP reloads the key file (it
is also reloaded when its modification time changes). Under systemd (Type=notify) it
sends READY=1 once the sockets are bound, and watchdog pings from the ingest loop.

A message is accepted once its batch has committed; the counters that ``/stats`` shows
are the committed ones, so whatever it reports survives a SIGKILL of the process.
"""

from __future__ import annotations

import contextlib
import json
import selectors
import signal
import sqlite3
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from agent.backend.freespace import FreeQuery, rank_free
from agent.backend.http import MapServer
from agent.backend.ingest import DEFAULT_RCVBUF, KINDS, DatagramSource, Ingestor, SpoolReader
from agent.backend.mapview import BeliefTable, ChangeLog, MapGeometry, view_doc
from agent.backend.mqtt import MqttSource
from agent.backend.store import FusionStore, open_reader, read_beliefs, read_counters
from agent.model import auth
from agent.model.belief import BeliefMap, StallModel
from agent.model.calibration import Calibration
from agent.model.errors import InputError
from agent.model.geojson import build_geojson, dumps, write_geojson
from agent.model.sdnotify import Notifier
from agent.model.state import default_state_dir


@dataclass
class ServiceConfig:
    db: Path
    calibration: Calibration
    keys_path: Path | None = None
    keys: dict[str, bytes] | None = None  # instead of a key file (tests, the simulation)
    stall_map: object | None = None  # agent.model.stallmap.StallMap
    udp: list[str] = field(default_factory=list)
    unix: list[str] = field(default_factory=list)
    mqtt: list[str] = field(default_factory=list)  # mqtt://HOST:PORT/topic/filter
    mqtt_client_id: str = "parkagent-fuse"
    spool: list[Path] = field(default_factory=list)
    http: str | None = None
    geojson_out: Path | None = None
    geojson_interval_s: float = 5.0
    spool_interval_s: float = 1.0
    spool_settle_s: float = 60.0
    batch: int = 256
    max_future_s: float | None = 600.0
    max_age_s: float | None = 7 * 86400.0  # a week: a car's spool synced after a weekend
    rcvbuf_bytes: int = DEFAULT_RCVBUF  # each datagram socket's receive queue, asked for
    map_time: str = "now"  # "now": wall clock; "latest": the newest observation's time
    clock: Callable[[], float] = time.time


def stall_model_lookup(cal: Calibration, stall_map) -> Callable[[str], StallModel]:
    """stall_id -> its kind's model (the pooled one for stalls the map does not know)."""
    return cal.model_lookup(stall_map.kind_by_id() if stall_map is not None else None)


class FusionService:
    def __init__(self, cfg: ServiceConfig, log=None):
        self.cfg = cfg
        self.log = log or (lambda text: print(f"parkagent fuse: {text}", file=sys.stderr))
        self.model_for = stall_model_lookup(cfg.calibration, cfg.stall_map)
        self._keys_mtime = None
        keys = cfg.keys if cfg.keys is not None else self._load_keys()
        self.store = FusionStore(cfg.db)
        self.sources: list[DatagramSource] = []
        self.http = None
        self._stop = False
        self._reload = False
        self._dirty = True
        self._next_geojson = 0.0
        self._latest_t = None
        self.started = time.time()
        self.storage_errors = 0
        self._last_commit_ok = True
        try:
            self.beliefs = BeliefMap(self.model_for)
            stall_ids = set(cfg.stall_map.ids) if cfg.stall_map is not None else None
            self.ingestor = Ingestor(
                self.store,
                keys,
                self.beliefs,
                stall_ids,
                clock=cfg.clock,
                max_future_s=cfg.max_future_s,
                max_age_s=cfg.max_age_s,
            )
            self.restored = self.ingestor.restore()
            # What the page and /free read, kept up to date by the change log.
            self.geometry = MapGeometry.from_stall_map(cfg.stall_map)
            self.table = BeliefTable(self.geometry, self.model_for)
            self.changes = ChangeLog()
            self._changes_lock = threading.Lock()  # the ingest thread records, HTTP reads
            self._table_lock = threading.Lock()  # HTTP threads bring the table up to date
            self._table_cursor: str | None = None
            self._reader: sqlite3.Connection | None = None
            self._latest_t = max((b.t for b in self.beliefs.beliefs.values() if b.t), default=None)
            self.spool = SpoolReader(cfg.spool, settle_s=cfg.spool_settle_s, batch=cfg.batch)
            for spec in cfg.udp:
                src = self._source("udp", spec)
                self.sources.append(src)
                if src.rcvbuf_bytes < cfg.rcvbuf_bytes:
                    self.log(
                        f"udp {src.address}: the kernel granted a receive queue of "
                        f"{src.rcvbuf_bytes} bytes (asked {cfg.rcvbuf_bytes}): bursts beyond it "
                        "are dropped (counted in /stats); raise net.core.rmem_max"
                    )
            for spec in cfg.unix:
                self.sources.append(self._source("unix", spec))
            for i, url in enumerate(cfg.mqtt):
                cid = cfg.mqtt_client_id + (f"-{i}" if i else "")
                self.sources.append(MqttSource(url, client_id=cid))
            if cfg.http:
                try:
                    self.http = MapServer(cfg.http, self)
                except ValueError as e:
                    raise InputError(cfg.http, str(e)) from None
                except OSError as e:
                    raise InputError(cfg.http, f"cannot bind HTTP: {e.strerror}") from None
        except BaseException:
            self.close()
            raise

    # -- set-up --------------------------------------------------------------------------

    def _source(self, kind: str, spec: str) -> DatagramSource:
        try:
            return DatagramSource(kind, spec, rcvbuf=self.cfg.rcvbuf_bytes)
        except ValueError as e:
            raise InputError(spec, str(e)) from None

    def _load_keys(self) -> dict[str, bytes]:
        path = self.cfg.keys_path
        if path is None:
            raise InputError(None, "no key file (--keys FILE)")
        keys = auth.load_keys(path)
        with contextlib.suppress(OSError):
            self._keys_mtime = path.stat().st_mtime_ns
        return keys

    def _maybe_reload_keys(self) -> None:
        path = self.cfg.keys_path
        if path is None:
            return
        try:
            mtime = path.stat().st_mtime_ns
        except OSError:
            return
        if not self._reload and mtime == self._keys_mtime:
            return
        self._reload = False
        try:
            self.ingestor.keys = self._load_keys()
            self.log(f"keys reloaded: {len(self.ingestor.keys)} vehicles")
        except InputError as e:
            self._keys_mtime = mtime  # do not retry a broken file at every loop
            self.log(f"keeping the old keys: {e}")

    # -- views (any thread) --------------------------------------------------------------

    def map_time(self) -> float:
        if self.cfg.map_time == "latest" and self._latest_t is not None:
            return self._latest_t
        return self.cfg.clock()

    def map_doc(self, t: float | None = None) -> dict:
        conn = open_reader(self.cfg.db)
        try:
            rows = read_beliefs(conn)
        finally:
            conn.close()
        return build_geojson(
            rows,
            self.cfg.stall_map,
            self.model_for,
            self.map_time() if t is None else t,
            self.geometry.groups,
        )

    def map_bytes(self, t: float | None = None) -> bytes:
        return dumps(self.map_doc(t))

    def _sync_table(self, since: str | None = None) -> tuple[str, set[str] | None]:
        """Brings the belief arrays up to the change log's cursor (hold ``_table_lock``);
        returns that cursor and the stalls changed after ``since`` (None: all)."""
        with self._changes_lock:
            cursor, mine = self.changes.since(self._table_cursor)
            _, theirs = self.changes.since(since)
        if mine is None or mine:
            if self._reader is None:
                self._reader = open_reader(self.cfg.db)
            full = mine is None or len(mine) > len(self.geometry) // 4
            rows = read_beliefs(self._reader, None if full else mine)
            self.table.load(rows, full=full)
        self._table_cursor = cursor
        return cursor, theirs

    def view(self, since: str | None = None) -> dict:
        """``/view.json``: the whole map for the page, or what changed since its cursor."""
        with self._table_lock:
            cursor, changed = self._sync_table(since)
            idx = None if changed is None else self.table.indices(changed)
            return view_doc(self.table, self.map_time(), cursor, idx, self.cfg.map_time)

    def free(self, query: FreeQuery) -> dict:
        """``/free``: the stalls near a point ranked by P(free) on arrival."""
        with self._table_lock:
            self._sync_table()
            return rank_free(self.table, query, self.map_time())

    def stats(self) -> dict:
        conn = open_reader(self.cfg.db)
        try:
            counters = read_counters(conn)
            reports = int(conn.execute("SELECT COUNT(*) FROM reports").fetchone()[0])
            stalls = int(conn.execute("SELECT COUNT(*) FROM beliefs").fetchone()[0])
        finally:
            conn.close()
        kinds = {k: counters.get(k, 0) for k in KINDS}
        reasons = {k: v for k, v in sorted(counters.items()) if ": " in k}
        return {
            **kinds,
            "reasons": reasons,
            "reports_stored": reports,
            "stalls": stalls,
            "observations": counters.get("observations", 0),
            "stalls_not_in_map": counters.get("stalls not in map", 0),
            "storage_errors": self.storage_errors,
            "quarantined": counters.get("quarantined", 0),
            "unprocessable": self.ingestor.failures,
            "sources": {s.kind + ":" + s.address: s.received for s in self.sources},
            # Datagrams the kernel dropped (receive queue full) and the queue it granted.
            "dropped": {
                s.kind + ":" + s.address: s.update_drops()
                for s in self.sources
                if hasattr(s, "update_drops")
            },
            "rcvbuf_bytes": {
                s.kind + ":" + s.address: s.rcvbuf_bytes
                for s in self.sources
                if hasattr(s, "rcvbuf_bytes")
            },
            "spool_dirs": [str(d) for d in self.cfg.spool],
            "http": self.http.counters() if self.http is not None else None,
            "uptime_s": round(time.time() - self.started, 1),
        }

    def ready_info(self) -> dict:
        return {
            "event": "ready",
            "db": str(self.cfg.db),
            "restored_stalls": self.restored,
            "udp": [s.address for s in self.sources if s.kind == "udp"],
            "unix": [s.address for s in self.sources if s.kind == "unix"],
            "mqtt": [s.address for s in self.sources if s.kind == "mqtt"],
            "spool": [str(d) for d in self.cfg.spool],
            "http": self.http.url if self.http is not None else None,
            "geojson": str(self.cfg.geojson_out) if self.cfg.geojson_out else None,
        }

    # -- the ingest loop -----------------------------------------------------------------

    def _commit(self, work: Callable[[], int]) -> int:
        """Runs ``work`` in one transaction. A storage failure (a full disk) rolls the batch
        back, counts it and rebuilds the beliefs from what is stored: the in-memory map
        must never hold what the database does not."""
        self._last_commit_ok = False
        try:
            with self.store.transaction():
                n = work()
        except sqlite3.Error as e:
            self.storage_errors += 1
            self.log(f"storage error, batch not accepted: {e}")
            self.ingestor.take_changed()
            with self._changes_lock:
                self.changes.reset()  # every page reloads what is stored
            with contextlib.suppress(sqlite3.Error):
                self.ingestor.rebuild()
            return 0
        self._last_commit_ok = True
        changed = self.ingestor.take_changed()
        if changed:
            with self._changes_lock:
                self.changes.record(changed)
        if n:
            self._dirty = True
        return n

    def ingest_datagrams(self, ready: list[DatagramSource]) -> int:
        batch = []
        for src in ready:
            batch += [(src, d, trunc) for d, trunc in src.recv_batch(self.cfg.batch)]
        if not batch:
            return 0
        return self.ingest_batch(batch, ready)

    def ingest_batch(self, batch: list[tuple], ready: list | None = None) -> int:
        """(source, bytes, truncated) received: checked, fused and committed as one
        transaction; a message that fails is counted and isolated, the others stay."""
        failures = self.ingestor.failures

        def work() -> int:
            for src, data, trunc in batch:
                if trunc:
                    self.ingestor.reject("malformed", "datagram too big")
                else:
                    self.ingestor.submit(data, src.kind)
            return len(batch)

        n = self._commit(work)
        if self.ingestor.failures > failures:
            self.log(
                f"{self.ingestor.failures - failures} message(s) could not be processed, "
                f"quarantined (last: {self.ingestor.last_failure})"
            )
        for src in ready if ready is not None else {s for s, _, _ in batch}:
            # A broker's messages are acknowledged only once they are committed.
            if self._last_commit_ok and hasattr(src, "committed"):
                src.committed()
            elif hasattr(src, "rolled_back"):
                src.rolled_back()
        return n

    def ingest_spool(self) -> int:
        total = 0
        while True:
            n = self._commit(lambda: self.spool.scan(self.ingestor))
            total += n
            if n < self.spool.batch:
                return total

    def write_geojson(self) -> None:
        if self.cfg.geojson_out is None:
            return
        try:
            write_geojson(self.cfg.geojson_out, self.map_doc())
        except OSError as e:
            self.log(f"cannot write {self.cfg.geojson_out}: {e.strerror}")

    def _update_latest(self) -> None:
        ts = [b.t for b in self.beliefs.beliefs.values() if b.t is not None]
        self._latest_t = max(ts) if ts else None

    def run(self, once: bool = False, ready_out=None) -> int:
        """Serves until SIGTERM / SIGINT; ``once``: reads the spool directories, writes the
        map and returns (a batch import)."""
        if once:
            n = self.ingest_spool()
            self._update_latest()
            self.write_geojson()
            return n
        notifier = Notifier.from_env()
        old = {}

        def on_stop(signum, frame):
            self._stop = True

        def on_hup(signum, frame):
            self._reload = True

        for sig, fn in (
            (signal.SIGTERM, on_stop),
            (signal.SIGINT, on_stop),
            (signal.SIGHUP, on_hup),
        ):
            with contextlib.suppress(ValueError):  # not the main thread (tests)
                old[sig] = signal.signal(sig, fn)
        sel = selectors.DefaultSelector()
        for s in self.sources:
            sel.register(s.sock, selectors.EVENT_READ, s)
        if self.http is not None:
            with self._table_lock:
                self._sync_table()  # the first page and query need not load the map
            self.http.start()
        if self.cfg.spool:
            self.ingest_spool()
        self.write_geojson()
        if ready_out is not None:
            ready_out.write(json.dumps(self.ready_info()) + "\n")
            ready_out.flush()
        notifier.ready(f"fusing: {len(self.sources)} sockets, {len(self.cfg.spool)} spools")
        next_spool = time.monotonic() + self.cfg.spool_interval_s
        try:
            while not self._stop:
                now = time.monotonic()
                timeout = max(0.0, min(next_spool - now, 0.5))
                events = sel.select(timeout) if self.sources else time.sleep(timeout) or []
                ready = [key.data for key, _ in events]
                if ready:
                    self.ingest_datagrams(ready)
                now = time.monotonic()
                if self.cfg.spool and now >= next_spool:
                    self.ingest_spool()
                    next_spool = now + self.cfg.spool_interval_s
                if now >= self._next_geojson and self._dirty:
                    self._dirty = False
                    self._update_latest()
                    self.write_geojson()
                    self._next_geojson = now + self.cfg.geojson_interval_s
                self._maybe_reload_keys()
                notifier.tick()
        finally:
            notifier.stopping()
            sel.close()
            for sig, fn in old.items():
                with contextlib.suppress(ValueError, TypeError):
                    signal.signal(sig, fn)
        self._update_latest()
        self.write_geojson()
        return 0

    def close(self) -> None:
        if self.http is not None:
            with contextlib.suppress(Exception):
                self.http.stop()
            self.http = None
        for s in self.sources:
            s.close()
        self.sources = []
        if getattr(self, "_reader", None) is not None:
            with contextlib.suppress(sqlite3.Error):
                self._reader.close()
            self._reader = None
        self.store.close()

    def __enter__(self) -> FusionService:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def default_db_path() -> Path:
    return default_state_dir() / "fusion.sqlite"
