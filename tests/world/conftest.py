"""Shared fixtures for the affordance-world tests: one asset cache per test session."""

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def world_cache(tmp_path_factory):
    """Keep V-HACD decompositions and mesh probes in a per-session folder (subprocesses inherit it)."""
    old = os.environ.get("A4D_WORLD_CACHE")
    path = tmp_path_factory.mktemp("world_cache")
    os.environ["A4D_WORLD_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("A4D_WORLD_CACHE", None)
    else:
        os.environ["A4D_WORLD_CACHE"] = old


@pytest.fixture(scope="session")
def repo_env(world_cache) -> dict:
    """Environment for child processes: the repo on PYTHONPATH (works before and after pip install -e)."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ)
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    return env
