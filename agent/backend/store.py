"""The fusion service's state in SQLite, in WAL mode: a restart or a crash loses nothing.

Tables:

- ``reports``: every accepted message, as the bytes received, keyed by (vehicle_id, seq):
  the key is what makes a replay (a vehicle's seq seen before) detectable, across
  restarts too.
- ``observations``: one row per stall judgement of an accepted report (stall, time,
  occupied, the reported p_occupied, and the likelihoods (l_occ, l_free) it was fused
  with and its message's weight, see ``agent.model.belief.BeliefMap.fuse_message``):
  the history from which a stall is recomputed when a report arrives late, and with
  which a restarted service goes on exactly where it stopped. (A database written before
  the likelihoods were kept gets the columns added; its old rows count with the plain
  model's likelihoods.)
- ``beliefs``: each stall's current belief (the fused map).
- ``counters``: accepted and rejected messages by kind and reason.
- ``quarantine``: records from a durable source (a spool file, the broker) that could not
  be processed, as received (the newest ``QUARANTINE_ROWS``), for someone to look at:
  they are counted and passed, so that they never stop the service or come back.
- ``spool_progress``: how far each spool file has been read, so that a restart goes on
  where it stopped instead of reading the files again.

A batch of messages is one transaction: its reports, observations, beliefs, counters and
spool offsets are committed together or not at all, so a SIGKILL at any instant leaves a
state in which every counted report is stored and no stored report is counted twice.
``synchronous=FULL`` makes the commit durable against a power loss as well, not only
against the process dying. A message is "accepted" once its batch has committed.

One writer per database: the service holds an exclusive flock on ``<db>.lock``. Readers
(the HTTP thread) open their own read-only connections; WAL lets them read the last
committed state while the writer writes.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sqlite3
from collections.abc import Iterable, Iterator
from pathlib import Path

from agent.model.errors import InputError

SCHEMA_VERSION = "1"
QUARANTINE_ROWS = 10000  # the newest kept; a flood of garbage cannot fill the disk
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS reports (
    vehicle_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    received_utc REAL NOT NULL,
    t_start REAL NOT NULL,
    t_end REAL NOT NULL,
    source TEXT NOT NULL,
    stalls INTEGER NOT NULL,
    body BLOB NOT NULL,
    PRIMARY KEY (vehicle_id, seq)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS observations (
    stall_id TEXT NOT NULL,
    t REAL NOT NULL,
    occupied INTEGER NOT NULL,
    p_reported REAL,
    vehicle_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    l_occ REAL,
    l_free REAL,
    weight REAL
);
CREATE INDEX IF NOT EXISTS observations_stall_t ON observations (stall_id, t);
CREATE TABLE IF NOT EXISTS beliefs (
    stall_id TEXT PRIMARY KEY,
    p_occupied REAL NOT NULL,
    t REAL,
    observations INTEGER NOT NULL,
    last_judged INTEGER,
    last_vehicle TEXT,
    last_seq INTEGER
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, n INTEGER NOT NULL) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS quarantine (
    id INTEGER PRIMARY KEY,
    received_utc REAL NOT NULL,
    source TEXT NOT NULL,
    reason TEXT NOT NULL,
    body BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS spool_progress (
    path TEXT PRIMARY KEY,
    dev INTEGER NOT NULL,
    ino INTEGER NOT NULL,
    offset INTEGER NOT NULL,
    size INTEGER NOT NULL,
    torn INTEGER NOT NULL DEFAULT 0
) WITHOUT ROWID;
"""


def _connect(path: str | Path, readonly: bool) -> sqlite3.Connection:
    if readonly:
        uri = Path(path).resolve().as_uri() + "?mode=ro"
        conn = sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False)
    else:
        conn = sqlite3.connect(str(path), isolation_level=None)
    conn.execute("PRAGMA busy_timeout = 5000")
    return conn


class FusionStore:
    """The writer's connection. Methods other than ``transaction`` expect to run inside
    one (the ingest loop opens a transaction per batch)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock_fd: int | None = None
        self.conn: sqlite3.Connection | None = None
        try:
            if self.path.parent and not self.path.parent.is_dir():
                self.path.parent.mkdir(parents=True, exist_ok=True)
            self._lock_fd = os.open(
                self.path.with_name(self.path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o600
            )
            try:
                fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise InputError(self.path, "the database is in use by another service") from None
            self.conn = _connect(self.path, readonly=False)
            mode = self.conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise InputError(self.path, f"cannot switch the database to WAL (got {mode})")
            self.conn.execute("PRAGMA synchronous = FULL")
            self.conn.executescript(_SCHEMA)
            cols = {r[1] for r in self.conn.execute("PRAGMA table_info(observations)")}
            for col in ("l_occ", "l_free", "weight"):
                if col not in cols:
                    self.conn.execute(f"ALTER TABLE observations ADD COLUMN {col} REAL")
            row = self.conn.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()
            if row is None:
                self.conn.execute(
                    "INSERT INTO meta (key, value) VALUES ('schema', ?)", (SCHEMA_VERSION,)
                )
            elif row[0] != SCHEMA_VERSION:
                raise InputError(self.path, f"database schema {row[0]}, expected {SCHEMA_VERSION}")
        except sqlite3.DatabaseError as e:
            self.close()
            raise InputError(self.path, f"not a usable SQLite database: {e}") from None
        except OSError as e:
            self.close()
            raise InputError(self.path, f"cannot open: {e.strerror}") from None
        except BaseException:
            self.close()
            raise

    # -- transactions --------------------------------------------------------------------

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        self.conn.execute("COMMIT")

    # Savepoints: one message's writes, undone alone when its processing fails.
    def savepoint(self) -> None:
        self.conn.execute("SAVEPOINT message")

    def release_savepoint(self) -> None:
        self.conn.execute("RELEASE message")

    def rollback_savepoint(self) -> None:
        self.conn.execute("ROLLBACK TO message")
        self.conn.execute("RELEASE message")

    # -- reports -------------------------------------------------------------------------

    def insert_report(
        self,
        vehicle_id: str,
        seq: int,
        received_utc: float,
        t_start: float,
        t_end: float,
        source: str,
        stalls: int,
        body: bytes,
    ) -> bool:
        """False when (vehicle_id, seq) is stored already: a replay."""
        cur = self.conn.execute(
            "INSERT OR IGNORE INTO reports VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (vehicle_id, seq, received_utc, t_start, t_end, source, stalls, body),
        )
        return cur.rowcount == 1

    def report_body(self, vehicle_id: str, seq: int) -> bytes | None:
        """The stored bytes of a report, or None."""
        row = self.conn.execute(
            "SELECT body FROM reports WHERE vehicle_id = ? AND seq = ?", (vehicle_id, seq)
        ).fetchone()
        return None if row is None else bytes(row[0])

    def insert_observations(self, rows: Iterable[tuple]) -> None:
        """rows of (stall_id, t, occupied, p_reported, vehicle_id, seq[, l_occ, l_free,
        weight])."""
        rows = [tuple(r) + (None,) * (9 - len(r)) for r in rows]
        self.conn.executemany(
            "INSERT INTO observations (stall_id, t, occupied, p_reported, vehicle_id, seq, "
            "l_occ, l_free, weight) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            rows,
        )

    def revise_observations(self, rows: Iterable[tuple]) -> None:
        """rows of (l_occ, l_free, weight, stall_id, t, vehicle_id, seq): an earlier
        observation whose message was weighed again."""
        self.conn.executemany(
            "UPDATE observations SET l_occ = ?, l_free = ?, weight = ? "
            "WHERE stall_id = ? AND t = ? AND vehicle_id = ? AND seq = ?",
            rows,
        )

    def revise_beliefs(self, rows: Iterable[tuple]) -> None:
        """rows of (p_occupied, t, observations, stall_id): a stall recomputed after an
        earlier message was weighed again (its last judgement and vehicle stay)."""
        self.conn.executemany(
            "UPDATE beliefs SET p_occupied = ?, t = ?, observations = ? WHERE stall_id = ?", rows
        )

    def put_beliefs(self, rows: Iterable[tuple]) -> None:
        """rows of (stall_id, p_occupied, t, observations, last_judged, last_vehicle,
        last_seq)."""
        self.conn.executemany("INSERT OR REPLACE INTO beliefs VALUES (?, ?, ?, ?, ?, ?, ?)", rows)

    def quarantine(self, received_utc: float, source: str, reason: str, body: bytes) -> None:
        cur = self.conn.execute(
            "INSERT INTO quarantine (received_utc, source, reason, body) VALUES (?, ?, ?, ?)",
            (received_utc, source, reason, bytes(body)),
        )
        if cur.lastrowid is not None and cur.lastrowid > QUARANTINE_ROWS:
            self.conn.execute(
                "DELETE FROM quarantine WHERE id <= ?", (cur.lastrowid - QUARANTINE_ROWS,)
            )

    def bump(self, name: str, n: int = 1) -> None:
        self.conn.execute(
            "INSERT INTO counters (name, n) VALUES (?, ?) "
            "ON CONFLICT (name) DO UPDATE SET n = n + excluded.n",
            (name, n),
        )

    # -- spool progress ------------------------------------------------------------------

    def spool_progress(self, path: str) -> tuple[int, int, int, int, int] | None:
        """(dev, ino, offset, size, torn) of a spool file, or None if never read."""
        return self.conn.execute(
            "SELECT dev, ino, offset, size, torn FROM spool_progress WHERE path = ?", (path,)
        ).fetchone()

    def set_spool_progress(
        self, path: str, dev: int, ino: int, offset: int, size: int, torn: bool = False
    ) -> None:
        self.conn.execute(
            "INSERT OR REPLACE INTO spool_progress VALUES (?, ?, ?, ?, ?, ?)",
            (path, dev, ino, offset, size, int(torn)),
        )

    # -- reading back (restart) ----------------------------------------------------------

    def beliefs(self) -> list[tuple]:
        return read_beliefs(self.conn)

    def history(self, stall_id: str, since_t: float) -> list[tuple]:
        """(t, occupied, l_occ, l_free, (vehicle_id, seq)) of a stall's observations since
        ``since_t``; (t, occupied) for rows stored without likelihoods."""
        rows = self.conn.execute(
            "SELECT t, occupied, l_occ, l_free, vehicle_id, seq FROM observations "
            "WHERE stall_id = ? AND t >= ? ORDER BY t",
            (stall_id, since_t),
        ).fetchall()
        return [
            (float(t), bool(o))
            if lo is None or lf is None
            else (float(t), bool(o), lo, lf, (vid, int(seq)))
            for t, o, lo, lf, vid, seq in rows
        ]

    def recent_messages(self, since_t: float) -> dict[tuple, tuple[float, list]]:
        """(vehicle_id, seq) -> (t, [(stall_id, occupied, p_reported, weight)]) of the
        observations since ``since_t`` that were weighed as messages."""
        out: dict[tuple, tuple[float, list]] = {}
        for sid, t, o, p, vid, seq, w in self.conn.execute(
            "SELECT stall_id, t, occupied, p_reported, vehicle_id, seq, weight "
            "FROM observations WHERE t >= ? AND weight IS NOT NULL ORDER BY t, rowid",
            (since_t,),
        ):
            rec = out.setdefault((vid, int(seq)), (float(t), []))
            rec[1].append((sid, bool(o), p, w))
        return out

    def counters(self) -> dict[str, int]:
        return read_counters(self.conn)

    def report_count(self) -> int:
        return int(self.conn.execute("SELECT COUNT(*) FROM reports").fetchone()[0])

    def close(self) -> None:
        if self.conn is not None:
            with contextlib.suppress(sqlite3.Error):
                self.conn.close()
            self.conn = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> FusionStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_reader(path: str | Path) -> sqlite3.Connection:
    """A read-only connection (any thread) on a database the writer has created."""
    return _connect(path, readonly=True)


_BELIEF_COLUMNS = "stall_id, p_occupied, t, observations, last_judged, last_vehicle, last_seq"
_IDS_PER_QUERY = 500  # SQLite allows 32,766 bound parameters; smaller keeps each query quick


def read_beliefs(conn: sqlite3.Connection, ids: Iterable[str] | None = None) -> list[tuple]:
    """Every stall's belief row, or only those of ``ids``."""
    if ids is None:
        return conn.execute(f"SELECT {_BELIEF_COLUMNS} FROM beliefs ORDER BY stall_id").fetchall()
    ids = sorted(set(ids))
    rows = []
    for k in range(0, len(ids), _IDS_PER_QUERY):
        chunk = ids[k : k + _IDS_PER_QUERY]
        marks = ",".join("?" * len(chunk))
        rows += conn.execute(
            f"SELECT {_BELIEF_COLUMNS} FROM beliefs WHERE stall_id IN ({marks})", chunk
        ).fetchall()
    return rows


def read_counters(conn: sqlite3.Connection) -> dict[str, int]:
    return {name: int(n) for name, n in conn.execute("SELECT name, n FROM counters")}
