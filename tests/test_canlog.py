"""CAN log reading (python-can and numpy paths) and candump writing, on the real recording."""

from __future__ import annotations

import gzip
import io
from pathlib import Path

import numpy as np
import pytest

from agent.car.can_frames import CAN_EFF_FLAG, FrameBatch
from agent.car.io import canlog
from agent.car.io.candump import format_candump, write_candump
from agent.car.io.canlog import read_can_log
from agent.model.errors import InputError, SkipCounter

DATA = Path(__file__).resolve().parent / "data"
CORPUS_LOG = DATA / "ars408" / "candump.log"
N_CORPUS = 24878


def _read(path, fast, chunk=65536, skips=None):
    skips = SkipCounter(max_examples=20) if skips is None else skips
    batches = list(read_can_log(path, skips, chunk_frames=chunk, fast=fast))
    return batches, skips


def _assert_same(a: list[FrameBatch], b: list[FrameBatch]) -> None:
    assert [len(x) for x in a] == [len(x) for x in b]
    for x, y in zip(a, b, strict=True):
        for f in ("t", "can_id", "dlc", "data", "fd"):
            u, v = getattr(x, f), getattr(y, f)
            assert u.dtype == v.dtype, f
            assert np.array_equal(u, v), f
        assert x.channels == y.channels
        assert np.array_equal(x.channel, y.channel)


@pytest.fixture(scope="module")
def corpus_lines() -> list[str]:
    return CORPUS_LOG.read_text(encoding="ascii").splitlines()


@pytest.fixture(scope="module")
def corpus_batch() -> FrameBatch:
    batches, skips = _read(CORPUS_LOG, fast=True)
    assert skips.total() == 0
    return FrameBatch.concat(batches)


def _by_hand(lines: list[str]) -> tuple[list[float], list[int], list[bytes]]:
    t, ids, data = [], [], []
    for line in lines:
        ts, _iface, frame = line.split()
        cid, hexdata = frame.split("#")
        t.append(float(ts[1:-1]))
        ids.append(int(cid, 16))
        data.append(bytes.fromhex(hexdata))
    return t, ids, data


def test_both_paths_read_the_corpus_identically(corpus_lines):
    slow, s1 = _read(CORPUS_LOG, fast=False, chunk=4096)
    fast, s2 = _read(CORPUS_LOG, fast=True, chunk=4096)
    assert s1.total() == 0 and s2.total() == 0
    assert [len(b) for b in slow] == [4096] * 6 + [N_CORPUS - 6 * 4096]
    _assert_same(slow, fast)
    # ... and they are the file's frames.
    b = FrameBatch.concat(fast)
    t, ids, data = _by_hand(corpus_lines)
    assert np.array_equal(b.t, np.array(t))  # bit-exact float(text)
    assert b.can_id.tolist() == ids
    assert b.dlc.tolist() == [len(d) for d in data]
    assert [bytes(row[:n]) for row, n in zip(b.data, b.dlc, strict=True)] == data
    assert not b.data[b.dlc == 4][:, 4:].any()  # zero padded


def test_gz_reads_the_same(tmp_path, corpus_batch):
    gz = tmp_path / "radar.log.gz"
    gz.write_bytes(gzip.compress(CORPUS_LOG.read_bytes()))
    for fast in (False, True):
        batches, skips = _read(gz, fast)
        assert skips.total() == 0
        _assert_same([FrameBatch.concat(batches)], [corpus_batch])


DAMAGED = {
    # line inserted -> (reason, or None if the line is good and read)
    "(1591372012.437400) can0 60B#5F5F2BC": canlog.R_DAMAGED,  # truncated: odd hex
    "(1591372012.437401) can0 60B#5F5F2": canlog.R_DAMAGED,
    "#$%&garbage@@ 123": canlog.R_DAMAGED,
    "(1591372012.437402) can0 60Z#00": canlog.R_DAMAGED,  # not hex
    "(1591372012.437403) can0 60B#5F5F2BCC802001930011": canlog.R_DAMAGED,  # 10 bytes
    "(1591372012.437404 can0 60B#00": canlog.R_DAMAGED,
    "(1591372012.437405) can0 60B5F5F": canlog.R_DAMAGED,
    "(1591372012.437406) can0 6#00": canlog.R_DAMAGED,  # 1-digit id
    "(1591372012.437406) can0 800#00": canlog.R_DAMAGED,  # 3 digits: 11-bit, but > 0x7FF
    "(1591372012.437407) can0 20000080#0000000000000000": canlog.R_ERROR,
    "(1591372012.437408) can0 60B#R": canlog.R_REMOTE,
    "(1591372012.437409) can0 60B##1001122": None,  # a 3-byte CAN FD frame
    "(1591372012.437409) can0 60B##100112233445566778899AABBCC": canlog.R_DAMAGED,  # FD 13 B
    "(1591372012.437409) can0 60B##A0011": canlog.R_DAMAGED,  # flags not a digit
    "(1591372012.437410) can0 60B#5F5F": None,  # truncated at a byte boundary: a 2-byte frame
    "(1591372012.437411) can0 12345678#AA": None,  # extended id
    "(1591372012.4374123456789) can0 123#01": None,  # too many digits for the numpy path
    "  (1591372012.437413) can0 123#02  ": None,  # surrounding blanks
    "": None,  # blank line: ignored, not counted
}


def test_damaged_lines_are_counted_with_line_numbers(tmp_path, corpus_lines):
    lines = list(corpus_lines)
    where = {}
    # Spread the bad lines through the file (after line 100, 200, ...).
    for k, bad in enumerate(DAMAGED):
        at = 100 * (k + 1) + k
        lines.insert(at, bad)
        where[bad] = at + 1  # 1-based line number
    lines.append("(1591372162.0) can0 60B#5F5F2BCC802001")  # last line, no newline, 7 bytes
    path = tmp_path / "damaged.log"
    path.write_text("\n".join(lines), encoding="ascii")

    results = {}
    for fast in (False, True):
        batches, skips = _read(path, fast, chunk=5000)
        results[fast] = (batches, skips)
        good = sum(1 for r in DAMAGED.values() if r is None) - 1  # the blank line
        assert sum(len(b) for b in batches) == N_CORPUS + good + 1
        expected = {}
        for bad, reason in DAMAGED.items():
            if reason is not None:
                expected[reason] = expected.get(reason, 0) + 1
                assert f"{path}:{where[bad]}" in skips.examples[reason]
        assert skips.as_dict() == expected
    _assert_same(results[False][0], results[True][0])
    b = FrameBatch.concat(results[True][0])
    short = np.flatnonzero(b.t == 1591372012.437410)
    assert b.dlc[short].tolist() == [2]
    assert b.can_id[b.t == 1591372012.437411].tolist() == [0x12345678 | CAN_EFF_FLAG]
    assert b.t[b.can_id == 0x123][0] == float("1591372012.4374123456789")
    assert b.dlc[-1] == 7 and b.t[-1] == 1591372162.0


def test_crlf_line_endings(tmp_path, corpus_lines):
    path = tmp_path / "crlf.log"
    path.write_bytes(("\r\n".join(corpus_lines[:500]) + "\r\n").encode())
    a, s1 = _read(path, False)
    b, s2 = _read(path, True)
    assert s1.total() == s2.total() == 0
    assert sum(len(x) for x in a) == 500
    _assert_same(a, b)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(InputError, match="no such file") as e:
        read_can_log(tmp_path / "nope.log", SkipCounter())
    assert e.value.path == str(tmp_path / "nope.log")
    empty = tmp_path / "empty.log"
    empty.write_bytes(b"")
    blank = tmp_path / "blank.log"
    blank.write_bytes(b"\n\n  \n")
    for p in (empty, blank):
        for fast in (False, True):
            batches, skips = _read(p, fast)
            assert batches == []
            assert skips.as_dict() == {canlog.R_EMPTY: 1}
    with pytest.raises(InputError):
        read_can_log(tmp_path / "radar.txt", SkipCounter())  # not a log format we know


def test_asc_through_python_can(tmp_path, corpus_batch):
    import can

    head = corpus_batch.take(slice(0, 300))
    path = tmp_path / "radar.asc"
    with can.ASCWriter(str(path)) as w:
        for i in range(len(head)):
            n = int(head.dlc[i])
            w.on_message_received(
                can.Message(
                    timestamp=float(head.t[i]),
                    arbitration_id=int(head.can_id[i]),
                    is_extended_id=False,
                    data=bytes(head.data[i, :n]),
                )
            )
    batches, skips = _read(path, fast=False)
    b = FrameBatch.concat(batches)
    assert skips.total() == 0
    assert np.array_equal(b.can_id, head.can_id)
    assert np.array_equal(b.dlc, head.dlc)
    assert np.array_equal(b.data, head.data)


def test_write_candump_reproduces_the_recording(tmp_path, corpus_batch):
    out = tmp_path / "radar.log"
    n = write_candump(out, corpus_batch.t, corpus_batch.can_id, corpus_batch.data, corpus_batch.dlc)
    assert n == N_CORPUS
    assert out.read_bytes() == CORPUS_LOG.read_bytes()  # byte for byte, as candump wrote it


def test_write_candump_forms(tmp_path):
    t = np.array([0.0, 9.9999996, 1700000000.1234565, 12.5])
    ids = np.array([0x001, 0x7FF, 0x800, 0x1FFFFFFF])
    payloads = [b"", b"\x01", b"\xab\xcd", bytes(range(8))]
    text = format_candump(t, ids, payloads, iface="vcan1").decode()
    assert text.splitlines() == [
        "(0.000000) vcan1 001#",
        "(10.000000) vcan1 7FF#01",
        f"({1700000000.1234565:.6f}) vcan1 00000800#ABCD",
        "(12.500000) vcan1 1FFFFFFF#0001020304050607",
    ]
    # A text file object, then read back by python-can's reader.
    buf = io.StringIO()
    write_candump(buf, t, ids, payloads)
    p = tmp_path / "forms.log"
    p.write_text(buf.getvalue())
    for fast in (False, True):
        b = FrameBatch.concat(_read(p, fast)[0])
        # 8 digits: read back as 29-bit frames, with the flag
        assert b.can_id.tolist() == [0x001, 0x7FF, 0x800 | CAN_EFF_FLAG, 0x1FFFFFFF | CAN_EFF_FLAG]
        assert b.dlc.tolist() == [0, 1, 2, 8]
        assert np.allclose(b.t, t, atol=5e-7)
    with pytest.raises(ValueError):
        format_candump(np.array([1.0]), np.array([1]), [bytes(9)])


def test_truncated_gz_keeps_what_was_written(tmp_path, corpus_batch):
    z = gzip.compress(CORPUS_LOG.read_bytes())
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(z[: len(z) // 2])  # a recording cut off by a power loss
    got = {}
    for fast in (False, True):
        batches, skips = _read(cut, fast)
        assert skips.as_dict() == {canlog.R_UNREADABLE: 1}
        got[fast] = FrameBatch.concat(batches)
        n = len(got[fast])
        assert N_CORPUS // 3 < n < N_CORPUS
        _assert_same([got[fast]], [corpus_batch.take(slice(0, n))])
    _assert_same([got[False]], [got[True]])
