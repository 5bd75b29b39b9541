"""The free-space evidence's compiled kernels (agent/car/detect/_rays.c), loaded through
ctypes as agent.car.detect.kernels loads its own: optional, a numpy twin in
agent.car.detect.freespace giving the same answer where the extension was not built or
PARKAGENT_KERNELS=numpy asks for it (the tests compare the two).

A module of its own (and a C file of its own) so that the mean-shift's kernels and these
change apart.
"""

from __future__ import annotations

import ctypes

from agent.car import cext

_PTR, _I64, _F64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double


def _load():
    lib = cext.load("agent.car.detect._rays")
    if lib is None:
        return None
    lib.parkagent_ray_pairs.argtypes = [_I64] + [_PTR] * 20
    lib.parkagent_ray_pairs.restype = _I64
    lib.parkagent_pairs_near.argtypes = [_I64, _PTR, _PTR, _I64, _PTR, _PTR, _F64, _I64]
    lib.parkagent_pairs_near.argtypes += [_PTR, _PTR]
    lib.parkagent_pairs_near.restype = _I64
    lib.parkagent_group_sort.argtypes = [_I64, _PTR, _PTR, _I64, _PTR, _PTR]
    lib.parkagent_group_sort.restype = _I64
    return lib


LIB = _load()


def name() -> str:
    """ "c" where the compiled kernels run, "numpy" where their numpy twins do."""
    return "c" if LIB is not None else "numpy"
