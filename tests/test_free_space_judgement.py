"""Free stalls with something behind them: judged free. End to end through `parkagent
evaluate --pooled`, on trips from an independent simulator (tests/data/second-opinion:
its own world, radars and receivers) and on our own simulator's lots with the rows behind
parked."""

from __future__ import annotations

import json
from pathlib import Path

from agent.cli.main import main

DATA = Path(__file__).resolve().parent / "data" / "second-opinion"
TRIPS = sorted(str(p) for p in DATA.iterdir() if p.is_dir())


def pooled(capsys, trips: list[str]) -> dict:
    capsys.readouterr()
    assert main(["evaluate", "--pooled", "--json", *trips]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_second_opinion_trips_meet_the_targets(capsys):
    assert len(TRIPS) == 6
    out = pooled(capsys, TRIPS)
    off, on = out["off-street"], out["on-street"]
    assert off["occupied"] > 150 and off["free"] > 60 and on["free"] > 30
    assert off["type1"] <= 0.05 and off["type2"] <= 0.05
    assert on["type1"] <= 0.10 and on["type2"] <= 0.05
    assert off["coverage"] >= 0.98 and on["coverage"] >= 0.98
    # p_occupied means what it says: of the stalls judged with p >= 0.9 or <= 0.1, at
    # least 95 % are right
    sure = [r for r in out["reliability"] if r["p_lo"] >= 0.9 or r["p_hi"] <= 0.1]
    n = sum(r["stalls"] for r in sure)
    right = sum(r["stalls"] * r["right"] for r in sure if r["stalls"])
    assert n > 200 and right / n >= 0.95


def test_our_lots_with_the_rows_behind_parked(tmp_path, capsys):
    trips = []
    for seed in (21, 22):
        trip = tmp_path / f"lot-{seed}"
        assert main(["simulate", "lot", "--back-rows", "--seed", str(seed), "--out", str(trip),
                     "--quiet"]) == 0  # fmt: skip
        trips.append(str(trip))
    off = pooled(capsys, trips)["off-street"]
    assert off["free"] >= 20 and off["occupied"] >= 40
    assert off["type1"] <= 0.05 and off["type2"] <= 0.05
