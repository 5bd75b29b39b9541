"""The calibration file: measured Type I / II per kind -> the fusion's measurement model."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agent.cli.main import main
from agent.model.calibration import (
    calibration_from_counts,
    counts_from_evaluate_json,
    load_calibration,
    write_calibration,
)
from agent.model.errors import InputError

REPO = Path(__file__).resolve().parents[1]
COUNTS = {
    "perpendicular": {
        "occupied_observed": 63,
        "occupied_judged_free": 2,
        "free_observed": 31,
        "free_judged_occupied": 0,
    },
    "parallel": {
        "occupied_observed": 24,
        "occupied_judged_free": 6,
        "free_observed": 16,
        "free_judged_occupied": 1,
    },
}


def test_the_model_comes_from_the_counts_smoothed():
    cal = calibration_from_counts(COUNTS, ["a", "b"], turnover_per_h={"parallel": 2.0, "": 0.5})
    perp = cal.model_for_kind("perpendicular")
    # Jeffreys: (errors + 1/2) / (observed + 1).
    assert perp.measurement.type1 == pytest.approx(2.5 / 64)
    assert perp.measurement.type2 == pytest.approx(0.5 / 32)  # 0 of 31 is not "never"
    assert perp.markov.prior == pytest.approx(64 / 96)  # (63 + 1) / (94 + 2)
    assert perp.markov.turnover_per_h == pytest.approx(0.5)
    par = cal.model_for_kind("parallel")
    assert par.measurement.type1 == pytest.approx(6.5 / 25)
    assert par.markov.turnover_per_h == pytest.approx(2.0)
    # A kind the calibration never saw gets the pooled rates.
    pooled = cal.model_for_kind("angled")
    assert pooled.measurement.type1 == pytest.approx(8.5 / 88)
    assert pooled.measurement.type2 == pytest.approx(1.5 / 48)
    assert cal.kinds["perpendicular"].type1 == pytest.approx(2 / 63)  # as evaluate prints


@pytest.mark.parametrize("name", ["calibration.json", "calibration.toml"])
def test_file_round_trip(tmp_path, name):
    cal = calibration_from_counts(COUNTS, ["trip-1"], prior_occupancy={"parallel": 0.8})
    path = tmp_path / name
    write_calibration(path, cal)
    back = load_calibration(path)
    assert back.models() == cal.models()
    assert back.sources == ["trip-1"]
    assert back.model_for_kind("parallel").markov.prior == pytest.approx(0.8)
    if name.endswith(".json"):
        doc = json.loads(path.read_text())
        assert doc["schema"] == "parkagent.calibration/1"
        assert doc["kinds"]["perpendicular"]["type1"] == pytest.approx(2 / 63, abs=1e-6)
    else:
        assert '[kinds."perpendicular"]' in path.read_text()


def test_hand_written_rates(tmp_path):
    path = tmp_path / "cal.toml"
    path.write_text(
        'schema = "parkagent.calibration/1"\n'
        "[kinds.parallel]\ntype1 = 0.2\ntype2 = 0.1\nturnover_per_h = 1.5\n"
        "prior_occupancy = 0.6\n"
    )
    m = load_calibration(path).model_for_kind("parallel")
    assert (m.measurement.type1, m.measurement.type2) == (0.2, 0.1)
    assert m.markov.prior == 0.6 and m.markov.turnover_per_h == pytest.approx(1.5)


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"schema": "other/1"}, "unknown schema"),
        ({"kinds": {"parallel": {"type1": 0.2}}}, "type2"),
        (
            {"kinds": {"parallel": {"occupied_observed": 3, "occupied_judged_free": 4}}},
            "more errors",
        ),
        ({"kinds": {"parallel": {"occupied_observed": -1}}}, "non-negative integer"),
        ({"kinds": {"parallel": {"occupied_observed": 5}}}, "no observed"),
        ({"kinds": {"parallel": {"type1": 0.7, "type2": 0.1}}}, r"rate in \(0, 0.5\)"),
    ],
)
def test_bad_calibration_files(tmp_path, doc, match):
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=match):
        load_calibration(path)


def test_missing_and_unparsable(tmp_path):
    with pytest.raises(InputError, match="no such calibration file"):
        load_calibration(tmp_path / "x.json")
    (tmp_path / "y.json").write_text("{not json")
    with pytest.raises(InputError, match="not JSON"):
        load_calibration(tmp_path / "y.json")


def test_counts_from_evaluate_json_sums_trips():
    doc = {
        "t1": {"by_kind": {"parallel": COUNTS["parallel"]}},
        "t2": {"by_kind": {"parallel": COUNTS["parallel"], "unknown": COUNTS["parallel"]}},
    }
    counts, names = counts_from_evaluate_json(doc, "ev.json")
    assert names == ["t1", "t2"]
    assert counts["parallel"]["occupied_observed"] == 48
    cal = calibration_from_counts(counts)
    assert set(cal.kinds) == {"parallel"}  # stalls not in the map say nothing of a kind
    with pytest.raises(InputError, match="by_kind"):
        counts_from_evaluate_json({"t1": {}}, "ev.json")


def test_calibrate_command_on_a_shipped_trip_and_from_evaluate_json(tmp_path, capsys):
    out = tmp_path / "cal.json"
    assert (
        main(
            [
                "calibrate",
                str(REPO / "replay_logs" / "pilot"),
                "--out",
                str(out),
                "--kind-turnover",
                "perpendicular=0.8",
            ]
        )
        == 0
    )
    cal = load_calibration(out)
    k = cal.kinds["perpendicular"]
    assert k.occupied_observed >= 10 and k.free_observed >= 2  # the pilot: 13 cars, 17 stalls
    assert cal.model_for_kind("perpendicular").markov.turnover_per_h == pytest.approx(0.8)
    assert "perpendicular" in capsys.readouterr().out
    # The same counts through `evaluate --json` output.
    ev = tmp_path / "ev.json"
    ev.write_text(
        json.dumps(
            {
                "pilot": {
                    "by_kind": {
                        "perpendicular": {
                            key: getattr(k, key)
                            for key in (
                                "occupied_observed",
                                "occupied_judged_free",
                                "free_observed",
                                "free_judged_occupied",
                            )
                        }
                    }
                }
            }
        )
    )
    out2 = tmp_path / "cal2.toml"
    assert (
        main(
            [
                "calibrate",
                "--evaluation",
                str(ev),
                "--out",
                str(out2),
                "--kind-turnover",
                "perpendicular=0.8",
            ]
        )
        == 0
    )
    assert load_calibration(out2).models() == cal.models()


def test_calibrate_usage_errors(tmp_path, capsys):
    assert main(["calibrate", "--out", str(tmp_path / "c.json")]) == 2
    assert (
        main(
            [
                "calibrate",
                "--evaluation",
                str(tmp_path / "none.json"),
                "--out",
                str(tmp_path / "c.json"),
            ]
        )
        == 2
    )
    assert (
        main(
            ["calibrate", "--evaluation", "x", "--prior", "bad", "--out", str(tmp_path / "c.json")]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "no such file" in err and "KIND=NUMBER" in err
