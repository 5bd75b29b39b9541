"""agent.study: the step-one criterion on cases with a known answer, the regression, the
one-step judgement, and a quick study on one tiny simulated trip."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy import stats

from agent.detect.occupancy import Cluster, SegmentResult, StallJudgement
from agent.detect.params import DetectParams
from agent.study import stepone
from agent.study.scoring import ols, one_step_judgement

CARS_S = np.array([3.0, 8.2, 13.4, 21.2, 26.4])  # five cars, free stalls between some


def _row(z: np.ndarray, stalls: int = 11) -> stepone.RowData:
    return stepone.RowData(
        trip="synthetic",
        segment=0,
        side=-1,
        kind="perpendicular",
        pitch_m=2.6,
        bandwidth_m=2.0,
        z=z,
        car_s=CARS_S,
        car_poly=np.zeros((CARS_S.size, 4, 2)),
        expected_per_car=30.0,
        stalls=stalls,
    )


def test_score_clusters_pairs_one_to_one_within_tolerance():
    s = stepone.score_clusters(np.array([0.0, 2.6, 5.2, 7.8]), np.array([0.1, 2.5, 6.5]), 1.0)
    assert (s.cars, s.clusters, s.matched) == (4, 3, 2)
    assert s.count_error == -1 and not s.correct
    assert s.along_err_m == pytest.approx([0.1, 0.1])
    exact = stepone.score_clusters(CARS_S, CARS_S + 0.2, 1.3)
    assert exact.correct and exact.matched == 5


def test_every_model_finds_well_separated_round_blobs():
    rng = np.random.default_rng(0)
    z = np.concatenate(
        [np.column_stack([rng.normal(c, 0.3, 120), rng.normal(-3.5, 0.3, 120)]) for c in CARS_S]
    )
    row = _row(z)
    stepone.run_methods(row, DetectParams())
    for m in stepone.METHODS:
        assert row.scores[m].clusters == 5, m
        assert row.scores[m].correct, m
        assert max(row.scores[m].along_err_m) < 0.15, m
    assert row.selection["gmm"]["k"] == 5 and row.selection["gmm"]["k_max"] == 13


def test_faces_are_lines_mean_shift_counts_them_mixtures_split_them():
    """Radar returns spread along a car's face (1.8 m), not around a centre: the flat
    kernel gets the count, AIC and BIC keep adding components (the paper's finding)."""
    rng = np.random.default_rng(1)
    z = np.concatenate(
        [
            np.column_stack([rng.uniform(c - 0.9, c + 0.9, 150), rng.normal(-3.5, 0.1, 150)])
            for c in CARS_S
        ]
    )
    row = _row(z)
    stepone.run_methods(row, DetectParams())
    assert row.scores["msc"].correct
    assert row.scores["gmm"].clusters > 5
    summary = stepone.summarize([row], [dict.fromkeys(stepone.METHODS, 0.0)])
    assert summary["msc"].correct_rate == 1.0
    assert stepone.best_paper_method(summary) == "msc"


def test_ols_matches_scipy_linregress():
    rng = np.random.default_rng(2)
    x = rng.uniform(5, 20, 30)
    y = 0.1 + 0.015 * x + rng.normal(0, 0.05, 30)
    fit = ols(y, {"speed_mph": x})
    ref = stats.linregress(x, y)
    assert fit.coef_of("speed_mph") == pytest.approx(ref.slope)
    assert fit.p_of("speed_mph") == pytest.approx(ref.pvalue)
    assert fit.r2 == pytest.approx(ref.rvalue**2)
    noise = ols(rng.normal(0, 1, 30), {"speed_mph": x})
    assert noise.p_of("speed_mph") > 0.01
    assert ols(np.array([1.0, 2.0]), {"speed_mph": np.array([1.0, 2.0])}) is None


def test_one_step_calls_free_every_stall_without_a_cluster_centre():
    """Two cars side by side make one cluster: one step calls one of their stalls free."""
    from agent.detect.synthetic import Row, six_srr_vehicle, stall_map, synth_segment
    from agent.study.data import SegmentRecord, StudyTrip

    r = Row(
        side=-1, kind="perpendicular", x0=10.0, n=4, front_m=3.0, occupied=[True, True, False, True]
    )
    smap, _ = stall_map([r])
    seg = synth_segment([r], 0.0, 30.0, seed=3)
    trip = StudyTrip("t", None, "off-street", "test", six_srr_vehicle(), smap, None, {})
    rec = SegmentRecord("t", "off-street", "test", 0, seg, SegmentResult(), 5.0)
    # stalls at s = 10-12.6, 12.6-15.2, 15.2-17.8, 17.8-20.4 on the right (l < 0)
    res = SegmentResult(
        stalls=[StallJudgement(i, True, 0.9) for i in smap.ids],
        clusters=[
            Cluster((12.0, -3.6), 80, "right"),
            Cluster((19.0, -3.6), 40, "right"),
            Cluster((16.5, 3.6), 20, "left"),
        ],  # the last one is across the aisle
    )
    one = one_step_judgement(trip, rec, res)
    assert [s.occupied for s in one.stalls] == [True, False, False, True]


@pytest.fixture(scope="module")
def tiny_trip(tmp_path_factory):
    from agent.sim.scenes import SceneOptions
    from agent.sim.trip import simulate_to_dir

    d = tmp_path_factory.mktemp("tiny") / "pilot"
    simulate_to_dir("pilot", d, SceneOptions(seed=4, stalls=5, speed_mph=9.0))
    return d


FIGURES = (
    "fig3_step_one.png",
    "fig4a_bandwidth.png",
    "steps_one_vs_two.png",
    "fig6_segments_on_street.png",
    "fig7_segments_off_street.png",
    "fig8_speed.png",
    "trip.png",
)


def test_quick_study_of_one_tiny_trip_writes_the_report_and_every_figure(
    tiny_trip, tmp_path, capsys
):
    from agent.cli.main import main

    out = tmp_path / "report"
    assert main(["study", "--quick", "--out", str(out), str(tiny_trip)]) == 0
    md = (out / "report.md").read_text()
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        assert len(data) > 5000, name
        assert f"]({name})" in md, name
    assert "15.23 %" in md and "32.62 %" in md  # the paper's column
    # the reliability table: p_occupied's bins with their stalls, summing to what was judged
    rel = md.split("## e. Does p_occupied mean what it says?")[1].split("\n## ")[0]
    counts = [int(m) for m in re.findall(r"\| \w+-street \| [0-9.]+-[0-9.]+ \| (\d+) \|", rel)]
    assert len(counts) >= 6 and sum(counts) > 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["trips"][0]["role"] == "train" and doc["trips"][0]["segments"] >= 1
    assert "msc" in doc["step_one"]["off-street"]
    err = capsys.readouterr().err
    assert "step one" in err and "bandwidth sweep" in err  # progress on stderr


def test_study_of_a_missing_trip_is_a_usage_error(tmp_path, capsys):
    from agent.cli.main import main

    assert main(["study", "--out", str(tmp_path / "r"), str(tmp_path / "nope")]) == 2
    assert "nope" in capsys.readouterr().err
