"""Recorded trips into the fused map: `parkagent replay --key` signs as the live agent does,
with the vehicle's seq kept in a state file across runs, and `parkagent fuse --once` takes
every run and predicts the map to the newest observation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agent.cli.main import main
from agent.fusion.auth import add_key, load_keys, verify
from agent.messages import read_messages

REPO = Path(__file__).resolve().parents[1]
PILOT = REPO / "replay_logs" / "pilot"
VEHICLE_ID = "sim-probe-01"  # replay_logs/pilot/vehicle.toml
CALIBRATION = """\
schema = "parkagent.calibration/1"
[kinds.perpendicular]
occupied_observed = 120
occupied_judged_free = 5
free_observed = 60
free_judged_occupied = 3
turnover_per_h = 0.5
"""


@pytest.fixture
def keyed(tmp_path):
    add_key(tmp_path / "keys.toml", VEHICLE_ID)
    (tmp_path / "cal.toml").write_text(CALIBRATION)
    return tmp_path


def _replay(tmp: Path, out: Path) -> int:
    argv = ["replay", str(PILOT), "--key", str(tmp / "keys.toml"), "--state-dir"]
    return main([*argv, str(tmp / "state"), "--out", str(out), "-q"])


def test_two_signed_replays_of_one_car_are_both_accepted(keyed, capsys):
    spool = keyed / "spool"
    assert _replay(keyed, spool / "run1.msgpack") == 0
    assert _replay(keyed, spool / "run2.msgpack") == 0
    first = read_messages(spool / "run1.msgpack")
    second = read_messages(spool / "run2.msgpack")
    key = load_keys(keyed / "keys.toml")[VEHICLE_ID]
    assert first and second and all(verify(m, key) for m in first + second)
    seqs = [m["seq"] for m in first + second]
    # the seq state carries over: the second run counts on from the first, never repeats
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs) and seqs[0] == 1
    assert second[0]["segment"]["id"] == f"{VEHICLE_ID}-{second[0]['seq']:06d}"
    capsys.readouterr()
    fuse = ["fuse", "--once", "--keys", str(keyed / "keys.toml"), "--spool", str(spool)]
    fuse += ["--calibration", str(keyed / "cal.toml"), "--map", str(PILOT / "map.geojson")]
    code = main([*fuse, "--db", str(keyed / "db.sqlite"), "--geojson", str(keyed / "map.json")])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    n = len(seqs)
    assert f"read {n} spool records: {n} accepted, 0 malformed, 0 forged, 0 replayed" in (
        captured.out
    )
    # predicted to the newest observation (--once's default): the trip's judgements show,
    # not a map decayed to the prior over the time since the trip was simulated
    doc = json.loads((keyed / "map.json").read_text())
    newest = max(m["segment"]["t_end"] for m in first + second)
    assert abs(doc["t"] - newest) < 1.0
    seen = [f["properties"] for f in doc["features"] if f["properties"]["observations"]]
    assert seen and all(abs(p["p_occupied"] - p["prior"]) > 0.05 for p in seen)
    assert "(latest)" in captured.out and "decayed" not in captured.err


def test_fuse_once_says_when_the_map_has_decayed_to_the_prior(keyed, capsys):
    spool = keyed / "spool"
    assert _replay(keyed, spool / "run1.msgpack") == 0
    capsys.readouterr()
    fuse = ["fuse", "--once", "--keys", str(keyed / "keys.toml"), "--spool", str(spool)]
    fuse += ["--calibration", str(keyed / "cal.toml"), "--db", str(keyed / "db.sqlite")]
    assert main([*fuse, "--map-time", "now"]) == 0
    err = capsys.readouterr().err
    assert "have decayed to their prior" in err and "--map-time latest" in err, err


def test_a_key_without_the_vehicle_is_refused_before_anything_is_written(tmp_path, capsys):
    add_key(tmp_path / "keys.toml", "another-car")
    out = tmp_path / "out.msgpack"
    out.write_bytes(b"old")
    assert _replay(tmp_path, out) == 2
    err = capsys.readouterr().err
    assert "keys.toml" in err and VEHICLE_ID in err and "Traceback" not in err
    assert out.read_bytes() == b"old"  # the old output untouched


def test_state_dir_without_key_is_a_usage_error(tmp_path, capsys):
    argv = ["replay", str(PILOT), "--state-dir", str(tmp_path), "--out", "-"]
    assert main(argv) == 2
    assert "--key" in capsys.readouterr().err
