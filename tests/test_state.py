"""The persistent seq counter: counts up, never repeats across restarts or kill -9."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from agent.model.errors import InputError
from agent.model.state import SeqCounter, default_state_dir

REPO = Path(__file__).resolve().parents[1]


def test_counts_up_from_one_and_continues_after_a_clean_restart(tmp_path):
    with SeqCounter(tmp_path, "probe-01", block=4) as c:
        assert [c.next() for _ in range(6)] == [1, 2, 3, 4, 5, 6]
        assert c.reservations == 2 and c.reserved_until == 9
    with SeqCounter(tmp_path, "probe-01", block=4) as c:
        # The rest of the reserved block (7, 8) is skipped, never reused.
        assert c.peek() == 9
        assert c.next() == 9


def test_reservation_is_on_disk_before_the_seq_is_returned(tmp_path):
    c = SeqCounter(tmp_path, "probe-01", block=3)
    for _ in range(7):
        seq = c.next()
        recorded = int(c.path.read_text().split()[2])
        assert seq < recorded  # what a crash right now would restart from
    c.close()


def test_each_vehicle_has_its_own_count(tmp_path):
    a = SeqCounter(tmp_path, "probe-01")
    b = SeqCounter(tmp_path, "probe/../02")  # any id is a safe file name
    assert (a.next(), a.next(), b.next()) == (1, 2, 1)
    assert b.path.parent == a.path.parent == tmp_path / "seq"
    a.close()
    b.close()


def test_floor_lifts_the_count_but_never_lowers_it(tmp_path):
    with SeqCounter(tmp_path, "v", floor=500) as c:
        assert c.next() == 500
    with SeqCounter(tmp_path, "v", floor=3) as c:
        assert c.next() > 500


def test_two_counters_on_one_state_are_refused(tmp_path):
    with SeqCounter(tmp_path, "v"), pytest.raises(InputError, match="in use"):
        SeqCounter(tmp_path, "v")


def test_damaged_state_is_refused_not_guessed(tmp_path):
    with SeqCounter(tmp_path, "v") as c:
        c.next()
        path = c.path
    path.write_bytes(b"\x00\x00garbage")
    with pytest.raises(InputError, match="damaged seq state") as e:
        SeqCounter(tmp_path, "v")
    assert str(path) in str(e.value)
    # ...and the refusal left no lock behind.
    path.write_text("parkagent-seq/1 v 42\n")
    with SeqCounter(tmp_path, "v") as c:
        assert c.next() == 42


def test_leftover_temp_file_from_a_crash_is_harmless(tmp_path):
    with SeqCounter(tmp_path, "v", block=2) as c:
        c.next()
        path = c.path
    path.with_name(f".{path.name}.tmp").write_text("half")  # write_atomic's temporary
    with SeqCounter(tmp_path, "v", block=2) as c:
        assert c.next() == 3


def test_default_state_dir_follows_systemd(monkeypatch):
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/parkagent:/var/lib/other")
    assert default_state_dir() == Path("/var/lib/parkagent")
    monkeypatch.delenv("STATE_DIRECTORY")
    assert default_state_dir() == Path("/var/lib/parkagent")


CHILD = textwrap.dedent(
    """
    import sys
    from agent.model.state import SeqCounter

    c = SeqCounter(sys.argv[1], "probe-01", block=int(sys.argv[2]))
    while True:
        print(c.next(), flush=True)
    """
)


def _run_and_kill(state_dir: Path, block: int, n: int) -> tuple[list[int], list[int]]:
    """The first ``n`` seqs the child printed, and all it printed before the kill.

    The child runs ahead of the reader by up to a pipe buffer, so what it printed
    after our first ``n`` lines is drained after the kill: those seqs were handed out too.
    """
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(state_dir), str(block)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    seen = []
    deadline = time.monotonic() + 15
    try:
        while len(seen) < n and time.monotonic() < deadline:
            line = child.stdout.readline()
            if not line:
                break
            seen.append(int(line))
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
        rest = [int(line) for line in child.stdout.read().splitlines() if line.strip()]
        child.stdout.close()
    assert len(seen) == n
    return seen, seen + rest


def test_kill_9_never_reuses_a_seq(tmp_path):
    everything: list[int] = []
    for round_, n in enumerate((37, 50, 11)):
        seen, printed = _run_and_kill(tmp_path, block=8, n=n)
        if everything:
            assert seen[0] > max(everything), f"restart {round_} reused a seq"
            # ...and skipped at most one block: the rest of the block reserved last, plus
            # the one seq that next() may have returned but the kill kept from printing.
            assert seen[0] - max(everything) <= 8 + 1
        assert printed == list(range(seen[0], seen[0] + len(printed)))
        everything += printed
    assert len(set(everything)) == len(everything)
