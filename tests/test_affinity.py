"""CPU placement of the coupled processes (common.transport.affinity).

The placement itself is checked in a child process (it changes the calling
process's threads); the end-to-end check of a launched run is in
test_coupled3d.test_coupled_run_over_processes.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from common.io.scene import load_scene
from common.errors import SceneError
from common.transport.affinity import SAME_HOST_ENV, place, resolve, split_cpus

ROOT = Path(__file__).resolve().parents[1]


def test_split_and_resolve(monkeypatch):
    """The DEM gets the highest allowed CPU, the rest the others; auto means dem-core only for a 3D
    run the launcher started on this host."""
    assert split_cpus({3}) is None
    assert split_cpus({0, 1}) == (1, {0})
    assert split_cpus({2, 5, 7}) == (7, {2, 5})
    monkeypatch.delenv(SAME_HOST_ENV, raising=False)
    assert resolve("auto", 3) == "none"  # started by hand: may be on another host
    monkeypatch.setenv(SAME_HOST_ENV, "1")
    assert resolve("auto", 3) == "dem-core" and resolve("auto", 1) == "none"
    assert resolve("none", 3) == "none" and resolve("dem-core", 1) == "dem-core"
    assert place("dem", "none") == "affinity: left to the scheduler"
    with pytest.raises(ValueError, match="affinity mode"):
        place("dem", "everywhere")


def test_scene_field():
    assert load_scene("validation-tension").transport.affinity == "auto"
    with pytest.raises(SceneError, match="transport.affinity"):
        load_scene("validation-tension", ["transport.affinity=core0"])


CHILD = """
import json, os, sys, threading
sys.path.insert(0, {root!r})
from common.transport.affinity import place
ev = threading.Event()
t = threading.Thread(target=ev.wait, daemon=True)   # stands for a transport thread started before
t.start()
print(place({role!r}, "dem-core"))
print(json.dumps([sorted(os.sched_getaffinity(0)), sorted(os.sched_getaffinity(t.native_id))]))
ev.set()
"""


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux and two allowed CPUs")
@pytest.mark.parametrize("role", ["dem", "cnem"])
def test_placement_in_a_child(role):
    """dem: the calling thread alone on the last CPU, an earlier thread on the others; any other role:
    every thread on the others."""
    cpus = sorted(os.sched_getaffinity(0))
    out = subprocess.run([sys.executable, "-c", CHILD.format(root=str(ROOT), role=role)], capture_output=True,
                         text=True, timeout=60, check=True).stdout.splitlines()
    mine, other = json.loads(out[1])
    assert other == cpus[:-1]
    assert mine == ([cpus[-1]] if role == "dem" else cpus[:-1]), out
