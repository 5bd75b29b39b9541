"""Section (f)'s figures (agent.lab.bench.radars): each round's run over the object list's of
the same round, the median of those ratios, the median run."""

from __future__ import annotations

from agent.lab.bench import radars


def _runs(*cpu_s: float) -> list[dict]:
    return [{"cpu_s": c} for c in cpu_s]


def test_ratios_pair_each_run_with_its_rounds_baseline():
    base = _runs(1.0, 2.0, 1.0, 1.0, 1.0)  # round 2: the machine was busy for both
    esr = _runs(1.2, 2.4, 1.3, 3.0, 1.1)  # round 4: a burst fell on this run alone
    assert radars.ratios(esr, base) == [1.2, 1.2, 1.3, 3.0, 1.1]
    assert radars.median_ratio(esr, base) == 1.2  # neither round moves it
    assert radars.median_ratio([], []) is None
    assert radars.ratios(_runs(1.0), _runs(0.0)) == []  # no time: no ratio


def test_the_median_run():
    assert radars.median_run(_runs(3.0, 1.0, 2.0))["cpu_s"] == 2.0
    assert radars.median_run(_runs(4.0, 1.0, 3.0, 2.0))["cpu_s"] == 2.0  # the lower middle
