"""`parkagent messages`: messages read back, filtered, shown as a table, converted between
msgpack and JSON Lines, and their signatures checked."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import msgpack
import pytest

from agent.cli.main import main
from agent.fusion.auth import add_key, sign

REPO = Path(__file__).resolve().parents[1]
LOT = REPO / "replay_logs" / "lot"


@pytest.fixture(scope="module")
def lot_messages(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("msgs") / "lot.msgpack"
    assert main(["replay", str(LOT), "--out", str(out), "-q"]) == 0
    return out


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["messages", *argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_jsonl_by_default_and_the_conversions_round_trip(lot_messages, tmp_path, capsys):
    code, out, err = _run(capsys, str(lot_messages))
    assert code == 0
    msgs = [json.loads(x) for x in out.splitlines()]
    assert len(msgs) >= 2 and all(m["schema"] == "parkagent.occupancy/1" for m in msgs)
    assert f"{len(msgs)} messages" in err
    jsonl = tmp_path / "m.jsonl"
    back = tmp_path / "m.msgpack"
    assert _run(capsys, str(lot_messages), "--out", str(jsonl))[0] == 0
    assert _run(capsys, str(jsonl), "--format", "msgpack", "--out", str(back))[0] == 0
    assert back.read_bytes() == lot_messages.read_bytes()  # msgpack -> JSON Lines -> msgpack
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(back.read_bytes())
    unpacked = list(unpacker)
    assert unpacked == msgs


def test_the_table_and_the_filters(lot_messages, capsys):
    code, out, _ = _run(capsys, str(lot_messages), "--format", "table")
    lines = out.splitlines()
    assert code == 0 and lines[0].split()[:3] == ["vehicle", "seq", "start"]
    n = len(lines) - 1
    assert n >= 2 and all(ln.split()[0] == "sim-probe-01" for ln in lines[1:])
    # a stall: only the messages that report it, with its judgement as a column
    code, out, _ = _run(capsys, str(lot_messages), "--format", "table", "--stall", "A-007")
    rows = out.splitlines()[1:]
    assert "A-007" in out.splitlines()[0] and 1 <= len(rows) < n
    assert all(("occupied 0." in r or "free 0." in r) for r in rows)
    # a vehicle that is not there: nothing
    code, out, err = _run(capsys, str(lot_messages), "--vehicle", "nobody")
    assert code == 0 and out == "" and "0 messages" in err
    # a time span: the first segment's start, as ISO 8601 and as epoch seconds
    first = json.loads(_run(capsys, str(lot_messages))[1].splitlines()[0])
    t0 = first["segment"]["t_start"]
    iso = datetime.fromtimestamp(t0 - 1, UTC)
    code, out, _ = _run(capsys, str(lot_messages), "--until", iso.isoformat())
    assert code == 0 and out == ""  # every segment starts later
    code, out, _ = _run(capsys, str(lot_messages), "--until", str(t0 + 0.5))
    assert [json.loads(x)["seq"] for x in out.splitlines()] == [first["seq"]]
    code, out, _ = _run(capsys, str(lot_messages), "--since", str(first["segment"]["t_end"] + 1))
    assert first["seq"] not in [json.loads(x)["seq"] for x in out.splitlines()]
    assert main(["messages", str(lot_messages), "--since", "yesterday"]) == 2


def test_signatures_verified(lot_messages, tmp_path, capsys):
    msgs = [json.loads(x) for x in _run(capsys, str(lot_messages))[1].splitlines()]
    key = add_key(tmp_path / "keys.toml", "sim-probe-01")
    signed = [sign(m, key) for m in msgs]
    good = tmp_path / "good.jsonl"
    good.write_text("".join(json.dumps(m) + "\n" for m in signed))
    code, out, err = _run(capsys, str(good), "--keys", str(tmp_path / "keys.toml"), "--format",
                          "table")  # fmt: skip
    assert code == 0 and f"signatures: {len(msgs)} ok" in err
    assert all(ln.endswith("  ok") for ln in out.splitlines()[1:])
    forged = [dict(m) for m in signed]
    forged[0]["stalls"] = []  # changed after signing
    bad = tmp_path / "bad.jsonl"
    bad.write_text("".join(json.dumps(m) + "\n" for m in forged))
    code, out, err = _run(capsys, str(bad), str(lot_messages), "--keys",
                          str(tmp_path / "keys.toml"), "--format", "table")  # fmt: skip
    assert code == 1
    assert f"{len(msgs) - 1} ok, 1 FORGED, {len(msgs)} unsigned" in err
    assert out.splitlines()[1].endswith("FORGED")


def test_a_spool_directory_is_read(tmp_path, capsys):
    from agent.sinks.spool import SpoolSink

    spool = tmp_path / "spool"
    sink = SpoolSink(spool, fsync=False)
    base = {"schema": "parkagent.occupancy/1", "vehicle_id": "v", "stalls": [], "gaps": []}
    for seq in (1, 2, 3):
        sink.write({**base, "seq": seq, "segment": {"t_start": 1e9 + seq, "t_end": 1e9 + seq}})
    sink.close()
    code, out, _ = _run(capsys, str(spool))
    assert code == 0 and [json.loads(x)["seq"] for x in out.splitlines()] == [1, 2, 3]


def test_files_that_hold_no_messages_are_errors(tmp_path, capsys):
    empty = tmp_path / "empty.msgpack"
    empty.write_bytes(b"")
    assert main(["messages", str(empty)]) == 2
    assert f"{empty}: empty" in capsys.readouterr().err
    assert main(["messages", str(LOT / "map.geojson")]) == 2
    assert "GeoJSON FeatureCollection" in capsys.readouterr().err
