"""Shared fixtures: scenes built from the built-in files with overrides."""
from __future__ import annotations

import pytest

from common.io.scene import load_scene


@pytest.fixture
def scene_factory():
    def make(name: str = "chain1d-reflection", **overrides):
        return load_scene(name, [f"{k.replace('__', '.')}={v}" for k, v in overrides.items()])
    return make


@pytest.fixture(autouse=True, scope="session")
def _private_cache(tmp_path_factory, request):
    """Packings and calibrations are cached on disk; the default tests use a fresh cache (as on a
    new machine). The verification runs (-m slow) keep the user's cache: their packings take minutes."""
    import os

    markexpr = request.config.getoption("-m") or ""
    if "slow" in markexpr and "not slow" not in markexpr:
        yield
        return
    old = os.environ.get("BDCOUPLE_CACHE")
    os.environ["BDCOUPLE_CACHE"] = str(tmp_path_factory.mktemp("bdcouple-cache"))
    yield
    if old is None:
        os.environ.pop("BDCOUPLE_CACHE", None)
    else:
        os.environ["BDCOUPLE_CACHE"] = old
