"""Every test's fill cache is a temporary directory, never the user's home."""

import os

import pytest

from spreader_mj.sim.fill_cache import ENV_VAR


@pytest.fixture(scope="session", autouse=True)
def fill_cache_in_tmp(tmp_path_factory):
    """``SPREADER_MJ_CACHE`` for the session (subprocesses inherit it)."""
    before = os.environ.get(ENV_VAR)
    os.environ[ENV_VAR] = str(tmp_path_factory.mktemp("spreader-mj-cache"))
    yield
    if before is None:
        os.environ.pop(ENV_VAR, None)
    else:
        os.environ[ENV_VAR] = before
