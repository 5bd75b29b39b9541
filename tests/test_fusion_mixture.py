"""Misregistered messages: the per-message mixture (a message is, with a calibrated prior
probability, a report of other stalls), the rates per confidence bin of the detector's
p_occupied, their calibration (EM over evaluated segments), and their persistence."""

from __future__ import annotations

import math
import sqlite3

import msgpack
import numpy as np
import pytest

from agent.backend.ingest import Ingestor
from agent.backend.store import FusionStore
from agent.model.auth import sign
from agent.model.belief import (
    BeliefMap,
    Markov,
    Measurement,
    StallModel,
    mixture_likelihood,
    update,
)
from agent.model.calibration import (
    MIN_BIN_SEGMENTS,
    calibration_from_counts,
    confidence,
    fit_segments,
    load_calibration,
    parse_calibration,
    segments_from_evaluate_json,
    write_calibration,
)

HOUR = 3600.0
T0 = 1_715_695_200.0
PLAIN = Measurement(0.03, 0.03)
MIXED = Measurement(0.03, 0.03, misaligned=0.1)
IDS = [f"A-{i:03d}" for i in range(1, 21)]
# Alternating occupancy: a report shifted by one stall gets every stall wrong.
TRUTH = {sid: i % 2 == 0 for i, sid in enumerate(IDS)}


def msg(judged: dict, t: float, p: dict | None = None, vid="probe-01", seq=1) -> dict:
    return {
        "schema": "parkagent.occupancy/1",
        "vehicle_id": vid,
        "seq": seq,
        "segment": {"id": f"{vid}-{seq}", "t_start": t - 30.0, "t_end": t, "points": 10},
        "stalls": [
            {"id": k, "occupied": v, **({"p_occupied": p[k]} if p else {})}
            for k, v in judged.items()
        ],
        "gaps": [],
        "clusters": [],
    }


def shifted(truth: dict) -> dict:
    """What a pass one stall pitch off reports: each stall's neighbour's state."""
    ids = list(truth)
    return {sid: truth[ids[min(i + 1, len(ids) - 1)]] for i, sid in enumerate(ids)}


def beliefs(measurement: Measurement, prior=0.5, turnover=0.5) -> BeliefMap:
    model = StallModel(measurement, Markov.from_turnover(prior, turnover))
    return BeliefMap(lambda sid: model, keep_revisions=True)


def test_without_a_misregistration_share_the_message_update_is_the_plain_one():
    bm = beliefs(PLAIN)
    out = bm.fuse_message(msg(TRUTH, T0))
    assert all(f.weight == 1.0 for f in out)
    assert out[0].belief.p_occupied == pytest.approx(update(0.5, True, PLAIN))
    assert (out[1].l_occ, out[1].l_free) == PLAIN.likelihood(False)


def test_mixture_likelihood_by_hand():
    # weight 0.8, prior 0.7, judged occupied with (0.97, 0.03): p_bad = 0.7 * 0.97 + 0.3 *
    # 0.03 = 0.688; (0.8 * 0.97 + 0.2 * 0.688, 0.8 * 0.03 + 0.2 * 0.688).
    lo, lf = mixture_likelihood(0.97, 0.03, 0.8, 0.7)
    assert lo == pytest.approx(0.776 + 0.1376) and lf == pytest.approx(0.024 + 0.1376)
    assert mixture_likelihood(0.97, 0.03, 1.0, 0.7) == (0.97, 0.03)
    # Weight 0: the judgement says nothing about this stall.
    lo, lf = mixture_likelihood(0.97, 0.03, 0.0, 0.7)
    assert lo == pytest.approx(lf)


def converged(measurement: Measurement, passes=4) -> BeliefMap:
    bm = beliefs(measurement, prior=0.5)
    for k in range(passes):
        bm.fuse_message(msg(TRUTH, T0 + 600.0 * k, seq=k + 1))
    return bm


def test_a_misregistered_message_among_good_ones_moves_the_map_less():
    plain, mixed = converged(PLAIN), converged(MIXED)
    t = T0 + 2400.0
    bad = msg(shifted(TRUTH), t, seq=9)
    plain.fuse_message(bad)
    out = mixed.fuse_message(bad)
    assert max(f.weight for f in out) < 0.01
    wrong_plain = sum((plain.p_at(s, t) >= 0.5) != TRUTH[s] for s in IDS)
    wrong_mixed = sum((mixed.p_at(s, t) >= 0.5) != TRUTH[s] for s in IDS)
    assert wrong_mixed == 0 and wrong_plain >= 10
    for s in IDS:
        if bad["stalls"][IDS.index(s)]["occupied"] != TRUTH[s]:
            # Each stall the message got wrong stays nearer the truth than under the
            # plain model.
            assert abs(mixed.p_at(s, t) - TRUTH[s]) < abs(plain.p_at(s, t) - TRUTH[s])


def test_a_consistent_sequence_converges_and_a_real_change_is_taken():
    bm = converged(MIXED, passes=6)
    for s in IDS:
        assert abs(bm.p_at(s, T0 + 3000.0) - TRUTH[s]) < 0.02
    # One car left: the next good message reports it; the other 19 agreeing stalls vouch
    # for the message, so the change is believed at once.
    changed = dict(TRUTH, **{"A-001": False})
    out = {f.stall_id: f for f in bm.fuse_message(msg(changed, T0 + 3600.0, seq=20))}
    assert out["A-001"].weight > 0.99
    assert out["A-001"].belief.p_occupied < 0.5


def test_a_first_message_is_weighed_with_the_prior_share():
    bm = beliefs(MIXED)
    out = bm.fuse_message(msg(TRUTH, T0))
    # Nothing known yet: every report is as likely misregistered as calibration says.
    assert all(f.weight == pytest.approx(0.9) for f in out)
    assert out[0].belief.p_occupied > 0.5 and out[1].belief.p_occupied < 0.5


def test_confident_judgements_weigh_more_than_unsure_ones():
    m = Measurement(
        0.05,
        0.05,
        edges=(0.6,),
        occ_cells=((0.10, 0.04), (0.85, 0.01)),
        free_cells=((0.04, 0.10), (0.01, 0.85)),
    )
    assert m.likelihood(True, 0.95) == (0.85, 0.01)
    assert m.likelihood(True, 0.6) == (0.10, 0.04)  # |2p - 1| = 0.2: the unsure bin
    assert m.likelihood(False, 0.1) == (0.01, 0.85)
    assert m.likelihood(True, None) == (0.95, 0.05)  # no p_occupied: the plain rates
    assert update(0.5, True, m) == pytest.approx(0.95)
    bm = beliefs(m)
    sure = bm.fuse_message(msg({"A-001": True}, T0, {"A-001": 0.97}))[0].belief.p_occupied
    unsure = bm.fuse_message(msg({"A-002": True}, T0, {"A-002": 0.55}))[0].belief.p_occupied
    assert sure > 0.98 and 0.5 < unsure < 0.8
    with pytest.raises(ValueError):
        Measurement(0.05, 0.05, edges=(0.6,), occ_cells=((0.5, 0.5),), free_cells=((0.5, 0.5),))


def synthetic_segments(rng, n_good=30, n_bad=3, n=40, err=0.02):
    """Segments of n stalls (occupancy 0.7); good ones with error rate ``err`` and sure
    judgements, bad ones judging their stalls' neighbours (independent of the truth)."""
    segs = []
    for k in range(n_good + n_bad):
        truth = rng.random(n) < 0.7
        if k < n_good:
            judged = truth ^ (rng.random(n) < err)
        else:
            judged = rng.random(n) < 0.7
        conf = np.where(rng.random(n) < 0.9, 0.97, 0.5)
        segs.append(np.column_stack([truth, judged, conf]).astype(float))
    return segs


def test_fit_segments_finds_the_misregistered_ones():
    rng = np.random.default_rng(5)
    segs = synthetic_segments(rng)
    fit = fit_segments(segs, 0.7)
    assert fit.segments == 33
    assert fit.misaligned_segments == pytest.approx(3.0, abs=0.05)
    a = fit.aligned
    # The well-registered rates are the good segments' (2 %), not the pooled ~5 %.
    pooled = sum(((s[:, 0] > 0.5) != (s[:, 1] > 0.5)).sum() for s in segs) / (33 * 40)
    t1 = a["occupied_judged_free"] / a["occupied_observed"]
    t2 = a["free_judged_occupied"] / a["free_observed"]
    assert pooled > 0.04 and t1 < 0.035 and t2 < 0.035
    # No misregistered segment: the share is only the smoothing's.
    clean = fit_segments(synthetic_segments(rng, n_bad=0), 0.7)
    assert clean.misaligned_segments < 0.05
    assert fit_segments(segs[:4], 0.7) is None  # too few segments to tell


def test_calibration_file_keeps_the_fit(tmp_path):
    rng = np.random.default_rng(6)
    segs = synthetic_segments(rng)
    counts = {"occupied_observed": 900, "occupied_judged_free": 40}
    counts |= {"free_observed": 400, "free_judged_occupied": 30}
    cal = calibration_from_counts(
        {"perpendicular": counts}, ["s"], segments={"perpendicular": segs}
    )
    m = cal.model_for_kind("perpendicular").measurement
    assert m.misaligned == pytest.approx(3.5 / 34, abs=0.01)
    # No judgement had a confidence in 0.6..0.9: that bin is merged into the surer one.
    assert m.edges == (0.6,) and len(m.occ_cells) == 2
    # The sure bin's errors are rarer than the unsure one's.
    assert m.occ_cells[1][1] / sum(m.occ_cells[1]) < m.occ_cells[0][1] / sum(m.occ_cells[0])
    # Unsure judgements from fewer than MIN_BIN_SEGMENTS segments make no bin of their own.
    few = [a.copy() for a in segs]
    for a in few[MIN_BIN_SEGMENTS - 1 :]:
        a[:, 2] = 0.97
    assert fit_segments(few, 0.7).edges == ()
    assert fit_segments(few, 0.7, edges=(0.6, 0.9)).cells_occupied == []
    for name in ("cal.json", "cal.toml"):
        write_calibration(tmp_path / name, cal)
        assert load_calibration(tmp_path / name).models() == cal.models()
    doc = cal.to_dict()
    doc["kinds"]["perpendicular"]["misaligned_segments"] = 99
    with pytest.raises(Exception, match="more misaligned segments"):
        parse_calibration(doc)


def test_segments_from_evaluate_json_and_confidence():
    doc = {
        "trip": {
            "segments": [
                {
                    "by_kind": {
                        "parallel": {
                            "occupied_observed": 3,
                            "occupied_judged_free": 1,
                            "free_observed": 2,
                            "free_judged_occupied": 0,
                        }
                    }
                }
            ],
            "by_kind": {},
        }
    }
    segs = segments_from_evaluate_json(doc)["parallel"]
    a = segs[0]
    assert a.shape == (5, 3) and np.isnan(a[:, 2]).all()
    assert ((a[:, 0] > 0.5) != (a[:, 1] > 0.5)).sum() == 1
    assert confidence(0.9) == pytest.approx(0.8) and math.isnan(confidence(None))


KEYS = {"probe-01": b"1" * 32}


def test_the_likelihoods_survive_a_restart_and_old_databases_are_upgraded(tmp_path):
    model = StallModel(MIXED, Markov.from_turnover(0.5, 0.5))
    db = tmp_path / "f.sqlite"

    def ingestor() -> Ingestor:
        ing = Ingestor(FusionStore(db), KEYS, BeliefMap(lambda sid: model), max_future_s=None)
        ing.restore()
        return ing

    ing = ingestor()
    with ing.store.transaction():
        for k in range(3):
            m = msg(TRUTH, T0 + 600.0 * k, seq=k + 1)
            assert ing.submit(msgpack.packb(sign(m, KEYS["probe-01"])), "t").kind == "accepted"
        bad = msg(shifted(TRUTH), T0 + 1800.0, seq=4)
        assert ing.submit(msgpack.packb(sign(bad, KEYS["probe-01"])), "t").kind == "accepted"
    kept = {s: ing.beliefs.retained(s) for s in IDS}
    ing.store.close()
    ing = ingestor()
    assert {s: ing.beliefs.retained(s) for s in IDS} == kept
    # A late message is recomputed with the stored likelihoods: the misregistered
    # message's stay as small as when it came.
    late = msg(TRUTH, T0 + 900.0, seq=5)
    with ing.store.transaction():
        ing.submit(msgpack.packb(sign(late, KEYS["probe-01"])), "t")
    assert all((ing.beliefs.p_at(s, T0 + 1800.0) >= 0.5) == TRUTH[s] for s in IDS)
    ing.store.close()
    # A database of the earlier layout (observations without likelihoods) is upgraded.
    old = tmp_path / "old.sqlite"
    conn = sqlite3.connect(old)
    conn.execute(
        "CREATE TABLE observations (stall_id TEXT NOT NULL, t REAL NOT NULL, occupied INTEGER "
        "NOT NULL, p_reported REAL, vehicle_id TEXT NOT NULL, seq INTEGER NOT NULL)"
    )
    conn.execute("INSERT INTO observations VALUES ('A-001', 5.0, 1, 0.9, 'probe-01', 1)")
    conn.commit()
    conn.close()
    store = FusionStore(old)
    assert store.history("A-001", 0.0) == [(5.0, True)]
    cols = {r[1] for r in store.conn.execute("PRAGMA table_info(observations)")}
    assert {"l_occ", "l_free", "weight"} <= cols
    store.close()


def test_a_misregistered_first_message_is_recognised_once_good_ones_outnumber_it():
    bm = beliefs(MIXED, prior=0.5)
    bm.fuse_message(msg(shifted(TRUTH), T0, seq=1))  # nothing to check it against yet
    assert bm.messages[("probe-01", 1)].weights[0] == pytest.approx(0.9)
    bm.take_revisions()
    for k in (1, 2):
        bm.fuse_message(msg(TRUTH, T0 + 600.0 * k, seq=k + 1))
    first = bm.messages[("probe-01", 1)]
    assert max(first.weights) < 0.05  # weighed again: it disagrees with both later ones
    assert all(w > 0.95 for k in (2, 3) for w in bm.messages[("probe-01", k)].weights)
    t = T0 + 1200.0
    assert all((bm.p_at(s, t) >= 0.5) == TRUTH[s] for s in IDS)
    # The first message's observations got new likelihoods, to be stored by the caller.
    revised = {(r.key, r.stall_id) for r in bm.take_revisions()}
    assert {(("probe-01", 1), s) for s in IDS} <= revised
    # A map kept only in memory (the daemon's) keeps no revisions.
    daemon = BeliefMap(bm.model_for)
    for k in range(3):
        daemon.fuse_message(msg(TRUTH if k else shifted(TRUTH), T0 + 600.0 * k, seq=k + 1))
    assert daemon.revisions == [] and max(daemon.messages[("probe-01", 1)].weights) < 0.05
    # The beliefs are those the stored likelihoods give, in any order.
    again = beliefs(MIXED, prior=0.5)
    for s in IDS:
        for obs in reversed(bm.retained(s)):
            again.observe(s, obs[0], obs[1], obs[2:])
        assert again.p_at(s, t) == pytest.approx(bm.p_at(s, t), abs=1e-12)


def test_revised_weights_are_stored_and_restored(tmp_path):
    model = StallModel(MIXED, Markov.from_turnover(0.5, 0.5))
    db = tmp_path / "f.sqlite"

    def ingestor() -> Ingestor:
        ing = Ingestor(FusionStore(db), KEYS, BeliefMap(lambda sid: model), max_future_s=None)
        ing.restore()
        return ing

    def send(ing, m):
        with ing.store.transaction():
            assert ing.submit(msgpack.packb(sign(m, KEYS["probe-01"])), "t").kind == "accepted"

    ing = ingestor()
    send(ing, msg(shifted(TRUTH), T0, seq=1))
    send(ing, msg(TRUTH, T0 + 600.0, seq=2))
    ing.store.close()
    ing = ingestor()  # a restart between the good messages
    assert ("probe-01", 1) in ing.beliefs.messages
    send(ing, msg(TRUTH, T0 + 1200.0, seq=3))
    stored = ing.store.conn.execute(
        "SELECT MAX(weight) FROM observations WHERE seq = 1"
    ).fetchone()[0]
    assert stored < 0.05
    beliefs_now = {s: ing.beliefs.belief(s).p_occupied for s in IDS}
    kept = {s: ing.beliefs.retained(s) for s in IDS}
    ing.store.close()
    ing = ingestor()
    assert {s: ing.beliefs.retained(s) for s in IDS} == kept
    assert {s: ing.beliefs.belief(s).p_occupied for s in IDS} == pytest.approx(beliefs_now)
    ing.store.close()


def test_three_agreeing_misregistered_messages_do_not_outvote_the_history():
    # Seen in the fleet simulation (seed 2): a lot well known from several passes; then a
    # pass whose first segment took the wrong pitch alias and whose second did not, and
    # right after it a second car's pass with both segments on the same wrong alias. The
    # wrong alias asks that every stall of the row changed within two minutes; three bad
    # messages are far likelier. Weighing one message at a time settled on the first
    # reading (no single flip could leave it); the window's joint labels must not.
    measurement = Measurement(0.01, 0.03, misaligned=0.04)
    bm = beliefs(measurement, prior=0.7, turnover=0.5)
    t = T0
    for k in range(5):  # the history: good passes ten minutes apart
        bm.fuse_message(msg(TRUTH, t, vid=f"probe-0{k + 1}", seq=1))
        t += 600.0
    bm.fuse_message(msg(shifted(TRUTH), t, vid="probe-06", seq=1))
    bm.fuse_message(msg(TRUTH, t + 40.0, vid="probe-06", seq=2))
    bm.fuse_message(msg(shifted(TRUTH), t + 150.0, vid="probe-07", seq=1))
    bm.fuse_message(msg(shifted(TRUTH), t + 190.0, vid="probe-07", seq=2))
    end = t + 190.0
    wrong = [s for s in IDS if shifted(TRUTH)[s] != TRUTH[s]]
    assert len(wrong) >= 9
    assert all((bm.p_at(s, end) >= 0.5) == TRUTH[s] for s in IDS)
    for key in (("probe-06", 1), ("probe-07", 1), ("probe-07", 2)):
        assert max(bm.messages[key].weights) < 0.05, key
    assert min(bm.messages[("probe-06", 2)].weights) > 0.95


def test_window_labels_by_the_joint_likelihood_by_hand():
    # Two stalls, one message each way: the forward pass's log-likelihood by hand, and
    # the label that a zero misregistration share fixes.
    from agent.model.alignment import StallChain, WindowMessage, chain_loglik, window_weights

    m = WindowMessage(("A",), (True,), ((0.9, 0.2),), (0.5,), 0.1)
    chain = StallChain(((0.0, (0.8, 0.4), None), (10.0, None, (0, 0))), 0.5, 0.0)
    # p = 0.5; first: 0.5*0.8 + 0.5*0.4 = 0.6, p = 2/3; second (good): 2/3*0.9 + 1/3*0.2
    good = math.log(0.6) + math.log(2 / 3 * 0.9 + 0.2 / 3)
    assert chain_loglik(chain, [True], [m]) == pytest.approx(good)
    # bad: p_bad(z) = 0.5*0.9 + 0.5*0.2
    assert chain_loglik(chain, [False], [m]) == pytest.approx(math.log(0.6) + math.log(0.55))
    labels, w = window_weights([m], {"A": chain})
    assert labels == [True]
    # its only stall left out: the prior share alone
    assert w == [[pytest.approx(0.9)]]
    none = WindowMessage(("A",), (True,), ((0.9, 0.2),), (0.5,), 0.0)
    assert window_weights([none], {"A": chain}) == ([True], [[1.0]])
