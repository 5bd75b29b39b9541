"""The fuzz smoke run (issue 16, item 2): every target of agent.lab.fuzz, a few hundred inputs
each with a fixed seed (the same inputs every run), in a child process under the same
memory limit and per-input time limit as the long run (``python -m agent.lab.fuzz``).

Below it, the defects the fuzzer found, each as the smallest input it shrank them to.
"""

from __future__ import annotations

import gzip
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("hypothesis")  # the test extra; tests/run.sh installs it

from agent.lab.fuzz.targets import TARGETS  # noqa: E402
from agent.model.errors import InputError, SkipCounter  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SMOKE_INPUTS = {"pipeline": 60}  # a whole pipeline per input: fewer
DEFAULT_INPUTS = 150
SEED = 16


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_fuzz_smoke(name, tmp_path):
    n = SMOKE_INPUTS.get(name, DEFAULT_INPUTS)
    out = tmp_path / "fuzz.json"
    cmd = [
        sys.executable, "-m", "agent.lab.fuzz", "--target", name, "--inputs", str(n),
        "--seed", str(SEED), "--timeout-s", "60", "--memory-mb", "3072",
        "--json", str(out),
    ]  # fmt: skip
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=1200)
    assert out.exists(), p.stderr[-3000:]
    [r] = json.loads(out.read_text())
    assert r["defects"] == [], json.dumps(r["defects"], indent=1)[:4000]
    assert p.returncode == 0, p.stdout[-2000:]
    assert r["inputs"] >= n  # every input ran (shrinking adds none: no defect)


def test_the_runner_reports_a_defect_with_its_input():
    """The harness itself: a check that fails for some inputs is reported, shrunk."""
    from hypothesis import strategies as st

    from agent.lab.fuzz.runner import fuzz
    from agent.lab.fuzz.targets import Target

    def check(x: bytes) -> None:
        if b"\x07" in x:
            raise ValueError("a bell")
        if b"\x08" in x:
            raise InputError("f", "ours: allowed")

    r = fuzz(Target("t", "", lambda: st.binary(), check), 400, seed=1, max_defects=1)
    assert len(r.defects) == 1 and r.defects[0].error == "ValueError: a bell"
    assert r.defects[0].example == repr(b"\x07")  # shrunk to the smallest
    assert r.own_errors > 0


def test_the_runner_stops_a_hang():
    from hypothesis import strategies as st

    from agent.lab.fuzz.runner import fuzz
    from agent.lab.fuzz.targets import Target

    def check(x: int) -> None:
        while x > 5:
            pass

    r = fuzz(Target("t", "", lambda: st.integers(0, 10), check), 50, timeout_s=0.5, shrink=False)
    assert r.defects and r.defects[0].error.startswith("Hang")


# ------------------------------------------------------------- defects the fuzzer found


def test_found_a_gz_log_whose_first_block_is_corrupt(tmp_path):
    """zlib.error escaped read_can_log when the very first read of a .gz failed."""
    from agent.car.io.canlog import read_can_log

    raw = bytearray(gzip.compress(b"(1715695200.074900) can0 60A#02000110\n", mtime=0))
    raw[int(0.7 * len(raw))] ^= 1 << 3
    p = tmp_path / "r.log.gz"
    p.write_bytes(bytes(raw))
    for fast in (False, True):
        with pytest.raises(InputError, match="cannot read"):
            list(read_can_log(p, SkipCounter(), fast=fast))


def test_found_a_json_message_with_a_400_digit_time():
    """validate_message raised OverflowError (math.isfinite of a 400-digit integer): JSON
    Lines carry integers of any size, msgpack only 64 bits."""
    from agent.model.messages import iter_messages, validate_message

    line = (
        b'{"schema": "parkagent.occupancy/1", "vehicle_id": "probe-01", "seq": 1, '
        b'"segment": {"t_start": 1' + b"0" * 400 + b', "t_end": 1715695230.0}, "stalls": []}\n'
    )
    s = SkipCounter()
    assert list(iter_messages(line, "m.jsonl", s)) == []
    assert s.counts["messages: damaged record"] == 1
    msg = json.loads(line)
    assert validate_message(msg) is not None  # a reason, not an exception


def test_found_a_long_candump_line_that_starts_blank(tmp_path):
    """The numpy reader cut long lines to 65 bytes before looking at them, so a line of 65
    spaces and then text was blank to it (an "empty file") and damaged to python-can's."""
    from agent.car.io.canlog import read_can_log

    p = tmp_path / "r.log"
    p.write_bytes(b" " * 65 + b"1715695200.000000) can0 60A#03000010\n")
    counts = []
    for fast in (False, True):
        s = SkipCounter()
        assert list(read_can_log(p, s, fast=fast)) == []
        counts.append(s.as_dict())
    assert counts[0] == counts[1] == {"damaged candump line": 1}


@pytest.mark.parametrize(
    "text",
    [
        "[[radar.sensors]]\nid = 0\nx = 2" + "9" * 400 + "\n",
        "[[radar.sensors]]\nid = 0\nfov_deg = " + "9" * 400 + "\n",
    ],
)
def test_found_a_vehicle_file_with_a_400_digit_number(text):
    """vehicle._num raised OverflowError (math.isfinite of a 400-digit integer)."""
    from agent.model.vehicle import parse_vehicle

    with pytest.raises(InputError, match="must be a number"):
        parse_vehicle("[vehicle]\nid = 'v'\n" + text, "v.toml")


def test_a_config_file_with_a_400_digit_number():
    """float() of [gps] loss_s would have raised OverflowError (found with the vehicle's)."""
    from agent.car.config import parse_config
    from agent.model.bounds import parse_toml

    for text in ("[gps]\nloss_s = " + "9" * 400, "[gps]\nbaud = " + "9" * 400):
        with pytest.raises(InputError, match=r"a\.toml: \[gps\]"):
            parse_config(parse_toml(text, "a.toml"), "a.toml")


def _blf_with(obj: bytes) -> bytes:
    from agent.lab.fuzz import seeds

    return seeds.log_file("blf") + obj + b"\0" * (-len(obj) % 4)


def test_found_a_blf_object_of_size_0(tmp_path):
    """python-can's BLF reader loops forever on an object of size 0 inside a container
    (a hang that fills memory): the file is read up to that container, the rest counted."""
    import struct

    from agent.car.io.blfcheck import CONTAINER, OBJ_HEADER
    from agent.car.io.canlog import R_UNREADABLE, read_can_log

    inner = b"LOBJ" + struct.pack("<HHLL", 32, 1, 0, 1) + bytes(32)
    body = CONTAINER.pack(0, len(inner)) + inner
    p = tmp_path / "r.blf"
    p.write_bytes(_blf_with(OBJ_HEADER.pack(b"LOBJ", 16, 1, 16 + len(body), 10) + body))
    s = SkipCounter()
    frames = sum(len(b) for b in read_can_log(p, s))
    assert frames == 19  # the seed's frames, all of them
    assert s.counts[R_UNREADABLE] == 1 and "size 0" in s.examples[R_UNREADABLE][0]


def test_a_blf_container_that_inflates_without_end(tmp_path):
    """A few KB of deflate claiming 40 MB (python-can inflates a container whole)."""
    import zlib

    from agent.car.io.blfcheck import CONTAINER, MAX_CONTAINER_BYTES, OBJ_HEADER
    from agent.car.io.canlog import R_UNREADABLE, read_can_log

    z = zlib.compress(bytes(MAX_CONTAINER_BYTES + (1 << 20)), 9)
    body = CONTAINER.pack(2, MAX_CONTAINER_BYTES + (1 << 20)) + z
    p = tmp_path / "r.blf"
    p.write_bytes(_blf_with(OBJ_HEADER.pack(b"LOBJ", 16, 1, 16 + len(body), 10) + body))
    s = SkipCounter()
    assert sum(len(b) for b in read_can_log(p, s)) == 19
    assert "inflates beyond" in s.examples[R_UNREADABLE][0]
