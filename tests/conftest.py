"""Shared fixtures: scenes built from the built-in files with overrides."""
from __future__ import annotations

import pytest

from common.io.scene import load_scene


@pytest.fixture
def scene_factory():
    def make(name: str = "chain1d-reflection", **overrides):
        return load_scene(name, [f"{k.replace('__', '.')}={v}" for k, v in overrides.items()])
    return make
