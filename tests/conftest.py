"""Suite-wide fixtures."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def private_cache_dir(tmp_path_factory):
    """The suite's derived-data cache (``polar6d.cache``: stable poses, template banks) lives in a
    folder of its own, so tests neither read the user's entries nor leave any behind. Subprocesses
    (CLI runs, Ray workers) inherit it through the environment."""
    mp = pytest.MonkeyPatch()
    mp.setenv("POLAR6D_CACHE_DIR", str(tmp_path_factory.mktemp("polar6d_cache")))
    yield
    mp.undo()
