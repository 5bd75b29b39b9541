"""`parkagent replay --jobs N`: trips replayed by worker processes write the very bytes of
one trip after another (--out FILE, out/<trip>.<format>, stdout, signed with seq shared by
the trips of one vehicle), bad input fails the same way, and Ctrl-C or SIGTERM leaves no
half-written output and no worker behind."""

from __future__ import annotations

import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import DATA, REPO

from agent.car.message import renumber, segment_id
from agent.car.replay_pool import PoolStatus, TripPool
from agent.car.trip import find_trip
from agent.cli.main import main
from agent.cli.progress import pool_progress
from agent.cli.replay import jobs_arg
from agent.model.auth import add_key, load_keys, verify
from agent.model.errors import InputError
from agent.model.messages import read_messages
from agent.model.vehicle import load_vehicle

SHIPPED = REPO / "replay_logs"
SECOND = DATA / "second-opinion"
# pilot and lot: vehicle sim-probe-01 (lot: 3 messages, the largest log, so a worker starts
# it first and it is done before pilot's turn comes); street-fast: probe-04
TRIPS = [SHIPPED / "pilot", SECOND / "street-fast", SHIPPED / "lot"]
MESSAGES = 5


def _replay(*argv: str) -> int:
    return main(["replay", *map(str, TRIPS), *map(str, argv)])


def _leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name.startswith("."))


@pytest.mark.parametrize("fmt", ["jsonl", "msgpack"])
def test_one_output_file_is_the_same_with_two_workers(tmp_path, capsys, fmt):
    one, two = tmp_path / f"one.{fmt}", tmp_path / f"two.{fmt}"
    assert _replay("--out", one, "--format", fmt, "-q") == 0
    assert _replay("--out", two, "--format", fmt, "-q", "--jobs", "2") == 0
    assert one.read_bytes() == two.read_bytes()
    msgs = read_messages(two)
    assert [m["seq"] for m in msgs] == list(range(1, MESSAGES + 1))
    assert [m["vehicle_id"] for m in msgs] == ["sim-probe-01", "probe-04"] + ["sim-probe-01"] * 3
    out = capsys.readouterr()
    # the summaries in trip order, whichever trip finished first
    heads = [x.split()[1] for x in out.out.splitlines() if x.startswith("trip ")]
    assert heads == ["pilot", "street-fast", "lot"] * 2
    assert "3 trips, 2 worker processes" in out.err
    assert out.err.count(" replayed (") == 3 and "replayed (3 of 3 trips)" in out.err
    assert _leftovers(tmp_path) == []


def test_one_file_per_trip_is_the_same_with_two_workers(tmp_path, monkeypatch, capsys):
    files = {}
    for jobs in ("1", "auto"):
        d = tmp_path / jobs
        d.mkdir()
        monkeypatch.chdir(d)
        assert _replay("-q", "--jobs", jobs) == 0
        files[jobs] = {p.name: p.read_bytes() for p in (d / "out").iterdir()}
    assert sorted(files["1"]) == ["lot.msgpack", "pilot.msgpack", "street-fast.msgpack"]
    assert files["1"] == files["auto"]


def test_stdout_is_the_same_with_two_workers(tmp_path):
    """In a process of its own: a worker must not write the parent's buffered stdout again."""

    def run(jobs: str) -> bytes:
        r = subprocess.run(
            [sys.executable, "-m", "agent", "replay", *map(str, TRIPS), "--out", "-"]
            + ["--format", "jsonl", "--jobs", jobs],
            cwd=tmp_path,
            capture_output=True,
            timeout=300,
        )
        assert r.returncode == 0, r.stderr.decode()[-2000:]
        return r.stdout

    one, two = run("1"), run("2")
    assert one == two and one.count(b"\n") == MESSAGES


def test_signed_seq_runs_on_across_the_trips_of_one_vehicle(tmp_path, capsys):
    keys = tmp_path / "keys.toml"
    for vehicle in ("sim-probe-01", "probe-04"):
        add_key(keys, vehicle)
    outs = {}
    for jobs in ("1", "2"):
        out = tmp_path / f"signed-{jobs}.msgpack"
        state = tmp_path / f"state-{jobs}"
        assert _replay("--key", keys, "--state-dir", state, "--out", out, "-j", jobs) == 0
        outs[jobs] = out.read_bytes()
    assert outs["1"] == outs["2"]
    msgs = read_messages(tmp_path / "signed-2.msgpack")
    key = load_keys(keys)
    assert all(verify(m, key[m["vehicle_id"]]) for m in msgs)
    # pilot's one message, then lot's three: one vehicle's counter, in trip order
    ours = [m for m in msgs if m["vehicle_id"] == "sim-probe-01"]
    assert [m["seq"] for m in ours] == [1, 2, 3, 4]
    assert [m["segment"]["id"] for m in ours][-1] == "sim-probe-01-000004"
    assert [m["seq"] for m in msgs if m["vehicle_id"] == "probe-04"] == [1]
    assert "seq 2..4" in capsys.readouterr().out


def _broken_trip(tmp_path: Path) -> Path:
    bad = tmp_path / "broken"
    shutil.copytree(SHIPPED / "pilot", bad)
    (bad / "radar.log").write_text("(1715695210.000000) can0 60A#zz\nnot a frame\n")
    return bad


@pytest.mark.parametrize("where", ["second", "last"])
def test_bad_input_fails_the_same_way_with_two_workers(tmp_path, capsys, where):
    bad = _broken_trip(tmp_path)
    trips = [TRIPS[0], bad, TRIPS[2]] if where == "second" else [*TRIPS, bad]
    out = tmp_path / "all.msgpack"
    out.write_bytes(b"old")
    errors = []
    for jobs in ("1", "2"):
        code = main(["replay", *map(str, trips), "--out", str(out), "-q", "--jobs", jobs])
        err = capsys.readouterr().err
        assert code == 2
        errors.append([x for x in err.splitlines() if "radar.log" in x])
    assert errors[0] == errors[1] and len(errors[0]) == 1
    assert str(bad / "radar.log") in errors[0][0] and "Traceback" not in errors[0][0]
    assert out.read_bytes() == b"old"  # the shared output untouched, no temporary left
    assert _leftovers(tmp_path) == []


def test_a_missing_trip_fails_the_same_way_with_two_workers(tmp_path, monkeypatch, capsys):
    trips = [str(TRIPS[0]), str(tmp_path / "nowhere"), str(TRIPS[2])]
    for jobs in ("1", "2"):
        d = tmp_path / jobs
        d.mkdir()
        monkeypatch.chdir(d)
        assert main(["replay", *trips, "-q", "--jobs", jobs]) == 2
        assert "nowhere: no such trip directory" in capsys.readouterr().err
        # the trip before it written, as one by one; the one after it never replayed
        assert sorted(p.name for p in (d / "out").iterdir()) == ["pilot.msgpack"]


def test_the_pool_hands_back_in_trip_order_and_returns_bad_input(tmp_path):
    trips = [find_trip(d) for d in (_broken_trip(tmp_path), TRIPS[0], TRIPS[2])]
    seen: list[PoolStatus] = []
    with TripPool([(f, load_vehicle(f.vehicle)) for f in trips], 2, seen.append, 0.01) as pool:
        runs = [pool.result(i) for i in range(3)]
    assert [r.name for r in runs] == ["broken", "pilot", "lot"]
    assert isinstance(runs[0].error, InputError) and "radar.log" in str(runs[0].error)
    assert runs[1].error is None and len(runs[2].messages) == 3
    # each trip numbered from 1 by its worker: the parent gives the run's seq
    assert [m["seq"] for m in runs[2].messages] == [1, 2, 3]
    finished = [s for s in seen if s.finished is not None]
    assert sorted(s.finished for s in finished) == ["broken", "lot", "pilot"]
    assert [s.done for s in finished] == [1, 2, 3] and all(s.total == 3 for s in seen)
    assert all(s.done < s.total for s in seen if s.finished is None)


def test_pool_progress_lines(capsys):
    show = pool_progress()
    show(PoolStatus("lot", 2, 9, ("street",), 3.0))
    show(PoolStatus(None, 2, 9, ("street", "pilot"), 12.4))
    assert capsys.readouterr().err.splitlines() == [
        "parkagent: lot replayed (2 of 9 trips)",
        "parkagent: 2 of 9 trips replayed; replaying street, pilot (12 s)",
    ]


def test_jobs_option():
    assert jobs_arg("4") == 4 and jobs_arg("auto") == 0 and jobs_arg("0") == 0
    for bad in ("-1", "two", ""):
        with pytest.raises(Exception, match="auto|at least 0"):
            jobs_arg(bad)
    r = subprocess.run(
        [sys.executable, "-m", "agent", "replay", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "--jobs N" in r.stdout and "auto" in r.stdout


def test_renumber_gives_what_build_message_would():
    msg = {"vehicle_id": "car-7", "seq": 1, "segment": {"id": segment_id("car-7", 1), "x": 2}}
    assert renumber(msg, 42) is msg
    assert msg == {"vehicle_id": "car-7", "seq": 42, "segment": {"id": "car-7-000042", "x": 2}}
    assert list(msg["segment"]) == ["id", "x"]  # the keys' order, hence the bytes, kept


def test_input_error_survives_a_process_boundary():
    e = pickle.loads(pickle.dumps(InputError("/x/radar.log", "no CAN frame", line=3)))
    assert (e.path, e.message, e.line) == ("/x/radar.log", "no CAN frame", 3)
    assert str(e) == "/x/radar.log:3: no CAN frame"


def _children(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("how", ["SIGTERM", "Ctrl-C"])
def test_a_stopped_run_leaves_no_output_and_no_worker(tmp_path, how):
    out = tmp_path / "all.msgpack"
    # enough work that the workers are still at it when the signal comes
    trips = [str(SHIPPED / "lot"), str(SHIPPED / "street")] * 6
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent", "replay", *trips, "--out", str(out), "-q", "-j", "2"],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # a process group of its own, as a shell's job
    )
    try:
        assert "worker processes" in proc.stderr.readline()
        deadline = time.monotonic() + 120
        while len(workers := _children(proc.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(workers) >= 2
        if how == "SIGTERM":
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGINT)  # what a terminal sends the whole group
        err = proc.stderr.read()
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == (143 if how == "SIGTERM" else 130), err
    assert "Traceback" not in err
    assert not out.exists() and _leftovers(tmp_path) == []
    deadline = time.monotonic() + 30
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers)
