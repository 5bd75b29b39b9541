"""CAN log files -> FrameBatch: candump -L (.log), .asc, .blf, .trc, and their .gz forms.

Everything is read through python-can's ``can.LogReader``, with one addition for candump
files: python-can's CanutilsLogReader raises ValueError on the first damaged line and so ends
the whole iteration, which would throw away a trip for one truncated line. A line filter sits
in front of it and checks every line against the candump grammar; damaged lines are counted
with their "path:line" and left out, so python-can only sees lines it can parse. The filter
also takes out error frames and remote frames (counted), which carry no data. CAN FD frames
(candump's ``ID##F<data>``, up to 64 bytes) are data: a batch holding one with more than 8
bytes is 64 bytes wide (agent.car.can_frames); an FD line whose length no CAN FD frame has is
damaged.

Every frame keeps the interface name of its line (candump -L's second field) as its channel,
so a log of several buses keeps them apart.

``read_can_log(path, skips, fast=True)`` reads candump files with numpy instead of
python-can (about 20x faster, for replays); it gives the same batches and the same skip
counts as the python-can path (tests/test_canlog.py checks both on the real recording).

Every batch but the last holds exactly ``chunk_frames`` frames, whichever path read it.

29-bit (extended) frames carry CAN_EFF_FLAG in their can_id (agent.car.can_frames): candump
writes their ids with 8 hex digits and 11-bit ones with 3, and that is the only thing that
tells an extended 0000060A from the radar's 60A. An 11-bit id above 0x7FF ("800#...") is
no frame candump writes: such a line is counted as damaged.
"""

from __future__ import annotations

import gzip
import io
import re
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from agent.car.can_frames import (
    CAN_EFF_FLAG,
    CAN_EFF_MASK,
    CAN_SFF_MASK,
    FD_BYTES,
    FD_LENGTHS,
    FrameBatch,
    frame_key,
)
from agent.car.io import candump_c
from agent.car.io.blfcheck import LimitedReader, safe_length
from agent.model.errors import InputError, SkipCounter

R_DAMAGED = "damaged candump line"
R_ERROR = "CAN error frame"
R_REMOTE = "CAN remote frame"
R_EMPTY = "empty file"
R_UNREADABLE = "unreadable rest of log file"

CAN_ERR_FLAG = 0x20000000

# One candump -L line: "(seconds.fraction) iface ID#DATA" (+ optional " R"/" T" direction).
# DATA is classic (0..8 bytes), remote ("R" + optional dlc) or FD ("#" flags + 0..64 bytes).
_LINE = re.compile(
    r"\((?P<ts>\d+(?:\.\d+)?)\)[ \t]+(?P<iface>\S+)[ \t]+"
    r"(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#"
    r"(?P<data>(?:[0-9A-Fa-f]{2}){0,8}|[Rr]\d?|#[0-9A-Fa-f](?:[0-9A-Fa-f]{2}){0,64})"
    r"(?:[ \t]+(?P<dir>[RrTt]))?"
)
# The longest line of the grammar (a 64-byte FD frame, a 15-character interface name and
# a 20-digit time) is ~190 characters; a longer one is damaged without a closer look.
MAX_LINE_CHARS = 256

CANDUMP_SUFFIXES = (".log",)
OTHER_SUFFIXES = (".asc", ".blf", ".trc")


def _kind_of(path: Path) -> str:
    """'candump', 'other' (python-can LogReader as is) or '' (not a log we know)."""
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    last = suffixes[-1] if suffixes else ""
    if last in CANDUMP_SUFFIXES:
        return "candump"
    if last in OTHER_SUFFIXES:
        return "other"
    return ""


def _open_text(path: Path):
    if path.suffix.lower() == ".gz":
        return gzip.open(path, "rt", encoding="ascii", errors="replace", newline="\n")
    # newline="\n": only LF ends a line (a stray CR stays inside its line, as in the numpy path)
    return open(path, encoding="ascii", errors="replace", newline="\n")


def _open_binary(path: Path):
    if path.suffix.lower() == ".gz":
        return gzip.open(path, "rb")
    return open(path, "rb")


class CandumpLineFilter:
    """A text file-like that passes only well-formed candump data-frame lines (classic and
    CAN FD).

    python-can iterates over it as over a file. Damaged lines, error and remote frames are
    counted in ``skips`` (damaged ones with "path:line") and never reach python-can.
    """

    def __init__(self, f, path: Path | str, skips: SkipCounter):
        self._f = f
        self._path = str(path)
        self.skips = skips
        self._lines = _lines_until_error(f, self._path, skips)
        self.line_no = 0
        self.n_lines = 0  # non-blank lines seen

    def __iter__(self):
        return self

    def __next__(self) -> str:
        for line in self._lines:
            self.line_no += 1
            s = line.strip()
            if not s:
                continue
            self.n_lines += 1
            reason = classify_candump_line(s)
            if reason is None:
                return _normalized(s)
            self.skips.skip(reason, f"{self._path}:{self.line_no}")
        raise StopIteration

    def close(self) -> None:
        self._f.close()


def _lines_until_error(f, path: str, skips: SkipCounter):
    """The file's lines; a read error (a .gz cut short by a power loss) ends them, counted."""
    try:
        yield from f
    except (OSError, EOFError, zlib.error) as e:
        skips.skip(R_UNREADABLE, f"{path} ({e})")


def _normalized(s: str) -> str:
    """A line of the grammar (fields apart by spaces or tabs) with single spaces, as
    python-can's reader wants it: it splits a line on any whitespace and knows the
    direction flag only after a space, so a tab would make it read another frame (or
    none) than the numpy path does."""
    m = _LINE.fullmatch(s)
    d = m.group("dir")
    tail = f" {d}" if d else ""
    return f"({m.group('ts')}) {m.group('iface')} {m.group('id')}#{m.group('data')}{tail}\n"


def classify_candump_line(s: str) -> str | None:
    """None for a data-frame line (classic or CAN FD) python-can can parse, else the skip
    reason."""
    if len(s) > MAX_LINE_CHARS:
        return R_DAMAGED
    m = _LINE.fullmatch(s)
    if m is None:
        return R_DAMAGED
    data = m.group("data")
    ident = m.group("id")
    if int(ident, 16) & CAN_ERR_FLAG:
        return R_ERROR
    if len(ident) == 3 and int(ident, 16) > CAN_SFF_MASK:
        return R_DAMAGED
    if data[:1] in ("R", "r"):
        return R_REMOTE
    # CAN FD: python-can reads the flags as a decimal digit; a length no FD frame has is damage
    if data[:1] == "#" and (not data[1].isdigit() or (len(data) - 2) // 2 not in FD_LENGTHS):
        return R_DAMAGED
    return None


def _parse_line(s: str) -> tuple[float, int, bytes, str, bool]:
    """(t, FrameBatch id, payload, interface, CAN FD) of a line classify_candump_line took."""
    m = _LINE.fullmatch(s)
    data = m.group("data")
    fd = data[:1] == "#"
    ident = m.group("id")
    payload = bytes.fromhex(data[2:] if fd else data)
    return (
        float(m.group("ts")),
        frame_key(int(ident, 16), len(ident) == 8),
        payload,
        m.group("iface"),
        fd,
    )


def read_can_log(
    path: str | Path,
    skips: SkipCounter,
    chunk_frames: int = 65536,
    fast: bool = False,
) -> Iterator[FrameBatch]:
    """The frames of a CAN log, in file order, as FrameBatches of ``chunk_frames`` frames.

    A missing or unreadable file raises InputError at once (not at the first batch). An
    empty file gives no batches (counted as "empty file"). ``fast`` reads candump files with
    numpy (same result); other formats always go through python-can.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if not path.is_file():
        raise InputError(path, "not a file")
    kind = _kind_of(path)
    if not kind:
        raise InputError(path, "not a CAN log (expected .log, .asc, .blf, .trc or .gz of them)")
    if chunk_frames < 1:
        raise ValueError("chunk_frames must be >= 1")
    try:
        with _open_binary(path) as f:
            head = f.read(1)
    except (OSError, EOFError, zlib.error) as e:  # BadGzipFile is an OSError
        raise InputError(path, f"cannot read: {e}") from None
    if not head:
        skips.skip(R_EMPTY, str(path))
        return iter(())
    if kind == "candump" and fast:
        return _rebatch(_read_candump_numpy(path, skips), chunk_frames)
    return _rebatch(_read_python_can(path, kind, skips), chunk_frames)


# --- python-can path ------------------------------------------------------------------------


def _read_python_can(path: Path, kind: str, skips: SkipCounter) -> Iterator[FrameBatch]:
    import can  # imported here: python-can takes ~0.2 s to import

    block = 8192
    if kind == "candump":
        filt = CandumpLineFilter(_open_text(path), path, skips)
        try:
            yield from _messages_to_batches(_candump_messages(can, filt, path), skips, block, path)
            if filt.n_lines == 0:
                skips.skip(R_EMPTY, str(path))
        finally:
            filt.close()
        return
    try:
        if _base_suffix(path) == ".blf":
            reader = _blf_reader(can, path, skips)
        else:
            reader = can.LogReader(str(path))
    except Exception as e:  # python-can raises what its format parser raises
        raise InputError(path, f"cannot read: {e}") from None
    try:
        yield from _messages_to_batches(_other_messages(reader, path, skips), skips, block, path)
    finally:
        reader.stop()


def _base_suffix(path: Path) -> str:
    suffixes = [x.lower() for x in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    return suffixes[-1] if suffixes else ""


def _blf_reader(can, path: Path, skips: SkipCounter):
    """python-can's BLF reader on the part of the file it reads without hanging or
    inflating a container beyond a limit (agent.car.io.blfcheck); the rest is counted."""
    with _open_binary(path) as f:
        try:
            limit, why = safe_length(f)
        except (OSError, EOFError, zlib.error):
            limit, why = None, None  # python-can meets the same and says so
    if limit is None:
        return can.BLFReader(_open_binary(path))
    skips.skip(R_UNREADABLE, f"{path} (from byte {limit}: {why})")
    return can.BLFReader(io.BufferedReader(LimitedReader(_open_binary(path), limit)))


def _candump_messages(can, filt: CandumpLineFilter, path: Path):
    while True:
        # python-can's generator dies with its first exception; the filter keeps its place in
        # the file, so a fresh reader goes on after the line that failed.
        try:
            yield from can.io.CanutilsLogReader(filt)
            return
        except (ValueError, IndexError) as e:
            filt.skips.skip(R_DAMAGED, f"{path}:{filt.line_no} ({e})")


def _other_messages(reader, path: Path, skips: SkipCounter):
    try:
        yield from reader
    except Exception as e:
        # .asc/.blf/.trc readers cannot resume after a damaged record: keep what was read.
        skips.skip(R_UNREADABLE, f"{path} ({type(e).__name__}: {e})")


def _messages_to_batches(msgs, skips: SkipCounter, block: int, path: Path):
    ts: list[float] = []
    ids: list[int] = []
    payloads: list[bytes] = []
    chans: list[str] = []
    fds: list[bool] = []
    for msg in msgs:
        if msg.is_error_frame:
            skips.skip(R_ERROR, str(path))
            continue
        if msg.is_remote_frame:
            skips.skip(R_REMOTE, str(path))
            continue
        n = len(msg.data)
        if n > FD_BYTES or (n > 8 and not msg.is_fd) or (msg.is_fd and n not in FD_LENGTHS):
            # more bytes than its kind of frame carries (python-can's text readers take
            # what the line says): damaged
            skips.skip(R_DAMAGED, str(path))
            continue
        ts.append(msg.timestamp)
        ids.append(frame_key(msg.arbitration_id, msg.is_extended_id))
        payloads.append(bytes(msg.data))
        chans.append("" if msg.channel is None else str(msg.channel))
        fds.append(bool(msg.is_fd))
        if len(ts) >= block:
            yield FrameBatch.from_lists(ts, ids, payloads, chans, fds)
            ts, ids, payloads, chans, fds = [], [], [], [], []
    if ts:
        yield FrameBatch.from_lists(ts, ids, payloads, chans, fds)


def _rebatch(batches: Iterator[FrameBatch], chunk: int) -> Iterator[FrameBatch]:
    """Re-cuts a stream of batches into batches of exactly `chunk` frames (the last shorter)."""
    pending: list[FrameBatch] = []
    n_pending = 0
    for b in batches:
        if not len(b):
            continue
        pending.append(b)
        n_pending += len(b)
        if n_pending < chunk:
            continue
        allb = FrameBatch.concat(pending)
        n_full = (len(allb) // chunk) * chunk
        for i in range(0, n_full, chunk):
            yield allb.take(slice(i, i + chunk)).canonical()
        rest = allb.take(slice(n_full, None))
        pending = [rest] if len(rest) else []
        n_pending = len(rest)
    if n_pending:
        yield FrameBatch.concat(pending).canonical()


# --- numpy path (candump only) --------------------------------------------------------------

_HEX = np.full(256, -1, np.int8)
for _c in b"0123456789":
    _HEX[_c] = _c - 48
for _c in b"abcdef":
    _HEX[_c] = _c - 87
for _c in b"ABCDEF":
    _HEX[_c] = _c - 55
_DIGIT = np.full(256, -1, np.int8)
_DIGIT[48:58] = np.arange(10)
# The value of two hex digits read as one little-endian 16-bit number (-1: not hex digits).
_HEX_PAIR = np.where(
    (_HEX[np.arange(65536) & 0xFF] >= 0) & (_HEX[np.arange(65536) >> 8] >= 0),
    _HEX[np.arange(65536) & 0xFF].astype(np.int16) * 16 + _HEX[np.arange(65536) >> 8],
    -1,
).astype(np.int16)
_WIDTH = 64  # longest classic line we parse with numpy; longer ones take the slow route


def _read_candump_numpy(path: Path, skips: SkipCounter) -> Iterator[FrameBatch]:
    """Parses candump text with numpy: one fixed-width byte matrix per block of lines.

    Lines whose shape the vectorized parser does not cover (anything but a classic data
    frame with a plain decimal timestamp) go through classify_candump_line one by one, so
    damaged, error, remote and FD lines are counted exactly as on the python-can path.
    """
    block_bytes = 1 << 20
    line_base = 0
    n_lines = 0
    tail = b""
    with _open_binary(path) as f:
        broken = False
        while not broken:
            # read1 returns what one underlying read gives, so a read error (a .gz cut short)
            # loses nothing that was decompressed before it, as on the line-by-line path.
            parts: list[bytes] = []
            size = 0
            while size < block_bytes:
                try:
                    part = f.read1(block_bytes - size)
                except (OSError, EOFError, zlib.error) as e:
                    skips.skip(R_UNREADABLE, f"{path} ({e})")
                    broken = True
                    break
                if not part:
                    break
                parts.append(part)
                size += len(part)
            if not parts:
                break
            buf = tail + b"".join(parts)
            cut = buf.rfind(b"\n")
            if cut < 0:
                tail = buf
                continue
            tail = buf[cut + 1 :]
            batch, n_ne, n_block = _parse_block(buf[: cut + 1], line_base, path, skips)
            line_base += n_block
            n_lines += n_ne
            if len(batch):
                yield batch
        if broken:
            tail = b""  # a line cut by the read error: the "unreadable" count covers it
        if tail:
            batch, n_ne = _parse_lines([tail], line_base, path, skips)
            n_lines += n_ne
            if len(batch):
                yield batch
    if n_lines == 0:
        skips.skip(R_EMPTY, str(path))


# -- the common case: lines of one fixed layout ----------------------------------------------
#
# A logger writes every frame of a given DLC in the same layout: "(" 10 digits "." 6 digits
# ") " iface " " 3 (or 8) hex digits "#" 2*DLC hex digits. The lines of one length are
# nearly all of one layout, so the fields sit at the same columns: the layout is read off
# one line, every line of that length is checked against it column by column (a few narrow
# column slices instead of the general parser's ~40 passes over a 64-column matrix), and
# the lines that fit are converted with one dot product per field. Lines that do not fit
# go through the general parser below, so the result is the same frame for frame (the same
# exact float(text) timestamps, the same skips with the same line numbers).

_MIN_FAST_GROUP = 16  # fewer lines of one length than this: the general parser takes them


def _channel_name(raw: bytes | str) -> str:
    """An interface name as python-can's candump reader gives it (an all-digit one is read
    as a number: "007" is channel 7)."""
    name = raw.decode("ascii", "replace") if isinstance(raw, bytes) else raw
    return str(int(name)) if name.isdigit() else name


class _Block:
    """The frames of a block's lines as they are parsed: row i for line i."""

    def __init__(self, n: int):
        self.t = np.zeros(n)
        self.id = np.zeros(n, np.int64)
        self.dlc = np.zeros(n, np.int64)
        self.data = np.zeros((n, 8), np.uint8)
        self.fd = np.zeros(n, bool)
        self.ch = np.zeros(n, np.int16)
        self.names: dict[str, int] = {}
        self.done = np.zeros(n, bool)

    def widen(self) -> None:
        if self.data.shape[1] < FD_BYTES:
            wide = np.zeros((self.data.shape[0], FD_BYTES), np.uint8)
            wide[:, :8] = self.data
            self.data = wide

    def code(self, name: str) -> int:
        return self.names.setdefault(name, len(self.names))

    def codes(self, iface: np.ndarray) -> np.ndarray:
        """Channel codes of rows of interface-name bytes (k, L)."""
        k, width = iface.shape
        if k == 0:
            return np.zeros(0, np.int16)
        if (iface == iface[0]).all():  # one bus: the common case
            return np.full(k, self.code(_channel_name(iface[0].tobytes())), np.int16)
        # Names as numbers (8 bytes each, big-endian, so equal names give equal keys).
        cells = np.zeros((k, -(-width // 8) * 8), np.uint8)
        cells[:, :width] = iface
        keys = cells.view(">u8")
        key = keys[:, 0].astype(np.uint64)
        if keys.shape[1] > 1:  # longer names than 8 bytes: fold the rest in, exactly
            _, key = np.unique(keys, axis=0, return_inverse=True)
        uniq, first, inv = np.unique(key, return_index=True, return_inverse=True)
        table = np.array(
            [self.code(_channel_name(iface[i].tobytes())) for i in first.tolist()], np.int16
        )
        return table[inv.reshape(-1)]

    def put(self, rows: np.ndarray, t, ids, dlc, data, fd, ch) -> None:
        if data.shape[1] > self.data.shape[1]:
            self.widen()
        self.t[rows], self.id[rows], self.dlc[rows] = t, ids, dlc
        self.data[rows, : data.shape[1]] = data
        self.fd[rows], self.ch[rows] = fd, ch
        self.done[rows] = True

    def put_line(self, i: int, s: str) -> None:
        t, key, payload, iface, fd = _parse_line(s)
        if len(payload) > 8:
            self.widen()
        self.t[i], self.id[i], self.dlc[i], self.fd[i] = t, key, len(payload), fd
        self.data[i, :] = 0
        self.data[i, : len(payload)] = np.frombuffer(payload, np.uint8)
        self.ch[i] = self.code(_channel_name(iface))
        self.done[i] = True

    def batch(self) -> FrameBatch:
        keep = np.flatnonzero(self.done)
        names = tuple(sorted(self.names, key=self.names.__getitem__)) or ("",)
        return FrameBatch(
            t=self.t[keep],
            can_id=self.id[keep].astype(np.uint32),
            dlc=self.dlc[keep].astype(np.uint8),
            data=self.data[keep],
            channel=self.ch[keep],
            channels=names,
            fd=self.fd[keep],
        )


def _layout(line: bytes) -> dict | None:
    """The column layout of a candump data-frame line (classic or CAN FD), or None if it is
    not one of the plain form (single spaces, no direction flag, no trailing whitespace)."""
    if line[:1] != b"(":
        return None
    close = line.find(b")")
    if close < 2 or line[close + 1 : close + 2] != b" ":
        return None
    ts = line[1:close]
    dot = ts.find(b".")
    digits = ts.replace(b".", b"", 1)
    if not digits.isdigit() or len(digits) > 18 or b"." in digits:
        return None
    if dot == 0 or dot == len(ts) - 1:
        return None
    sp2 = line.find(b" ", close + 2)
    if sp2 <= close + 2:
        return None
    iface = line[close + 2 : sp2]
    if any(c < 32 or c == 127 for c in iface):
        return None
    hashp = line.find(b"#", sp2 + 1)
    if hashp < 0:
        return None
    id_len = hashp - sp2 - 1
    fd = line[hashp + 1 : hashp + 2] == b"#"
    first = hashp + 3 if fd else hashp + 1
    data_len = len(line) - first
    if id_len not in (3, 8) or data_len < 0 or data_len % 2:
        return None
    if not (data_len // 2 in FD_LENGTHS if fd else data_len <= 16):
        return None
    ts_cols = [1 + i for i in range(len(ts)) if i != dot]
    return {
        "close": close,
        "dot": 1 + dot if dot >= 0 else None,
        "frac": len(ts) - dot - 1 if dot >= 0 else 0,
        "ts_cols": np.array(ts_cols),
        "pow10": 10 ** np.arange(len(ts_cols) - 1, -1, -1, dtype=np.int64),
        "sp2": sp2,
        "hash": hashp,
        "fd": fd,
        "id_cols": np.arange(sp2 + 1, hashp),
        "pow16": 16 ** np.arange(id_len - 1, -1, -1, dtype=np.int64),
        "data_cols": np.arange(first, len(line)),
    }


def _parse_layout(lay: dict, M: np.ndarray):
    """(ok, t, id, data (k, 8 or 64), interface bytes (k, L)) of the lines M (k, L) for a
    layout; ok: the line fits it."""
    c, sp2, h = lay["close"], lay["sp2"], lay["hash"]
    ok = (M[:, 0] == 40) & (M[:, c] == 41) & (M[:, c + 1] == 32) & (M[:, sp2] == 32)
    ok &= M[:, h] == 35
    if lay["fd"]:
        # "##" and the flags: python-can reads them as a decimal digit
        ok &= (M[:, h + 1] == 35) & (_DIGIT[M[:, h + 2]] >= 0)
    iface = M[:, c + 2 : sp2]
    ok &= ((iface > 32) & (iface < 127)).all(axis=1)  # printable, no blanks
    if lay["dot"] is not None:
        ok &= M[:, lay["dot"]] == 46
    dig = _DIGIT[M[:, lay["ts_cols"]]]
    ok &= (dig >= 0).all(axis=1)
    mantissa = dig.astype(np.int64) @ lay["pow10"]
    ok &= mantissa < (1 << 53)  # beyond: not exact as a double, the general parser decides
    hx = _HEX[M[:, lay["id_cols"]]]
    ok &= (hx >= 0).all(axis=1)
    id_val = hx.astype(np.int64) @ lay["pow16"]
    ok &= (id_val & CAN_ERR_FLAG) == 0  # error frames: counted by the general parser
    if lay["id_cols"].size == 8:  # candump's mark of a 29-bit frame
        id_val = (id_val & CAN_EFF_MASK) | CAN_EFF_FLAG
    else:
        ok &= id_val <= CAN_SFF_MASK  # no 11-bit frame: the general parser counts it
    nb = lay["data_cols"].size // 2
    data = np.zeros((M.shape[0], 8 if nb <= 8 else FD_BYTES), np.uint8)
    if nb:
        # Two hex digits at a time: the pair's bytes as one 16-bit number, looked up.
        pairs = np.ascontiguousarray(M[:, lay["data_cols"]]).view("<u2")
        v = _HEX_PAIR[pairs]
        ok &= (v >= 0).all(axis=1)
        data[:, :nb] = v.astype(np.uint8)
    # The same expression as the general parser: one correctly rounded division.
    t = mantissa.astype(np.float64) / (10.0 ** lay["frac"])
    return ok, t, id_val, data, iface


def _batch_of(fast: candump_c.ParsedBlock) -> FrameBatch:
    """The FrameBatch of a block the compiled path parsed whole: what ``_Block.batch`` would
    give for it (channel codes in the order the names first appear). The rows are already
    8 bytes wide unless a frame carries more: candump_c widens them only for a frame wider
    than 8 bytes, and here every line was accepted, that one too."""
    index: dict[str, int] = {}
    codes = np.array(
        [index.setdefault(_channel_name(nm), len(index)) for nm in fast.names], np.int16
    )
    return FrameBatch(
        t=fast.t,
        can_id=fast.can_id,
        dlc=fast.nbytes,
        data=fast.data,
        channel=codes[fast.name],
        channels=tuple(index) or ("",),
        fd=fast.fd,
    )


def _parse_block(block: bytes, line_base: int, path: Path, skips: SkipCounter):
    """(FrameBatch, non-blank lines, lines) of a block of whole lines (ending in a newline);
    line numbers from line_base + 1."""
    arr = np.frombuffer(block, np.uint8)
    fast = candump_c.parse_block(block)
    if fast is not None:
        starts, ends = fast.starts, fast.ends
        n = len(starts)
        if n == 0:
            return FrameBatch.empty(), 0, 0
        if fast.ok.all():  # the usual block: its arrays are the batch, no copy through _Block
            return _batch_of(fast), n, n
        out = _Block(n)
        rows = np.flatnonzero(fast.ok)
        if rows.size:
            codes = np.array([out.code(_channel_name(nm)) for nm in fast.names], np.int16)
            nbytes = fast.nbytes[rows]
            data = fast.data[rows] if (nbytes > 8).any() else fast.data[rows, :8]
            out.put(rows, fast.t[rows], fast.can_id[rows], nbytes, data, fast.fd[rows],
                    codes[fast.name[rows]])  # fmt: skip
        if rows.size == n:
            return out.batch(), n, n
    else:
        ends = np.flatnonzero(arr == 10)
        n = int(ends.size)
        if n == 0:
            return FrameBatch.empty(), 0, 0
        starts = np.empty(n, np.int64)
        starts[0] = 0
        starts[1:] = ends[:-1] + 1
        out = _Block(n)
    lens = ends - starts
    # A line with a control byte in it (a tab, a NUL, a vertical tab...) goes to the
    # line-by-line parser, which reads it as the python-can path does (whitespace is
    # whitespace there, and a NUL is not).
    ctrl = ((arr < 32) & (arr != 10)) | (arr == 127)
    ctrl[:-1] &= ~((arr[:-1] == 13) & (arr[1:] == 10))  # CRLF endings stay on the fast path
    ctrl = np.flatnonzero(ctrl)
    odd = np.zeros(n, bool)
    odd[np.searchsorted(ends, ctrl)] = True
    todo = ~odd & ~out.done  # the compiled path's lines are done
    uniq, counts = np.unique(lens[todo], return_counts=True)
    for L, cnt in zip(uniq.tolist(), counts.tolist(), strict=True):
        if cnt < _MIN_FAST_GROUP or L < 8:
            continue
        rows = np.flatnonzero((lens == L) & todo)
        r0 = int(rows[0])
        if int(rows[-1]) - r0 + 1 == rows.size:
            # One run of consecutive lines of one length (a radar that sends every slot
            # in frames of one size): the bytes already are the matrix, no gather.
            M = arr[starts[r0] : starts[r0] + rows.size * (L + 1)].reshape(rows.size, L + 1)
            M = M[:, :L]
        else:
            M = arr[starts[rows][:, None] + np.arange(L)]
        left = np.ones(rows.size, bool)
        for _ in range(4):  # a few layouts per length (3- and 8-digit ids, classic and FD)
            cand = np.flatnonzero(left)
            if cand.size < _MIN_FAST_GROUP:
                break
            lay = _layout(M[cand[0]].tobytes())
            if lay is None:
                left[cand[0]] = False  # not the plain form: the general parser's
                continue
            ok, t, iv, data, iface = _parse_layout(lay, M if cand.size == len(M) else M[cand])
            hit = cand[ok]
            out.put(
                rows[hit], t[ok], iv[ok], len(lay["data_cols"]) // 2, data[ok], lay["fd"],
                out.codes(iface[ok]),
            )  # fmt: skip
            left[hit] = False
            left[cand[0]] = False  # never the same first line twice
    rest = np.flatnonzero(~out.done)
    n_nonblank = int(out.done.sum())
    if rest.size:
        lines = [
            block[a:b] for a, b in zip(starts[rest].tolist(), ends[rest].tolist(), strict=True)
        ]
        n_nonblank += _parse_general(
            lines, rest, line_base + rest + 1, path, skips, out, slow=odd[rest]
        )
    return out.batch(), n_nonblank, n


# -- the general parser ----------------------------------------------------------------------


def _parse_lines(lines: list[bytes], line_base: int, path: Path, skips: SkipCounter):
    """(FrameBatch, number of non-blank lines) of one block; line numbers from line_base+1."""
    if not lines:
        return FrameBatch.empty(), 0
    block = b"".join(x + b"\n" for x in lines)
    batch, n_ne, _ = _parse_block(block, line_base, path, skips)
    return batch, n_ne


def _parse_general(
    lines: list[bytes],
    rows: np.ndarray,
    numbers: np.ndarray,
    path,
    skips,
    out: _Block,
    slow: np.ndarray | None = None,
) -> int:
    """Any lines, into rows ``rows`` of ``out``; returns the number of non-blank lines.
    ``numbers`` are the lines' numbers in the file, for the skip reports. Classic frames
    are parsed vectorized; CAN FD frames, anything unusual and the ``slow`` lines one by
    one."""
    n = len(lines)
    # Cut to _WIDTH + 1 bytes first: a matrix as wide as the longest line would cost
    # (lines x longest) bytes. One spare NUL column at the end (W): clipped indices land
    # there. Lines longer than W go the slow way (their last column is not NUL; these
    # lines hold no NUL, _parse_block sends those elsewhere).
    arr = np.array([x[: _WIDTH + 1] for x in lines])  # S<longest, at most _WIDTH + 1>
    W = min(arr.itemsize, _WIDTH)
    u = arr.astype(f"S{W + 1}").view(np.uint8).reshape(n, W + 1)
    # Strip trailing whitespace (\r, spaces) as str.strip() would.
    ws = (u == 32) | (u == 9) | (u == 13) | (u == 0)
    nonws = ~ws
    last = np.where(nonws.any(1), W + 1 - np.argmax(nonws[:, ::-1], axis=1), 0)  # excl.
    blank = last == 0
    for i in np.flatnonzero(blank & (u[:, W] != 0)).tolist():  # cut: the rest decides
        blank[i] = not lines[i].strip(b" \t\r\0")
    ok = (u[:, W] == 0) & ~blank & (u[:, 0] == ord("("))
    # Field positions.
    close = np.argmax(u == ord(")"), axis=1)
    hashp = np.argmax(u == ord("#"), axis=1)
    sp1 = close + 1
    idx = np.arange(n)
    ok &= (close > 1) & (hashp > close)
    ok &= u[idx, np.minimum(sp1, W)] == ord(" ")
    # iface: from sp1+1 up to the next space; id: from there+1 to '#'.
    is_sp = u == ord(" ")
    col = np.arange(W + 1)
    after1 = is_sp & (col[None, :] > sp1[:, None] + 1)
    sp2 = np.argmax(after1, axis=1)
    ok &= after1[idx, sp2] & (sp2 < hashp)
    id_len = hashp - sp2 - 1
    ok &= (id_len == 3) | (id_len == 8)
    # No other spaces between the second space and the end ("ID#DATA" only, no " R"/" T").
    ok &= ~(is_sp & (col[None, :] > sp2[:, None]) & (col[None, :] < last[:, None])).any(1)
    data_len = last - hashp - 1
    ok &= (data_len >= 0) & (data_len <= 16) & (data_len % 2 == 0)
    # The interface name: printable, no tabs (they would make it another field).
    in_if = (col[None, :] > sp1[:, None]) & (col[None, :] < sp2[:, None])
    ok &= ~(in_if & ((u <= 32) | (u >= 127))).any(1)

    # Timestamp "digits[.digits]": exact as float(text) when the digits fit in 2**53.
    ts_len = close - 1
    k = np.arange(W + 1)[None, :]
    in_ts = (k >= 1) & (k < close[:, None])
    dig = _DIGIT[u]
    is_dot = u == ord(".")
    n_dot = (is_dot & in_ts).sum(1)
    ok &= (n_dot <= 1) & ((dig >= 0) | is_dot | ~in_ts).all(1)
    dot = np.where(n_dot == 1, np.argmax(is_dot & in_ts, axis=1), close)
    ok &= (dot > 1) & ((dot < close - 1) | (n_dot == 0))
    digit_cols = in_ts & ~is_dot
    n_digits = digit_cols.sum(1)
    ok_ts = ok & (n_digits <= 18)  # int64 holds 18 digits without overflow
    # Horner over the digit columns, as one int64 per line.
    mantissa = np.zeros(n, np.int64)
    for j in range(1, int(ts_len[ok_ts].max(initial=0)) + 1):
        take = ok_ts & digit_cols[:, j]
        mantissa[take] = mantissa[take] * 10 + dig[take, j]
    # Below 2**53 the mantissa is an exact double, so one correctly rounded division gives
    # exactly float(text); candump's 10.6 digits (1.7e15) are well below it.
    exact = ok_ts & (mantissa < (1 << 53))
    frac_digits = np.where(n_dot == 1, close - dot - 1, 0)
    t = mantissa.astype(np.float64) / (10.0**frac_digits)  # one rounding: == float(text)

    # Hex id (3 or 8 digits) and data.
    hx = _HEX[u]
    id_val = np.zeros(n, np.int64)
    for j in range(8):
        c = np.minimum(sp2 + 1 + j, W)
        take = ok & (j < id_len)
        h = hx[idx, c].astype(np.int64)
        ok &= ~take | (h >= 0)
        id_val = np.where(take, id_val * 16 + h, id_val)
    ok &= (id_val & CAN_ERR_FLAG) == 0
    ok &= (id_len == 8) | (id_val <= CAN_SFF_MASK)  # "800#": damaged, said by the slow path
    id_val = np.where(id_len == 8, (id_val & CAN_EFF_MASK) | CAN_EFF_FLAG, id_val)
    data = np.zeros((n, 8), np.uint8)
    for b in range(8):
        c0 = np.minimum(hashp + 1 + 2 * b, W)
        c1 = np.minimum(c0 + 1, W)
        take = ok & (2 * b < data_len)
        h0, h1 = hx[idx, c0].astype(np.int16), hx[idx, c1].astype(np.int16)
        ok &= ~take | ((h0 >= 0) & (h1 >= 0))
        data[:, b] = np.where(take, (h0 * 16 + h1) & 0xFF, 0).astype(np.uint8)

    fast_ok = ok & exact
    if slow is not None:
        # ``slow``: the lines with control bytes, blank or not as str.strip() says
        fast_ok &= ~slow
        for i in np.flatnonzero(slow).tolist():
            blank[i] = not lines[i].decode("ascii", "replace").strip()
    good = np.flatnonzero(fast_ok)
    if good.size:
        names = [
            lines[i][a + 1 : b]
            for i, a, b in zip(good.tolist(), sp1[good].tolist(), sp2[good].tolist(), strict=True)
        ]
        ch = np.array([out.code(_channel_name(x)) for x in names], np.int16)
        out.put(rows[good], t[good], id_val[good], data_len[good] // 2, data[good], False, ch)
    # Lines the vectorized parser does not take (CAN FD frames, > 15 timestamp digits, the
    # damaged ones): checked one by one exactly as the python-can path does.
    for i in np.flatnonzero(~fast_ok & ~blank).tolist():
        s = lines[i].decode("ascii", "replace").strip()
        reason = classify_candump_line(s)
        if reason is not None:
            skips.skip(reason, f"{path}:{int(numbers[i])}")
            continue
        out.put_line(int(rows[i]), s)
    return int((~blank).sum())
