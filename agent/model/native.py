"""Two compiled modules of scipy and scikit-learn, loaded without their packages' ``__init__``:
scipy's KD-tree (``scipy.spatial._ckdtree``) and scikit-learn's libsvm binding
(``sklearn.svm._libsvm``, the call ``SVC.fit`` makes).

Why: ``import scipy.spatial`` runs scipy/spatial/__init__ (qhull, linalg, transform,
special...) for the one class the agent uses, and ``import sklearn.svm`` runs
scikit-learn's __init__ (its estimators, scipy.stats, joblib...) for one function; the two
were most of a replay's start-up (issue 14). Loaded from their files they are the very
same compiled code, so the answers are the same floats.

How: each extension, and the compiled modules it cimports (Cython's shared utility module,
the BLAS it calls), is loaded from its file in the installed package and registered in
sys.modules under its full name, where a later ordinary import (``import scipy.spatial``,
``import sklearn.svm``) finds and keeps it. A Cython module's init imports its top-level
package (CPython's import of a dotted name without a fromlist returns the top package):
scipy's __init__ is light and is run; scikit-learn's is the heavy part, so while its
modules load an empty stand-in holds its place in sys.modules (the init only reads the
stand-in's ``__spec__``) and is removed after. Where any of this fails (another layout of
the packages), the ordinary import. What the extensions import themselves (the KD-tree:
scipy.sparse) comes with them.
"""

from __future__ import annotations

import _imp
import importlib.machinery
import importlib.util
import os
import sys
import types
from types import ModuleType

# The libsvm binding and what it cimports, in load order (scikit-learn 1.9).
_LIBSVM_CHAIN = (
    "sklearn._cyutility",
    "scipy._cyutility",
    "scipy.linalg.cython_blas",
    "sklearn.utils._cython_blas",
    "sklearn.svm._libsvm",
)
_CKDTREE_CHAIN = ("scipy._cyutility", "scipy.spatial._ckdtree")
# Top-level packages whose __init__ a load must not run (a stand-in holds the place).
_STAND_IN = ("sklearn",)


def _extension_path(name: str) -> str:
    """The file of the extension module ``name`` in its installed package (no import)."""
    top, *middle, leaf = name.split(".")
    spec = importlib.machinery.PathFinder.find_spec(top)
    if spec is None or not spec.submodule_search_locations:
        raise ImportError(f"no package {top}")
    for base in spec.submodule_search_locations:
        folder = os.path.join(base, *middle)
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = os.path.join(folder, leaf + suffix)
            if os.path.isfile(path):
                return path
    raise ImportError(f"no extension file for {name}")


def _load_extension(name: str) -> ModuleType:
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, _extension_path(name))
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {name}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def load_chain(names: tuple[str, ...]) -> ModuleType:
    """The last of ``names``, each loaded from its file (see the module docstring); an
    ImportError where one cannot be."""
    stand_ins = [t for t in _STAND_IN if t not in sys.modules]
    _imp.acquire_lock()  # no other thread imports while a stand-in holds a package's place
    try:
        for top in stand_ins:
            sys.modules[top] = types.ModuleType(top)
        try:
            for name in names:
                module = _load_extension(name)
        except Exception as e:  # an extension's init raises what its imports raise
            raise ImportError(f"{name}: {e}") from e
        finally:
            for top in stand_ins:
                del sys.modules[top]
    finally:
        _imp.release_lock()
    return module


def _ckdtree_class() -> type:
    try:
        return load_chain(_CKDTREE_CHAIN).cKDTree
    except (ImportError, AttributeError):  # pragma: no cover - another scipy: the plain way
        from scipy.spatial import cKDTree

        return cKDTree


def libsvm() -> ModuleType | None:
    """scikit-learn's libsvm binding (``sklearn.svm._libsvm``), or None where it cannot be
    loaded (the caller then takes the estimator's ``fit``)."""
    if "sklearn.svm" in sys.modules:  # scikit-learn is here already: its own import
        try:
            from sklearn.svm import _libsvm

            return _libsvm
        except ImportError:  # pragma: no cover
            return None
    try:
        return load_chain(_LIBSVM_CHAIN)
    except ImportError:  # pragma: no cover - another scikit-learn layout
        return None


# scipy.spatial.cKDTree itself (scipy.spatial's __init__ re-exports this very class).
cKDTree = _ckdtree_class()
