"""docs/protocol.md is enough: a DEM participant written from it alone couples with the real processes."""
from __future__ import annotations

import socket
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from common.io.results import read_results

pytestmark = pytest.mark.integration

HERE = Path(__file__).parent
BDCOUPLE = [str(Path(sys.executable).parent / "bdcouple")]
if not Path(BDCOUPLE[0]).exists():
    BDCOUPLE = [sys.executable, "-m", "common.cli.main"]

# chain1d-reflection in plain SI numbers (the external client does not parse units)
SCENE = """
name = "external-client"
model = "coupled"
dim = 1
[geometry]
length = 0.1
diameter = 0.002
[material]
E = 72.5e9
nu = 0.17
rho = 2200.0
[dem]
mean_radius = 5e-5
[cnem]
h = 4e-4
[regions]
dem_start = 0.04
[coupling]
weight = "cubic"
eps = 0.05
h_B = 2e-4
L_B = 4e-3
[load]
kind = "packet"
magnitude = 1e-6
kh = 0.5
width = 5e-3
center = 0.07
direction = -1
[bc]
clamped = []
[time]
duration = 9e-6
safety = 0.8
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_external_dem_client_couples(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE)
    run_id = "ext-" + uuid.uuid4().hex[:8]
    ep = f"tcp/127.0.0.1:{_port()}"
    out = tmp_path / "run"
    common = ["--scene", str(scene), "--run-id", run_id, "--out", str(out)]
    procs = [subprocess.Popen(BDCOUPLE + ["interface"] + common + ["--listen", ep], stderr=subprocess.PIPE, text=True),
             subprocess.Popen(BDCOUPLE + ["cnem"] + common + ["--connect", ep], stderr=subprocess.PIPE, text=True),
             subprocess.Popen([sys.executable, str(HERE / "protocol_client.py"), "--scene", str(scene), "--run-id",
                               run_id, "--connect", ep, "--out", str(tmp_path / "client.npz")],
                              stderr=subprocess.PIPE, text=True)]
    try:
        errs = [p.communicate(timeout=120)[1] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(e[-2000:] for e in errs)
    client = np.load(tmp_path / "client.npz")
    assert str(client["stop"]) == "ok"
    cnem = read_results(out / "cnem.h5")
    inter = read_results(out / "interface.h5")
    e_client = client["energy"]
    e_cnem = cnem["energy/kinetic"] + cnem["energy/internal"]
    total = e_client + e_cnem
    # the same physics as the built-in chain: energy conserved, packet transmitted, constraint held
    assert abs(total[-1] / total[0] - 1) < 1e-3
    assert cnem["energy/pure"][-1] / total[0] > 0.99
    assert np.max(inter["residual"]) < 1e-10
    # processes started by hand: `bdcouple index` links what they wrote
    idx = subprocess.run(BDCOUPLE + ["index", str(out)], capture_output=True, text=True, timeout=60)
    assert idx.returncode == 0, idx.stderr
    assert (out / "run.h5").exists()
