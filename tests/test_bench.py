"""agent.lab.bench: `parkagent bench --quick` runs every section, the baseline pipeline agrees
with the agent where both should be right, and the bench's helpers do what they say.
No timing is asserted: the bench measures, the tests check that it measures the right thing."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from agent.car.replay import replay_trip
from agent.car.trip import find_trip
from agent.cli.main import main
from agent.lab.bench import clustering, latency, memory
from agent.lab.bench.baseline import (
    FrameDecoder,
    SklearnMeanShift,
    baseline_params,
    replay_baseline,
    stall_states,
)
from agent.lab.bench.proc import ChildSettings
from agent.lab.sim.scenes import SceneOptions
from agent.lab.sim.trip import simulate_to_dir


@pytest.fixture(scope="module")
def small_trip(tmp_path_factory):
    """The pilot row cut to six stalls, half of them occupied: ~1,500 points, one segment."""
    out = tmp_path_factory.mktemp("trip") / "pilot6"
    simulate_to_dir("pilot", out, SceneOptions(seed=2, stalls=6, occupancy=0.5))
    return out


def test_quick_bench_prints_every_section(tmp_path, capsys):
    code = main(["bench", "--quick", "--work", str(tmp_path / "work")])
    out = capsys.readouterr().out
    summary = out[out.index("Summary (") :].splitlines()[1:]
    verdicts = [ln.split()[0] for ln in summary if ln.strip()]
    # n/a: a target this machine cannot judge (--jobs 2 where one CPU may be used)
    assert verdicts and set(verdicts) <= {"PASS", "FAIL", "n/a"}, summary
    # the exit status says what the verdicts say: 0 all passed, 1 one failed (2 would be a
    # measurement that could not be made)
    assert code == (1 if "FAIL" in verdicts else 0), out
    heads = (
        "(a) Clustering",
        "(b) Replay speed",
        "(c) Peak memory",
        "(d) Live latency",
        "(e) The",
        "(f) Other radars",
        "(g) Where a replay",
        "(h) Many trips",
    )
    for head in heads:
        assert head in out
    # every target gets its verdict, in its section and again in the summary
    for target in (
        "replay >= 100x real time, pilot",
        "peak memory of",
        "latency p95 <= 200 ms",
        "/free within 300 m of a 20,000-stall map",
        "64 slots a cycle replay within 1.5x",
        "issue 14: close -> message p95 <= 200 ms worker CPU, dense trip",
    ):
        lines = [ln for ln in out.splitlines() if target in ln]
        assert len(lines) == 2, target
        assert all(ln.split()[0] in ("PASS", "FAIL") for ln in lines), lines
    # scikit-learn at the smallest size: the same clustering as ours where it finished
    # within the quick run's 1 s cap; on a loaded machine it may not, and the row then
    # says so and gives the estimate instead
    row = next(ln for ln in out.splitlines() if ln.strip().startswith("200 "))
    if "> 1 s" in row:
        assert "(~" in row and row.rstrip().endswith("-"), row
    else:
        assert "ARI 1.000" in row, row
    # the resampled segment's row is labelled with its real size (10,000 points in --quick)
    assert any(ln.strip().startswith("10k, pilot") for ln in out.splitlines()), out
    assert not any(ln.strip().startswith("50k") for ln in out.splitlines())
    # (e): the same trip in every radar format, the same detections and stall states
    labels = ("Continental object list", "Toyota TRACK_A/B", "Delphi ESR", "Mando corner")
    rows = [ln for ln in out.splitlines() if ln.strip().startswith(labels)]
    assert len(rows) == 4, out
    assert all(ln.split()[-1] == "17/17" for ln in rows), rows
    # columns: format, frames, detections, replay, ratio, stalls (two spaces or more apart)
    counts = [re.split(r"\s{2,}", ln.strip())[1:3] for ln in rows]
    assert len({c[1] for c in counts}) == 1  # the same detections in every format
    assert int(counts[2][0].replace(",", "")) > 5 * int(counts[0][0].replace(",", ""))
    # the baseline's stall states on the pilot trip: compared, and the same as ours
    pilot = next(ln for ln in out.splitlines() if ln.strip().startswith("pilot (shipped)"))
    assert (
        pilot.split()[-1] == "-"
        or pilot.split()[-1].split("/")[0] == pilot.split()[-1].split("/")[1]
    )


def test_baseline_gives_the_same_stalls_as_ours(small_trip):
    trip = find_trip(small_trip)
    truth = {
        s["id"]: s["occupied"]
        for s in json.loads((small_trip / "truth.json").read_text())["stalls"]
    }
    ours = stall_states(replay_trip(trip).messages)
    base = replay_baseline(trip)
    assert base.meanshift_calls >= 1  # scikit-learn did the clustering
    assert not base.capped and base.covered_s > 20.0
    theirs = stall_states(base.messages)
    assert set(truth) == set(ours) == set(theirs)
    assert ours == truth  # a small clean trip: both should be right ...
    assert theirs == ours  # ... and agree
    assert True in truth.values() and False in truth.values()


def test_baseline_cap_stops_early(small_trip):
    res = replay_baseline(find_trip(small_trip), max_trip_s=5.0)
    assert res.capped
    assert 4.0 < res.covered_s < 8.0  # the 5 s read, plus the GPS lead
    assert res.trip_s > 25.0  # the whole trip's span, for the label


def test_frame_decoder_matches_the_agents_decoder(small_trip):
    """Per-frame cantools decoding gives the agent's vectorised decoder's detections."""
    from agent.car.can_frames import FrameBatch
    from agent.car.io.canlog import read_can_log
    from agent.car.radar.decoder import RadarDecoder
    from agent.car.radar.profile import load_profile
    from agent.model.errors import SkipCounter
    from agent.model.vehicle import load_vehicle

    trip = find_trip(small_trip)
    veh = load_vehicle(trip.vehicle)
    prof = load_profile(veh.radar, [s.id for s in veh.sensors])
    frames = FrameBatch.concat(list(read_can_log(trip.radar, SkipCounter(), fast=True)))
    ours = RadarDecoder(prof)
    a = [ours.push(frames), ours.flush()]
    fd = FrameDecoder(prof)
    b = [fd.push(frames), fd.flush()]
    from agent.car.radar.detections import Detections

    a, b = Detections.concat(a), Detections.concat(b)
    assert len(a) == len(b) > 500
    # the same detections; the cycles still open at the end may come out in another order
    a = a.take(np.lexsort((a.obj_id, a.sensor, a.t)))
    b = b.take(np.lexsort((b.obj_id, b.sensor, b.t)))
    for name in ("t", "sensor", "obj_id", "dist_long_m", "dist_lat_m", "dyn_prop"):
        assert np.allclose(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert np.allclose(a.prob_exist, b.prob_exist, equal_nan=True)


def test_the_baseline_clusters_with_scikit_learn_injected():
    import agent.car.detect.clustering as cl
    from agent.car.detect.occupancy import detect_segment
    from agent.car.detect.synthetic import Row, six_srr_vehicle, stall_map, synth_segment

    before = cl.mean_shift
    fn = SklearnMeanShift()
    X = clustering.lot_row_points(150, seed=3)
    labels, centres = fn(X, 2.0)
    assert labels.shape == (150,) and centres.shape[1] == 2 and fn.calls == 1
    rows = [Row(1, "perpendicular", 5.0, 6, 2.5, [True, False, True, True, False, True])]
    seg = synth_segment(rows, 0.0, 30.0, seed=2)
    m, _ = stall_map(rows)
    ours = detect_segment(seg, six_srr_vehicle(), m)
    theirs = detect_segment(seg, six_srr_vehicle(), m, baseline_params(), mean_shift=fn)
    assert fn.calls >= 2  # the row's side was clustered through scikit-learn
    assert cl.mean_shift is before  # and nothing was swapped in the detector's modules
    assert [s.occupied for s in theirs.stalls] == [s.occupied for s in ours.stalls]


def test_baseline_params_use_the_plain_svm():
    p = baseline_params().margins
    assert p.svm_nu == 0.0  # C-SVC, SVC(kernel="linear")
    assert p.svm_max_points >= 1 << 20  # on every point of the two clusters
    assert not p.svm_fast_fit  # the estimator's own fit


def test_lot_row_points_shape():
    a = clustering.lot_row_points(2_000, seed=1)
    assert a.shape == (2_000, 2)
    assert np.array_equal(a, clustering.lot_row_points(2_000, seed=1))  # deterministic
    assert np.allclose(a.mean(axis=0), 0.0, atol=1e-9)  # centred
    # the row grows with n (the density of one row stays that of a pass)
    span = np.ptp(clustering.lot_row_points(20_000, seed=1), axis=0).max()
    assert span > 5 * np.ptp(a, axis=0).max()


def test_densified_segment(small_trip):
    res = replay_trip(find_trip(small_trip), keep_results=True)
    seg = res.pipeline.results[0][0]
    big = latency.densified(seg, 5_000)
    assert len(big.points) == 5_000
    assert np.all(np.diff(big.points.t) >= 0)  # still in time order
    assert set(np.round(big.points.t, 6)) <= set(np.round(seg.points.t, 6))
    assert latency.densified(seg, 10) is seg  # never fewer points


def test_latency_summary():
    s = [{"points": n, "latency_s": x, "cpu_s": x / 2} for n, x in ((10, 0.1), (20, 0.3))]
    s.append({"points": 60_000, "latency_s": 9.0, "cpu_s": 9.0})  # beyond 50k: left out
    sm = latency.summarize(s)
    assert sm["n"] == 2 and sm["max_s"] == 0.3 and sm["points_max"] == 20
    assert not sm["pass"] and latency.summarize(s, key="cpu_s")["pass"]


def test_memory_judge_and_peak():
    assert memory.judge({"peak_rss_kb": 1000}, {"peak_rss_kb": 1099})["pass"]
    assert not memory.judge({"peak_rss_kb": 1000}, {"peak_rss_kb": 1101})["pass"]
    assert memory.peak_rss_kb() >= (memory.rss_kb() or 0) > 0


def test_child_env_unsets_openblas_vars_only_for_children(monkeypatch):
    monkeypatch.setenv("OPENBLAS_CORETYPE", "Prescott")
    env = ChildSettings(cpu=None, unset=("OPENBLAS_CORETYPE",)).env()
    assert "OPENBLAS_CORETYPE" not in env
    assert os.environ["OPENBLAS_CORETYPE"] == "Prescott"  # ours untouched
    assert env["OMP_NUM_THREADS"] == env["OPENBLAS_NUM_THREADS"] == "1"
    kept = ChildSettings(cpu=None).env()
    assert kept["OPENBLAS_CORETYPE"] == "Prescott"


def test_stage_table_times_every_stage_beside_the_baseline(tmp_path, capsys):
    from agent.car.detect.stages import STAGES

    code = main(["bench", "--quick", "--only", "stages", "--work", str(tmp_path / "work")])
    out = capsys.readouterr().out
    assert code in (0, 1), out
    assert "(g) Where a replay's time goes" in out
    lines = out.splitlines()
    heads = [i for i, ln in enumerate(lines) if ln.strip().startswith(("lot (", "dense ("))]
    assert len(heads) == 2, out
    names = ["setup", "read", "decode", "nmea", "map", "project", "segment"]
    names += [s.__name__ for s in STAGES] + ["message", "other", "total"]
    for h in heads:
        table = {ln.split()[0]: ln.split()[1:] for ln in lines[h + 2 : h + 3 + len(names)]}
        assert set(names) <= set(table), (names, table)
    # within one run: scikit-learn's mean-shift is far slower per point than ours (the
    # baseline's cluster row), and its per-frame decoding slower than our vectorised one
    lot = {ln.split()[0]: ln.split()[1:] for ln in lines[heads[0] + 2 : heads[0] + 3 + len(names)]}
    assert float(lot["cluster"][-1].rstrip("x")) > 10.0, lot["cluster"]
    assert float(lot["decode"][-1].rstrip("x")) > 1.0, lot["decode"]
    # the NMEA row: the fast path beside the general per-line path, on the same lines
    row = [ln.strip() for ln in lines if ln.strip().startswith("NMEA lines/s")]
    assert len(row) == 1 and "ours " in row[0] and "path (baseline) " in row[0], row
    assert "DIFFERENT FIXES" not in row[0]
    for target in ("replay >= 300x real time, dense", "decoding >= 300,000", "NMEA parsing"):
        got = [ln for ln in lines if target in ln]
        assert len(got) == 2 and all(g.split()[0] in ("PASS", "FAIL") for g in got), target
    # the dense trip says what it holds: all its mapped stalls passed, the map padded to
    # 20,000, tens of objects a sensor cycle (--quick: its one aisle)
    dense = next(ln for ln in lines if ln.strip().startswith("the dense trip:"))
    m = re.search(r"([\d,]+) stalls passed of ([\d,]+) in the map.* mean ([\d.]+)", dense)
    assert m and int(m[1].replace(",", "")) >= 40 and m[2] == "20,000", dense
    assert float(m[3]) >= 20, dense


def test_timed_replay_gives_the_same_messages_and_times_every_stage(small_trip):
    from agent.car.detect.stages import STAGES
    from agent.lab.bench.stage_times import FRONT, StageClock, instrumented

    plain = replay_trip(find_trip(small_trip)).messages
    ticks = iter(range(10**9))
    sc = StageClock(clock=lambda: float(next(ticks)))  # a clock injected: one tick a call
    with instrumented(sc):
        timed = replay_trip(find_trip(small_trip)).messages
    assert timed == plain
    assert sc.segments == len(plain) and sc.points > 0
    for name in [*FRONT, *(s.__name__ for s in STAGES), "message"]:
        assert sc.s.get(name, 0) > 0, name
    # outside the block the pipeline is the plain one again
    from agent.car import pipeline
    from agent.car.detect import occupancy

    assert pipeline.Segmenter.__name__ == "Segmenter"
    assert occupancy.detect_segment.__name__ == "detect_segment"
