"""The bench's --jobs row (section h): both runs measured in one child and their bytes
compared, and a machine with one usable CPU told apart from a failure. No timing asserted."""

from __future__ import annotations

from agent.lab.bench import jobs
from agent.lab.bench.report import BenchConfig, run_bench


def _run(tmp_path) -> tuple[int, str]:
    lines: list[str] = []
    cfg = BenchConfig(quick=True, work_dir=tmp_path / "work", sections=("jobs",))
    return run_bench(cfg, out=lines.append), "\n".join(lines)


def test_jobs_row_measures_both_and_compares_their_bytes(tmp_path, monkeypatch):
    monkeypatch.setattr(jobs, "usable_cpus", lambda: 2)
    code, out = _run(tmp_path)
    assert "(h) Many trips" in out
    rows = [ln.split() for ln in out.splitlines() if ln.strip().startswith(("1 ", "2 "))]
    assert [r[0] for r in rows] == ["1", "2"] and rows[0][3] == "1.00x", rows
    assert "the same" in out and "bytes of messages: yes" in out
    verdicts = [ln.split()[0] for ln in out.splitlines() if "--jobs 2 >= 1.7x" in ln]
    assert len(verdicts) == 2 and set(verdicts) <= {"PASS", "FAIL"}
    assert code == (1 if "FAIL" in verdicts else 0)


def test_one_usable_cpu_is_not_measurable_not_a_failure(tmp_path, monkeypatch):
    monkeypatch.setattr(jobs, "usable_cpus", lambda: 1)
    code, out = _run(tmp_path)
    verdicts = [ln.split()[0] for ln in out.splitlines() if "--jobs 2 >= 1.7x" in ln]
    assert verdicts == ["n/a", "n/a"], out
    assert "not measurable: this process may use 1 CPU" in out and "FAIL" not in out
    assert code == 0
