"""Child processes for the bench: one CPU, one thread per pool, results as JSON events.

A measurement runs as ``python -m agent.lab.bench.proc TASK ARGS_JSON``. The child pins itself to
one CPU (``os.sched_setaffinity``) and starts with ``OMP/OPENBLAS/MKL_NUM_THREADS=1`` in its
environment (set before numpy is imported, which is the only time they count), so "one
core" holds for numpy, scipy, scikit-learn and libsvm alike. It reports with lines
``@@bench {json}`` on stdout; anything else it prints is ignored. The parent reads the
events as they come, so it can give a phase of the child a deadline (scikit-learn's
MeanShift, the baseline) and kill it, which a thread in the parent could not do.

OpenBLAS: a container may set ``OPENBLAS_CORETYPE`` (or ``OPENBLAS_L2_SIZE``) to work around
a CPU detection problem, which can pin OpenBLAS to slow kernels. ``openblas_policy`` asks a
child what threadpoolctl reports with and without them and unsets them for the bench's
children only when they change what OpenBLAS runs; the environment of everything else
(the tests included) is left alone.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

PREFIX = "@@bench "
THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
)
OPENBLAS_VARS = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")
# task name -> "module:function"; the function takes (args: dict, emit) in the child
TASKS = {
    "probe": "agent.lab.bench.proc:probe_child",
    "clustering": "agent.lab.bench.clustering:child",
    "replay": "agent.lab.bench.replay_speed:child",
    "startup": "agent.lab.bench.startup:child",
    "baseline": "agent.lab.bench.baseline:child",
    "latency": "agent.lab.bench.latency:child",
    "mapquery": "agent.lab.bench.mapquery:child",
    "stages": "agent.lab.bench.stage_times:child",
    "nmea_rate": "agent.lab.bench.nmea_rate:child",
    "jobs": "agent.lab.bench.jobs:child",
}
_REPO = Path(__file__).resolve().parents[3]


@dataclass
class ChildSettings:
    """How the bench's children run: which CPU, and which OpenBLAS variables they drop."""

    cpu: int | None = None
    unset: tuple[str, ...] = ()
    notes: list[str] = field(default_factory=list)

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        for v in THREAD_VARS:
            env[v] = "1"
        for v in self.unset:
            env.pop(v, None)
        # The child imports this very tree, whatever the installed package is.
        env["PYTHONPATH"] = os.pathsep.join(
            [str(_REPO), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])]
        )
        return env


def default_cpu() -> int | None:
    """The CPU the children are pinned to: the highest one this process may use (the
    lowest numbers are where the kernel and interrupt work tends to land)."""
    try:
        return max(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


class ChildError(RuntimeError):
    pass


class Child:
    """A running task. ``event(timeout)`` returns its next event (a dict), None on timeout;
    raises ChildError if the child died without the event."""

    def __init__(self, task: str, args: dict, settings: ChildSettings):
        if task not in TASKS:
            raise ValueError(f"unknown bench task {task!r}")
        payload = dict(args)
        payload["_cpu"] = settings.cpu
        self._err = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 - closed in kill/close
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "agent.lab.bench.proc", task, json.dumps(payload)],
            stdout=subprocess.PIPE,
            stderr=self._err,
            stdin=subprocess.DEVNULL,
            env=settings.env(),
            text=True,
            cwd=str(_REPO),
        )
        self.task = task
        self._q: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith(PREFIX):
                with contextlib.suppress(ValueError):
                    self._q.put(json.loads(line[len(PREFIX) :]))
        self._q.put(None)  # end of output

    def event(self, timeout: float | None = None) -> dict | None:
        try:
            ev = self._q.get(timeout=timeout)
        except queue.Empty:
            return None
        if ev is None:
            self._q.put(None)  # keep reporting the end
            self.proc.wait()
            raise ChildError(f"bench task {self.task} ended ({self._tail()})")
        if "error" in ev:
            raise ChildError(f"bench task {self.task}: {ev['error']}")
        return ev

    def wait_for(self, kind: str, timeout: float | None = None) -> dict | None:
        """The next event of this kind (others are skipped), None if the timeout passes."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            ev = self.event(left)
            if ev is None or ev.get("kind") == kind:
                return ev

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self._err.close()

    def close(self) -> None:
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._err.close()

    def _tail(self) -> str:
        try:
            self._err.seek(0)
            text = self._err.read().strip().splitlines()
        except (OSError, ValueError):
            text = []
        code = self.proc.returncode
        last = text[-1] if text else "no message"
        return f"exit status {code}: {last}"


def run_task(task: str, args: dict, settings: ChildSettings, timeout: float | None = None):
    """Runs a task to its "result" event and returns it (None if the timeout passed: the
    child is killed)."""
    child = Child(task, args, settings)
    try:
        ev = child.wait_for("result", timeout)
    except ChildError:
        child.kill()
        raise
    if ev is None:
        child.kill()
        return None
    child.close()
    return ev


# -- the child side --------------------------------------------------------------------


def emit(event: dict) -> None:
    sys.stdout.write(PREFIX + json.dumps(event, default=_jsonable) + "\n")
    sys.stdout.flush()


def _jsonable(x):
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:  # pragma: no cover - numpy is a dependency
        pass
    return str(x)


def probe_child(args: dict, emit) -> None:
    """What OpenBLAS runs in this environment (threadpoolctl), and a matmul's time."""
    import numpy as np
    from threadpoolctl import threadpool_info

    blas = [
        {k: i.get(k) for k in ("internal_api", "architecture", "num_threads", "version")}
        for i in threadpool_info()
        if i.get("user_api") == "blas"
    ]
    a = np.random.default_rng(0).random((400, 400))
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t0)
    emit({"kind": "result", "blas": blas, "matmul_s": best})


def openblas_policy(cpu: int | None) -> ChildSettings:
    """ChildSettings for the bench: the CPU, and OPENBLAS_CORETYPE/L2_SIZE unset in the
    children when (and only when) they change the kernels OpenBLAS picks or slow a
    matmul by more than 20 %."""
    settings = ChildSettings(cpu=cpu)
    present = [v for v in OPENBLAS_VARS if os.environ.get(v)]
    if not present:
        return settings
    with_vars = run_task("probe", {}, settings, timeout=120)
    without = run_task("probe", {}, ChildSettings(cpu=cpu, unset=tuple(present)), timeout=120)
    if with_vars is None or without is None:
        settings.notes.append("OpenBLAS probe timed out: environment left as it is")
        return settings
    arch_with = [b.get("architecture") for b in with_vars["blas"]]
    arch_without = [b.get("architecture") for b in without["blas"]]
    shown = ", ".join(f"{v}={os.environ[v]}" for v in present)
    slower = with_vars["matmul_s"] > 1.2 * without["matmul_s"]
    if arch_with != arch_without or slower:
        settings.unset = tuple(present)
        settings.notes.append(
            f"{shown} unset in the bench's children: OpenBLAS runs {arch_with} with it and "
            f"{arch_without} without (matmul {with_vars['matmul_s'] * 1e3:.1f} ms vs "
            f"{without['matmul_s'] * 1e3:.1f} ms)"
        )
    else:
        settings.notes.append(f"{shown} kept: OpenBLAS runs {arch_with} with it or without")
    return settings


def main(argv: list[str]) -> int:
    task, raw = argv[1], argv[2]
    args = json.loads(raw)
    cpu = args.pop("_cpu", None)
    if cpu is not None:
        with contextlib.suppress(AttributeError, OSError):
            os.sched_setaffinity(0, {int(cpu)})
    mod_name, fn_name = TASKS[task].split(":")
    fn = getattr(importlib.import_module(mod_name), fn_name)
    try:
        fn(args, emit)
    except Exception as e:  # noqa: BLE001 - reported to the parent as an event
        import traceback

        traceback.print_exc()
        emit({"error": f"{type(e).__name__}: {e}"})
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
