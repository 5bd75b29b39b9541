"""Shared test fixtures: where the real corpus lives, and small trip builders."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Real data no one on the team wrote, copied into the repository with its licences
# (tests/data/README.md): a clone needs nothing beside it.
DATA = REPO / "tests" / "data"


@pytest.fixture(scope="session", autouse=True)
def _own_cache_home(tmp_path_factory):
    """The DBC catalog cache (agent.car.radar.dbc_cache) of the tests, and of the processes
    they start, is a temporary one: never the user's ~/.cache."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("xdg-cache")))
        yield


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.fail(f"the test data are missing: expected them at {DATA}")
    return DATA
