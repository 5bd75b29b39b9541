"""The car's optional C extensions (the detection's kernels, the candump reader's fast path),
loaded through ctypes.

Each extension is an empty Python module around plain C functions, built at install where
there is a compiler (optional in pyproject.toml), and each has a numpy twin that gives the
same answer. ctypes releases the GIL for a call, so the daemon's receive thread runs
meanwhile. ``PARKAGENT_KERNELS=numpy`` asks for the twins (the tests compare the two).
"""

from __future__ import annotations

import ctypes
import importlib
import os


def load(module: str) -> ctypes.CDLL | None:
    """The compiled extension ``module`` (a dotted name) as a ctypes library, or None where
    it was not built or the numpy twins are asked for."""
    if os.environ.get("PARKAGENT_KERNELS", "").lower() == "numpy":
        return None
    try:
        ext = importlib.import_module(module)
    except ImportError:
        return None
    return ctypes.CDLL(ext.__file__)
