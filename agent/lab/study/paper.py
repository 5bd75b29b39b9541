"""The seed paper's numbers beside ours on the same kind of data.

The paper (Luo, Saigal, Hampshire, Wu) reports, from twelve pilot trips (training: 13
cars in 17 perpendicular stalls) and a three-day test in a lot (NC-27, 160 x 16 stall
observations) and on a street (Bonisteel Blvd, 53 x 6):
- mean-shift as the best step-one model; optimal bandwidths 2 m off-street, 4.5 m on-street;
- Type I in training 10-20 % with one step, under 10 % with two;
- test: Type I 15.23 % off-street and 32.62 % on-street, Type II under 20 % in both (almost
  0 on-street, higher off-street);
- the error rate against speed: large p-values within each setting, p = 2.65e-5 for the
  slope (0.015) over the pooled data.
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.lab.study.data import OFF_STREET, ON_STREET
from agent.lab.study.scoring import pooled
from agent.lab.study.stepone import METHOD_LABEL, best_paper_method

PAPER = {
    "best_model": "mean-shift, flat kernel",
    "bandwidth": {OFF_STREET: "2 m", ON_STREET: "4.5 m"},
    "train_type1_one": "10-20 %",
    "train_type1_two": "< 10 %",
    "type1": {OFF_STREET: "15.23 %", ON_STREET: "32.62 %"},
    "type2": {OFF_STREET: "< 20 % (higher than on-street)", ON_STREET: "almost 0 (< 20 %)"},
    "p_within": "large (not significant)",
    "p_pooled": "2.65e-5 (slope 0.015 per mph)",
    "observations": {OFF_STREET: "160 x 16 stall observations", ON_STREET: "53 x 6"},
}


@dataclass
class Row:
    quantity: str
    paper: str
    ours_paper_method: str  # this data, the paper's method (plain mean-shift + SVM)
    ours: str  # this data, this project's detector


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f} %"


def _p(v: float | None) -> str:
    return "-" if v is None else f"{v:.2g}"


def _steps(R, role: str, setting: str):
    for s in R.steps:
        if s.role == role and s.setting == setting:
            return s
    return None


def _rate(R, role: str, setting: str, variant: str, which: str) -> float | None:
    s = _steps(R, role, setting)
    if s is None or not s.scores.get(variant):
        return None
    return getattr(pooled(s.scores[variant]), which)


def _observed(R, role: str, setting: str) -> str:
    s = _steps(R, role, setting)
    if s is None:
        return "-"
    c = pooled(s.scores["two_ours"])
    n_seg = len(s.scores["two_ours"])
    return f"{c.occupied_observed + c.free_observed} stall observations in {n_seg} segments"


def _slope_p(reg, setting: str | None) -> float | None:
    fit = reg.pooled if setting is None else reg.within.get(setting)
    return None if fit is None else fit.p_of("speed_mph")


def comparison_rows(R) -> list[Row]:
    rows: list[Row] = []
    # step one
    summ = R.step_summary.get(OFF_STREET) or next(iter(R.step_summary.values()), None)
    best = best_paper_method(summ) if summ else None

    def step_text(m: str | None) -> str:
        if m is None or summ is None or m not in summ:
            return "-"
        s = summ[m]
        found = "-" if s.recall is None else f"{100 * s.recall:.0f} %"
        return (
            f"{METHOD_LABEL[m]} (mean abs(clusters - cars) {s.mean_abs_count_error:.1f}, "
            f"cars found {found})"
        )

    rows.append(
        Row(
            "best step-one model (training rows)",
            PAPER["best_model"],
            step_text(best),
            step_text("ours"),
        )
    )
    for setting in (OFF_STREET, ON_STREET):
        cp = R.chosen.get("paper", {}).get(setting)
        co = R.chosen.get("ours", {}).get(setting)
        rows.append(
            Row(
                f"optimal bandwidth, {setting}",
                PAPER["bandwidth"][setting],
                "-" if cp is None else f"{cp:g} m",
                "-" if co is None else f"{co:g} m",
            )
        )
    train_setting = OFF_STREET
    rows.append(
        Row(
            "training Type I, one step (off-street pilot)",
            PAPER["train_type1_one"],
            _pct(_rate(R, "train", train_setting, "one_paper", "type1")),
            _pct(_rate(R, "train", train_setting, "one_ours", "type1")),
        )
    )
    rows.append(
        Row(
            "training Type I, two steps (off-street pilot)",
            PAPER["train_type1_two"],
            _pct(_rate(R, "train", train_setting, "two_paper", "type1")),
            _pct(_rate(R, "train", train_setting, "two_ours", "type1")),
        )
    )
    for which, name in (("type1", "Type I"), ("type2", "Type II")):
        for setting in (OFF_STREET, ON_STREET):
            rows.append(
                Row(
                    f"test {name}, {setting}",
                    PAPER[which][setting],
                    _pct(_rate(R, "test", setting, "two_paper", which)),
                    _pct(_rate(R, "test", setting, "two_ours", which)),
                )
            )
    regs = {v: R.regression.get(v, {}).get("error") for v in ("paper", "ours")}
    for setting in (OFF_STREET, ON_STREET):
        rows.append(
            Row(
                f"speed regression p-value within {setting}",
                PAPER["p_within"],
                _p(_slope_p(regs["paper"], setting)) if regs["paper"] else "-",
                _p(_slope_p(regs["ours"], setting)) if regs["ours"] else "-",
            )
        )
    rows.append(
        Row(
            "speed regression p-value, pooled",
            PAPER["p_pooled"],
            _p(_slope_p(regs["paper"], None)) if regs["paper"] else "-",
            _p(_slope_p(regs["ours"], None)) if regs["ours"] else "-",
        )
    )
    for setting in (OFF_STREET, ON_STREET):
        obs = _observed(R, "test", setting)
        rows.append(Row(f"test data, {setting}", PAPER["observations"][setting], obs, obs))
    return rows
