"""The detection's compiled kernels (agent/car/detect/_kernels.c), loaded through ctypes.

Loops that numpy can only do by building large temporaries, or that a tree does a call at a
time: the mean-shift's disc sums (agent.car.detect.meanshift), the field-of-view test over
(point, pose, sensor) triples (agent.car.detect.observed), and the nearest path sample of each
point (agent.car.detect.pathframe; its twin is scipy's cKDTree). Each has a twin that gives
the same answer; the twin runs where the extension was not built (no C compiler at install:
it is optional in pyproject.toml) or where PARKAGENT_KERNELS=numpy asks for it (the tests
compare the two).

C rather than a JIT (numba): a JIT needs memory that is written and then executed, which
the service's MemoryDenyWriteExecute=yes forbids; this is compiled once, at install.
"""

from __future__ import annotations

import ctypes

from agent.car import cext

_PTR, _I64, _F64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double


def _load():
    lib = cext.load("agent.car.detect._kernels")
    if lib is None:
        return None
    lib.parkagent_disc_sums.argtypes = [_I64] + [_PTR] * 9 + [_I64] + [_F64] * 6 + [_I64] * 2
    lib.parkagent_disc_sums.argtypes += [_I64, _PTR, _PTR]
    lib.parkagent_disc_sums.restype = None
    lib.parkagent_seen_mask.argtypes = [_I64, _PTR, _I64] + [_PTR] * 5 + [_I64, _PTR, _F64]
    lib.parkagent_seen_mask.argtypes += [_PTR]
    lib.parkagent_seen_mask.restype = None
    lib.parkagent_nearest_sample.argtypes = [_I64] + [_PTR] * 4 + [_I64] * 2 + [_F64] * 3
    lib.parkagent_nearest_sample.argtypes += [_PTR]
    lib.parkagent_nearest_sample.restype = None
    return lib


LIB = _load()


def name() -> str:
    """ "c" where the compiled kernels run, "numpy" where their numpy twins do."""
    return "c" if LIB is not None else "numpy"
