"""Running a target on many inputs: hypothesis draws them, every input under a time limit,
every failure kept as a defect (with the smallest input hypothesis shrank it to), and the
run goes on with the next round of inputs."""

from __future__ import annotations

import contextlib
import itertools
import signal
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from hypothesis import HealthCheck, Phase, Verbosity, given, settings
from hypothesis import seed as hypothesis_seed

from agent.lab.fuzz.targets import Target
from agent.model.errors import InputError


class Hang(BaseException):  # noqa: N818 - not an error of the target's: the time limit
    """An input ran past the time limit. A BaseException, so that no ``except
    Exception`` in the code under test swallows it."""


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    def on_alarm(signum, frame):
        raise Hang(f"no answer within {seconds:g} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@dataclass
class Found:
    target: str
    error: str  # type: message
    where: str  # the innermost frames of the traceback
    example: str  # repr of the smallest failing input (cut)


@dataclass
class Result:
    target: str
    inputs: int = 0
    own_errors: int = 0  # inputs answered with InputError (allowed)
    seconds: float = 0.0
    defects: list[Found] = field(default_factory=list)


def fuzz(
    target: Target,
    inputs: int,
    seed: int = 0,
    timeout_s: float = 30.0,
    round_size: int = 2000,
    shrink: bool = True,
    progress: Callable[[Result], None] | None = None,
    max_defects: int = 5,
    seconds: float | None = None,
) -> Result:
    """Feeds ``target`` about ``inputs`` inputs (drawn in rounds of ``round_size``, each
    round from its own seed, derived from ``seed``), or fewer if ``seconds`` run out
    first (checked between rounds). Deterministic for a given seed and code."""
    res = Result(target.name)
    strategy = target.strategy()
    failing: list[tuple[object, BaseException]] = []

    def body(x) -> None:
        res.inputs += 1
        try:
            with time_limit(timeout_s):
                target.check(x)
        except InputError:
            res.own_errors += 1
        except BaseException as e:
            failing[:] = [(x, e)]
            raise

    start = time.monotonic()
    phases = (Phase.generate, Phase.shrink) if shrink else (Phase.generate,)
    for rnd in itertools.count():
        left = inputs - res.inputs
        if left <= 0 or len(res.defects) >= max_defects:
            break
        if seconds is not None and time.monotonic() - start > seconds:
            break
        test = settings(
            max_examples=min(round_size, left),
            database=None,
            deadline=None,
            derandomize=False,
            phases=phases,
            suppress_health_check=list(HealthCheck),
            report_multiple_bugs=False,
            print_blob=False,
            verbosity=Verbosity.quiet,
        )(given(strategy)(body))
        test = hypothesis_seed(seed * 100_003 + rnd)(test)
        try:
            test()
        except (Exception, Hang) as e:  # the defect (hypothesis re-raises it, shrunk)
            x, err = failing[0] if failing else (None, e)
            tb = traceback.extract_tb(err.__traceback__)
            where = " <- ".join(f"{f.filename.rsplit('/', 2)[-1]}:{f.lineno}" for f in tb[-3:])
            res.defects.append(
                Found(target.name, f"{type(err).__name__}: {err}"[:500], where, repr(x)[:2000])
            )
            failing.clear()
        res.seconds = time.monotonic() - start
        if progress is not None:
            progress(res)
    res.seconds = time.monotonic() - start
    return res
