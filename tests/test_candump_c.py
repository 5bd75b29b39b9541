"""The candump reader's compiled path (agent/car/io/_candump.c) gives what the numpy path
gives, frame for frame and skip for skip: on the real recording, on every trip the suite
ships, and on lines that are nearly of the plain form (which it must leave to the others)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from conftest import DATA, REPO

from agent.car.io import candump_c
from agent.car.io.canlog import read_can_log
from agent.model.errors import SkipCounter

LOGS = [
    DATA / "ars408" / "candump.log",
    *sorted(REPO.glob("replay_logs/*/radar.log")),
    *sorted(DATA.glob("second-opinion/*/radar.log.gz")),
]

# Lines the plain form does not cover (or covers only just): each goes to whichever parser
# takes it, and the two paths must agree on the frame or on the skip.
NEAR_PLAIN = [
    "(1715695202.300000) can0 60A#0011223344556677",
    "(1715695202.300000) can0 60a#00aabbCCddEEff11",
    "(1715695202) can0 60A#00",
    "(1715695202.3) vcan12 1FFFFFFF#00",
    "(1715695202.300000) can0 0000060A#0102",
    "(1715695202.300000) can0 800#01",
    "(1715695202.300000) can0 2000060A#01",
    "(1715695202.300000) can0 60A#",
    "(1715695202.300000) can0 60A#R",
    "(1715695202.300000) can0 60A#0",
    "(1715695202.300000) can0 60A#001122334455667788",
    "(1715695202.300000) can0 60A##100112233445566778899AABB",
    "(1715695202.300000) can0 60A##1001122334455667788",
    "(1715695202.300000) can0 60A##A00",
    "(1715695202.300000) can0 60A##",
    "(1715695202.300000) can0 60A#0011 R",
    "(1715695202.300000) can0 60A#0011 ",
    "(1715695202.300000)  can0 60A#0011",
    "(1715695202.300000) can0  60A#0011",
    "(1715695202.300000)\tcan0 60A#0011",
    "(.300000) can0 60A#0011",
    "(1715695202.) can0 60A#0011",
    "(17156.952.02) can0 60A#0011",
    "() can0 60A#0011",
    "(9007199254740993) can0 60A#0011",
    "(1234567890123456789) can0 60A#0011",
    "(1715695202.300000) ca\xe9 60A#0011",
    "(1715695202.300000) 007 60A#0011",
    "(1715695202.300000) can0 6 0A#0011",
    "(1715695202.300000) can0 60AB#0011",
    "1715695202.300000 can0 60A#0011",
    "",
    "   ",
    "(1715695202.300000) can0 60A#00112\x00",
    "(1715695202.300000) can" + "9" * 300 + " 60A#0011",
]


def _read(path: Path, compiled: bool, monkeypatch) -> tuple[list, list]:
    with monkeypatch.context() as m:
        if not compiled:
            m.setattr(candump_c, "LIB", None)
        skips = SkipCounter(max_examples=50)
        batches = list(read_can_log(path, skips, chunk_frames=4096, fast=True))
    return batches, sorted(skips.counts.items()) + sorted(
        (k, tuple(v)) for k, v in skips.examples.items()
    )


def _assert_same(a, b) -> None:
    assert [len(x) for x in a] == [len(x) for x in b]
    for x, y in zip(a, b, strict=True):
        for f in ("t", "can_id", "dlc", "data", "fd", "channel"):
            u, v = getattr(x, f), getattr(y, f)
            assert u.dtype == v.dtype and np.array_equal(u, v), f
        assert x.channels == y.channels


def test_the_compiled_path_is_built():
    # CI builds it (gcc is there); without it the numpy path runs, and this says so.
    if os.environ.get("PARKAGENT_KERNELS", "").lower() == "numpy":
        pytest.skip("PARKAGENT_KERNELS=numpy asks for the numpy path")
    assert candump_c.LIB is not None


@pytest.mark.parametrize("path", LOGS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_same_frames_on_every_shipped_log(path, monkeypatch):
    fast, s1 = _read(path, True, monkeypatch)
    ref, s2 = _read(path, False, monkeypatch)
    assert sum(len(b) for b in fast) > 1000
    _assert_same(fast, ref)
    assert s1 == s2


@pytest.mark.parametrize("repeat", [1, 20])
def test_near_plain_lines_go_where_the_numpy_path_puts_them(tmp_path, monkeypatch, repeat):
    # repeat=20: each line in a run of its own length, so the numpy layouts meet it too.
    lines = []
    for i, line in enumerate(NEAR_PLAIN):
        lines += [line] * repeat
        lines.append(f"(1715695203.{i:06d}) can1 123#{i:02X}")
    path = tmp_path / "radar.log"
    path.write_bytes("\n".join(lines).encode("latin-1") + b"\n")
    fast, s1 = _read(path, True, monkeypatch)
    ref, s2 = _read(path, False, monkeypatch)
    _assert_same(fast, ref)
    assert s1 == s2
    assert sum(len(b) for b in ref) > len(NEAR_PLAIN) and s2  # frames and skips both


def test_a_block_of_plain_lines_only(tmp_path, monkeypatch):
    # Every line plain (the compiled path's whole-block case), names that candump's number
    # rule makes one ("007" and "7"), classic and CAN FD frames mixed.
    lines = []
    for i in range(200):
        iface = ("007", "7", "can0", "vcan12")[i % 4]
        frame = (
            f"60A##1{i % 256:02X}" + "00" * 11 if i % 7 == 0 else f"{i % 0x7FF:03X}#{i % 256:02X}"
        )
        lines.append(f"(1715695203.{i:06d}) {iface} {frame}")
    path = tmp_path / "radar.log"
    path.write_text("\n".join(lines) + "\n")
    fast, s1 = _read(path, True, monkeypatch)
    ref, s2 = _read(path, False, monkeypatch)
    _assert_same(fast, ref)
    assert s1 == s2 == [] and sum(len(b) for b in ref) == 200
    assert set(ref[0].channels) == {"7", "can0", "vcan12"} and ref[0].width == 64


def test_rows_widen_at_a_late_can_fd_frame(tmp_path, monkeypatch):
    # Classic frames fill rows of 8 bytes; a block's first CAN FD frame, here its last
    # line, has the block parsed again with rows of 64, and the frames are those the numpy
    # path gives. A log of two blocks, the first classic only: the batches widen once.
    classic = [
        f"(1715695203.{i:06d}) can{i % 2} {i % 0x7FF:03X}#{i % 256:02X}11" for i in range(300)
    ]
    fd_line = "(1715695204.000000) can1 60A##1" + "AB" * 12
    block = ("\n".join(classic) + "\n").encode()
    narrow = candump_c.parse_block(block)
    if narrow is None:
        pytest.skip("the compiled path is not built")
    assert narrow.data.shape == (300, 8) and narrow.ok.all()
    wide = candump_c.parse_block(block + fd_line.encode() + b"\n")
    assert wide.data.shape == (301, 64) and wide.ok.all()
    assert np.array_equal(wide.data[:300, :8], narrow.data) and not wide.data[:300, 8:].any()
    assert wide.nbytes[-1] == 12 and wide.data[-1, :12].tolist() == [0xAB] * 12
    path = tmp_path / "radar.log"
    path.write_text("\n".join(classic * 120 + [fd_line, *classic]) + "\n")
    assert path.stat().st_size > 1 << 20  # canlog reads blocks of 1 MiB: two of them
    fast, s1 = _read(path, True, monkeypatch)
    ref, s2 = _read(path, False, monkeypatch)
    _assert_same(fast, ref)
    assert s1 == s2 == [] and {b.width for b in ref} == {8, 64}


def test_a_block_of_short_lines_is_counted(tmp_path, monkeypatch):
    # More lines than the rows allocated for the block's bytes (blank ones, a short frame
    # line): the lines are counted and the block parsed again, to the same frames.
    lines = ["", "(1) a 001#", "", "(1.5) b 7FF#00"] * 50 + ["(2.000000) can0 60A#0011"]
    block = ("\n".join(lines) + "\n").encode()
    assert len(lines) > len(block) // candump_c.BYTES_PER_LINE_GUESS + 1
    parsed = candump_c.parse_block(block)
    if parsed is None:
        pytest.skip("the compiled path is not built")
    assert len(parsed.starts) == len(lines) and int(parsed.ok.sum()) == 101
    path = tmp_path / "radar.log"
    path.write_bytes(block)
    fast, s1 = _read(path, True, monkeypatch)
    ref, s2 = _read(path, False, monkeypatch)
    _assert_same(fast, ref)
    assert s1 == s2 and sum(len(b) for b in ref) == 101
