"""The durable spool: crash survival, torn tails, rotation, the size bound."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import msgpack
import pytest

from agent.car.sinks.spool import SpoolSink, last_spooled_seq, read_spool, scan_spool, spool_files
from agent.model.errors import InputError, SkipCounter
from agent.model.messages import encode, read_messages

REPO = Path(__file__).resolve().parents[1]


def _msg(seq: int, pad: int = 40) -> dict:
    return {
        "schema": "parkagent.occupancy/1",
        "vehicle_id": "probe-01",
        "seq": seq,
        "pad": "x" * pad,
    }


def _seqs(directory) -> list[int]:
    return [m["seq"] for m in read_spool(directory)]


WRITER = textwrap.dedent(
    """
    import sys
    from agent.car.sinks.spool import SpoolSink

    spool = SpoolSink(sys.argv[1], max_file_bytes=4096, max_total_bytes=1 << 30)
    seq = 1
    while True:
        spool.write({"vehicle_id": "probe-01", "seq": seq, "pad": "p" * (seq % 97)})
        # Reported only after write() returned: the message is on the medium.
        print(seq, flush=True)
        seq += 1
    """
)


def _kill_writer_after(spool_dir, n: int) -> list[int]:
    """Runs WRITER on ``spool_dir``, SIGKILLs it once it has reported ``n`` messages written
    (mid-loop, wherever it is); returns every seq it reported."""
    child = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(spool_dir)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    reported = []
    deadline = time.monotonic() + 20
    try:
        while len(reported) < n and time.monotonic() < deadline:
            line = child.stdout.readline()
            if not line:
                break
            reported.append(int(line))
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
        # What the child reported after we stopped reading is still in the pipe: every
        # one of those was written too.
        reported += [int(x) for x in child.stdout.read().split()]
        child.stdout.close()
    assert child.returncode == -signal.SIGKILL
    return reported


def test_kill_9_loses_nothing_reported_written(tmp_path):
    spool_dir = tmp_path / "spool"
    reported = _kill_writer_after(spool_dir, 300)
    assert len(reported) >= 300, "the writer did not get going"

    skips = SkipCounter()
    got = [m["seq"] for m in read_spool(spool_dir, skips)]
    assert set(reported) <= set(got)
    # In order, no duplicates, no holes; at most the one written-but-not-yet-reported.
    assert got == list(range(1, len(got) + 1))
    assert len(got) - len(reported) <= 1
    assert len(spool_files(spool_dir)) > 1  # it rotated while writing

    # The next writer starts a fresh file, after the last one, and the reader sees both.
    before = spool_files(spool_dir)
    with SpoolSink(spool_dir) as spool:
        spool.write(_msg(len(got) + 1))
        assert spool.current_file not in before
    after = spool_files(spool_dir)
    assert after[:-1] == before and after[-1].name == f"spool-{len(got) + 1:012d}.msgpack"
    assert _seqs(spool_dir) == list(range(1, len(got) + 2))


def test_kill_9_mid_write_with_damaged_records_in_the_spool(tmp_path):
    """issue 16: the spool a killed writer leaves, with damaged records (a map whose key is
    a map; nesting 500 deep) in an older file: every reported message is read, the damaged
    ones are counted and skipped, and the seq floor is right."""
    spool_dir = tmp_path / "spool"
    spool_dir.mkdir()
    deep: list = []
    for _ in range(500):
        deep = [deep]
    old = spool_dir / "spool-000000000000.msgpack"
    old.write_bytes(bytes.fromhex("8181a1610102") + msgpack.packb({"seq": 0, "gaps": deep}))
    reported = _kill_writer_after(spool_dir, 200)
    assert len(reported) >= 200, "the writer did not get going"
    skips = SkipCounter()
    got = [m["seq"] for m in read_spool(spool_dir, skips)]
    assert set(reported) <= set(got)
    assert got == list(range(1, len(got) + 1))
    assert skips.counts["spool damaged record"] == 2
    assert last_spooled_seq(spool_dir) == got[-1]


def _fill(directory, seqs, **kw) -> None:
    with SpoolSink(directory, fsync=False, **kw) as spool:
        for s in seqs:
            spool.write(_msg(s))


def test_torn_tail_is_ignored_counted_and_not_appended_to(tmp_path):
    d = tmp_path / "spool"
    _fill(d, range(1, 11))
    [path] = spool_files(d)
    whole = encode(_msg(11), "msgpack")
    with open(path, "ab") as f:
        f.write(whole[: len(whole) // 2])  # the power went mid-record

    skips = SkipCounter()
    assert [m["seq"] for m in read_spool(d, skips)] == list(range(1, 11))
    assert skips.counts["spool torn tail"] == 1
    assert skips.counts["spool torn bytes"] == len(whole) // 2
    assert skips.examples["spool torn tail"][0] == f"{path}:{path.stat().st_size - len(whole) // 2}"

    _fill(d, [11, 12])
    assert _seqs(d) == list(range(1, 13))  # nothing lost behind the garbage
    assert len(spool_files(d)) == 2
    assert scan_spool(d).torn_bytes == len(whole) // 2  # left in place, still counted


def test_zero_filled_tail_is_torn_not_messages(tmp_path):
    # Some file systems grow the file before the data lands: the tail reads as zeros,
    # which msgpack happily decodes as the integer 0, again and again.
    d = tmp_path / "spool"
    _fill(d, [1, 2, 3])
    [path] = spool_files(d)
    with open(path, "ab") as f:
        f.write(b"\0" * 37)
    scan = scan_spool(d)
    assert [m["seq"] for m in scan.messages] == [1, 2, 3]
    assert scan.torn_bytes == 37


def test_truncated_last_file_reads_without_error(tmp_path):
    d = tmp_path / "spool"
    _fill(d, range(1, 41), max_file_bytes=500)
    files = spool_files(d)
    last = files[-1]
    size = last.stat().st_size
    os.truncate(last, size - 3)
    skips = SkipCounter()
    got = [m["seq"] for m in read_spool(d, skips)]
    assert got == list(range(1, 40))  # only the cut message is gone
    assert skips.counts["spool torn tail"] == 1
    # The other files are complete msgpack streams that the message reader takes as is.
    assert [m["seq"] for m in read_messages(files[0])] == got[: len(read_messages(files[0]))]


def test_garbage_inside_one_file_does_not_hide_the_others(tmp_path):
    d = tmp_path / "spool"
    _fill(d, range(1, 31), max_file_bytes=400)
    files = spool_files(d)
    assert len(files) >= 3
    data = bytearray(files[1].read_bytes())
    data[5:9] = b"\xc1\xc1\xc1\xc1"  # 0xc1 is never valid msgpack
    files[1].write_bytes(bytes(data))
    scan = scan_spool(d)
    got = [m["seq"] for m in scan.messages]
    later = [m["seq"] for f in files[2:] for m in read_messages(f)]
    assert set(later) <= set(got)
    assert len(scan.torn) == 1 and scan.torn[0].path == files[1]


def test_rotation_names_files_by_their_first_seq(tmp_path):
    d = tmp_path / "spool"
    _fill(d, range(100, 160), max_file_bytes=600)
    files = spool_files(d)
    assert len(files) > 3
    for f in files:
        msgs = read_messages(f)
        assert f.name == f"spool-{msgs[0]['seq']:012d}.msgpack"
        assert f.stat().st_size <= 600
    assert [m["seq"] for f in files for m in read_messages(f)] == list(range(100, 160))


def test_a_message_bigger_than_a_segment_gets_its_own_file(tmp_path):
    d = tmp_path / "spool"
    with SpoolSink(d, max_file_bytes=500, max_total_bytes=10_000, fsync=False) as spool:
        spool.write(_msg(1))
        spool.write(_msg(2, pad=2000))
        spool.write(_msg(3))
    assert [len(read_messages(f)) for f in spool_files(d)] == [1, 1, 1]
    assert _seqs(d) == [1, 2, 3]


def test_size_bound_deletes_oldest_first(tmp_path):
    d = tmp_path / "spool"
    bound = 2000
    with SpoolSink(d, max_file_bytes=500, max_total_bytes=bound, fsync=False) as spool:
        for s in range(1, 201):
            spool.write(_msg(s))
            assert spool.total_bytes <= bound
        assert spool.deleted_files > 0
    total = sum(f.stat().st_size for f in spool_files(d))
    assert bound - 500 < total <= bound
    got = _seqs(d)
    # What is left is the newest messages, one contiguous run ending at the last.
    assert got == list(range(got[0], 201))
    assert got[0] > 1


def test_shrinking_the_bound_applies_when_the_next_writer_opens(tmp_path):
    d = tmp_path / "spool"
    _fill(d, range(1, 101), max_file_bytes=500, max_total_bytes=100_000)
    with SpoolSink(d, max_file_bytes=500, max_total_bytes=1000, fsync=False) as spool:
        assert spool.total_bytes <= 1000
    assert _seqs(d)[-1] == 100


def test_one_writer_per_spool(tmp_path):
    d = tmp_path / "spool"
    with SpoolSink(d, fsync=False), pytest.raises(InputError, match="in use"):
        SpoolSink(d, fsync=False)
    SpoolSink(d, fsync=False).close()  # released on close


def test_empty_file_left_by_a_crash_is_removed(tmp_path):
    d = tmp_path / "spool"
    _fill(d, [1, 2])
    (d / "spool-000000000003.msgpack").touch()
    with SpoolSink(d, fsync=False):
        assert [f.name for f in spool_files(d)] == ["spool-000000000001.msgpack"]


def test_messages_without_seq_and_repeated_first_seqs(tmp_path):
    d = tmp_path / "spool"
    _fill(d, [5])
    _fill(d, [5])  # a replay writing the same seq again: both files are kept
    with SpoolSink(d, fsync=False) as spool:
        spool.write({"no": "seq"})
    names = [f.name for f in spool_files(d)]
    assert names == [
        "spool-000000000005.msgpack",
        "spool-000000000005-1.msgpack",
        "spool-000000000006.msgpack",
    ]
    assert len(read_spool(d)) == 3


def test_write_failure_starts_a_fresh_file(tmp_path, monkeypatch):
    d = tmp_path / "spool"
    spool = SpoolSink(d, fsync=False)
    spool.write(_msg(1))
    first = spool.current_file
    real_write = os.write

    def short_then_fail(fd, data):
        real_write(fd, bytes(data[:3]))  # a partial record reaches the file...
        raise OSError(28, "No space left on device")  # ...then the disk is full

    monkeypatch.setattr(os, "write", short_then_fail)
    with pytest.raises(OSError):
        spool.write(_msg(2))
    monkeypatch.setattr(os, "write", real_write)
    spool.write(_msg(3))
    spool.close()
    assert spool_files(d)[0] == first
    scan = scan_spool(d)
    assert [m["seq"] for m in scan.messages] == [1, 3]
    assert scan.torn_bytes == 0  # the partial record was cut off again


def test_missing_spool_dir_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="no such spool"):
        read_spool(tmp_path / "nope")
    assert read_spool(tmp_path) == []


def test_bad_sizes_are_refused(tmp_path):
    with pytest.raises(ValueError):
        SpoolSink(tmp_path / "s", max_file_bytes=1000, max_total_bytes=999)


def test_last_spooled_seq_reads_the_newest_file(tmp_path):
    d = tmp_path / "spool"
    assert last_spooled_seq(d) is None
    _fill(d, range(1, 30), max_file_bytes=300)
    assert last_spooled_seq(d) == 29
    newest = spool_files(d)[-1]
    newest.write_bytes(b"\x00" * 8)  # a newest file with nothing readable in it
    assert last_spooled_seq(d) == max(
        m["seq"] for f in spool_files(d)[:-1] for m in read_messages(f)
    )
