"""A replay of a trip does without the libraries that were most of its start-up (issue 14):
scikit-learn (only its libsvm binding is loaded), scipy.spatial's and scipy.special's
package __init__ (the KD-tree is loaded on its own), scipy.stats and scipy.linalg."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from agent.lab.sim.scenes import SceneOptions
from agent.lab.sim.trip import simulate_to_dir

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("sklearn", "scipy.spatial", "scipy.special", "scipy.stats", "scipy.linalg")


def test_a_replay_imports_none_of_the_heavy_libraries(tmp_path):
    code = (
        "import json, sys\n"
        "from agent.car.replay import replay_trip\n"
        "from agent.car.trip import find_trip\n"
        f"res = replay_trip(find_trip({str(REPO / 'replay_logs' / 'pilot')!r}))\n"
        "gaps = sum(len(m.get('gaps', [])) for m in res.messages)\n"
        f"print(json.dumps([gaps, [m for m in {HEAVY!r} if m in sys.modules],\n"
        "    'sklearn.svm._libsvm' in sys.modules, 'scipy.spatial._ckdtree' in sys.modules]))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path
    )
    gaps, heavy, libsvm, ckdtree = json.loads(out.stdout.strip().splitlines()[-1])
    assert gaps > 0  # the trip's segments were fitted: the SVM ran
    assert heavy == []
    assert libsvm and ckdtree  # what the replay uses of them, loaded on their own


def test_the_loaded_modules_are_scipys_and_scikit_learns_own():
    # a later ordinary import finds and keeps what agent.model.native loaded
    from agent.model import native

    binding = native.libsvm()
    import scipy.spatial
    from sklearn.svm import SVC, _libsvm

    assert scipy.spatial.cKDTree is native.cKDTree
    assert _libsvm is binding is sys.modules["sklearn.svm._libsvm"]
    x = np.array([[0.0, 0.0], [0.0, 1.0], [3.0, 0.0], [3.0, 1.0]])
    assert SVC(kernel="linear").fit(x, [0, 0, 1, 1]).predict([[2.9, 0.5]])[0] == 1


def _replay_imports(trip: Path, env: dict, cwd: Path) -> dict:
    code = (
        "import json, sys\n"
        "from agent.car.replay import replay_trip\n"
        "from agent.car.trip import find_trip\n"
        f"res = replay_trip(find_trip({str(trip)!r}))\n"
        "print(json.dumps({'detections': res.detections,\n"
        "    'cantools': 'cantools' in sys.modules, 'can': 'can' in sys.modules}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=cwd, env=env
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_replay_with_a_warm_dbc_cache_imports_no_cantools(tmp_path):
    """The shipped (Continental) trip and a generic-profile one (Toyota's opendbc DBC): the
    first replay parses the DBC with cantools and caches its catalog, the next does without
    cantools and python-can, with the same detections."""
    files = tmp_path / "files"
    files.mkdir()
    vehicle = files / "toyota-track-a.toml"
    vehicle.write_bytes((REPO / "docs" / "vehicles" / vehicle.name).read_bytes())
    dbc = REPO / "tests" / "data" / "opendbc" / "toyota_adas.dbc"
    (files / dbc.name).write_bytes(dbc.read_bytes())
    toyota = tmp_path / "toyota"
    simulate_to_dir("pilot", toyota, SceneOptions(seed=1), vehicle_file=vehicle)
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    for trip in (REPO / "replay_logs" / "pilot", toyota):
        cold = _replay_imports(trip, env, tmp_path)
        warm = _replay_imports(trip, env, tmp_path)
        assert cold["cantools"]  # the check can fail: a cold cache needs cantools
        assert not warm["cantools"] and not warm["can"], trip
        assert warm["detections"] == cold["detections"] > 1000
