"""Many trips replayed at once, one per worker process, handed back in trip order
(`parkagent replay --jobs N`).

A replay is CPU-bound Python and numpy: the GIL keeps threads from helping, so trips run in
forked processes, which inherit what the parent imported. A worker only replays: it numbers
its trip's messages from 1 and hands them back whole; the parent gives them the run's seq
(agent.car.message.renumber), signs and writes them in trip order, so that what a run writes
does not depend on how many workers made it or which finished first.

Here, beside the replay, and not in agent.lab.parallel: the command is a product feature on
the car's replay, and the lab (simulator, bench, studies) sits above the car in the layers;
the bench measures this pool, not the other way round.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field

from threadpoolctl import threadpool_limits

# The detector and the SVM's binding (margins.preload) are loaded by the parent once, before
# the fork, for every worker: a worker that loaded them itself paid that in each trip's time.
import agent.car.detect.occupancy  # noqa: F401
from agent.car.detect import margins
from agent.car.replay import replay_trip
from agent.car.trip import TripFiles
from agent.model.errors import InputError, SkipCounter
from agent.model.vehicle import VehicleConfig

GZ_WORK_FACTOR = 6  # a gzip'ed candump log is about 6x smaller than the frames it holds
TICK_S = 10.0  # with no trip finishing, the progress callback hears this often that work goes on
STOP_JOIN_S = 5.0  # a stopped worker gets this long to go before the parent stops waiting
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>: a signal for this process when its parent dies


@dataclass
class TripRun:
    """One trip's replay as a worker hands it back (picklable: no pipeline). ``error``: the
    trip's bad input, raised by the parent in its turn after the messages made before it."""

    name: str
    messages: list[dict]
    skips: SkipCounter = field(default_factory=SkipCounter)
    frames: int = 0
    detections: int = 0
    projected: int = 0
    fixes: int = 0
    duration_s: float = 0.0  # the trip's span on the GPS clock
    elapsed_s: float = 0.0  # the replay's wall time in its process
    error: InputError | None = None


def replay_one(
    files: TripFiles,
    vehicle: VehicleConfig,
    emit: Callable[[dict], None] | None = None,
    progress: Callable[[int], None] | None = None,
) -> TripRun:
    """One trip, its messages numbered from 1 (``emit`` sees each as it is made: the
    in-process run streams them); bad input is returned, not raised."""
    messages: list[dict] = []

    def collect(msg: dict) -> None:
        messages.append(msg)
        if emit is not None:
            emit(msg)

    t0 = time.perf_counter()
    try:
        res = replay_trip(files, emit=collect, vehicle=vehicle, progress=progress)
    except InputError as e:
        return TripRun(files.name, messages, elapsed_s=time.perf_counter() - t0, error=e)
    return TripRun(
        name=files.name,
        messages=messages,
        skips=res.skips,
        frames=res.frames,
        detections=res.detections,
        projected=res.projected,
        fixes=res.fixes,
        duration_s=res.duration_s,
        elapsed_s=time.perf_counter() - t0,
    )


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, which a container or taskset
    narrows), not the machine's count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def can_fork() -> bool:
    return "fork" in multiprocessing.get_all_start_methods()


@dataclass(frozen=True)
class PoolStatus:
    """What the progress callback is told: a trip that finished (None: still working)."""

    finished: str | None
    done: int
    total: int
    running: tuple[str, ...]
    elapsed_s: float


def _work(files: TripFiles) -> int:
    try:
        size = files.radar.stat().st_size
    except OSError:
        return 0
    return size * (GZ_WORK_FACTOR if files.radar.suffix == ".gz" else 1)


STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


@contextlib.contextmanager
def _stop_signals_held():
    """Ctrl-C and SIGTERM held back while the workers are forked: one arriving in between
    would be raised in a fork hook of the parent (and lost there) or in a worker before it
    ignores it (a dead worker: a broken pool). They are delivered on leaving."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _init_worker(parent_pid: int) -> None:
    # Ctrl-C reaches the whole process group: the parent handles it and stops the workers,
    # which would otherwise each print a traceback. SIGTERM: the default (the parent's
    # handler came with the fork), so that the parent's terminate() ends a worker at once.
    # Both were held back at the fork (a Ctrl-C held since is dropped by SIG_IGN).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    if sys.platform.startswith("linux"):
        # A parent killed outright (SIGKILL) runs no clean-up: the kernel ends its workers.
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent_pid:
        os._exit(1)  # the parent died before the line above took effect
    threadpool_limits(limits=1)  # one thread per worker: the workers themselves use the cores


class TripPool:
    """``trips`` replayed in up to ``jobs`` forked workers, the largest radar logs first (so
    that the last trip to start is a short one); ``result(i)`` waits for trip i. A context
    manager: leaving it on an error, Ctrl-C or SIGTERM stops every worker at once."""

    def __init__(
        self,
        trips: list[tuple[TripFiles, VehicleConfig]],
        jobs: int,
        progress: Callable[[PoolStatus], None] | None = None,
        tick_s: float = TICK_S,
    ):
        self.names = [files.name for files, _ in trips]
        self.progress = progress
        self.tick_s = tick_s
        self._t0 = time.monotonic()
        self._reported: set[int] = set()
        margins.preload()
        # A forked worker exits through multiprocessing, which flushes sys.stdout/stderr:
        # whatever sat in the parent's buffers at the fork would be written again by each.
        sys.stdout.flush()
        sys.stderr.flush()
        self._ex = ProcessPoolExecutor(
            max_workers=max(1, min(jobs, len(trips))),
            mp_context=multiprocessing.get_context("fork"),
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        self._futures: list[Future | None] = [None] * len(trips)
        try:
            # The first submit forks every worker (a fork pool starts them all at once).
            # The executor hands out work in the order it was submitted.
            with _stop_signals_held():
                for i in sorted(range(len(trips)), key=lambda k: -_work(trips[k][0])):
                    self._futures[i] = self._ex.submit(replay_one, *trips[i])
        except BaseException:
            self._stop()
            raise

    def __enter__(self) -> TripPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self._ex.shutdown(wait=True)
        else:
            self._stop()

    def result(self, i: int) -> TripRun:
        """Trip i's run (raises what its worker raised other than bad input: a bug, or
        BrokenProcessPool when a worker was killed). Progress meanwhile."""
        fut = self._futures[i]
        while True:
            self._report_finished()
            if fut.done():
                return fut.result()
            pending = [f for f in self._futures if not f.done()]
            done, _ = wait(pending, timeout=self.tick_s, return_when=FIRST_COMPLETED)
            if not done and self.progress is not None:
                self.progress(self._status(None))

    def _report_finished(self) -> None:
        for k, f in enumerate(self._futures):
            if k not in self._reported and f.done():
                self._reported.add(k)
                if self.progress is not None:
                    self.progress(self._status(self.names[k]))

    def _status(self, finished: str | None) -> PoolStatus:
        running = tuple(self.names[k] for k, f in enumerate(self._futures) if f.running())
        return PoolStatus(
            finished=finished,
            done=len(self._reported),
            total=len(self._futures),
            running=running,
            elapsed_s=time.monotonic() - self._t0,
        )

    def _stop(self) -> None:
        """Cancels what has not started and ends the running workers (their trips' results
        are not wanted any more)."""
        procs = list((getattr(self._ex, "_processes", None) or {}).values())
        self._ex.shutdown(wait=False, cancel_futures=True)
        # Python < 3.14 has no public way to end running workers (3.14: terminate_workers).
        for p in procs:
            with contextlib.suppress(OSError, AttributeError):
                p.terminate()
        for p in procs:
            with contextlib.suppress(OSError, AttributeError, AssertionError):
                p.join(STOP_JOIN_S)
