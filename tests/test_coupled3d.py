"""The first 3D coupled (DEM-CNEM bridging-domain) runs of the validation beam.

Small scene (SI): D = 20 mm, L = 100 mm, DEM (R_mean = 2 mm) over [80, 100] mm, CNEM
(h_C = 5 mm) over [0, 90] mm, bridging zone [80, 90] mm (L_B = 10 mm), mediator h_B = 5 mm,
cubic weights clipped at eps = 0.05, l = auto (= h_B). ~110 particles, ~380 nodes, 27
mediator nodes: each engine builds in ~1 s, a coupled step takes ~3 ms in process.

(a) consistency: a uniform axial velocity on both models leaves a constraint residual at
    round-off and stays uniform; (b) a 1000 N tension step: the constraint holds every step
    and kinetic + elastic - external work stays within 1 % of the external work; (c) the same
    scene over the real processes (``bdcouple run``). Run with ``pytest -s`` for the numbers.
"""
from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cnem_solver.beam3d import build_beam as build_cnem
from cnem_solver.beam3d import weighted_stiffness
from common.io.results import read_results
from common.io.scene import load_scene
from common.numerics.scni import stiffness
from dem_solver.beam3d import build_beam as build_dem
from interface_server.local import run_local

SCENE = "validation-tension"
OVERRIDES = ["model=coupled", "geometry.diameter=20mm", "geometry.length=100mm", "dem.mean_radius=2mm",
             "cnem.h=5mm", "regions.dem_start=80mm", "coupling.L_B=10mm", "coupling.h_B=5mm",
             "coupling.weight=cubic", "coupling.eps=0.05", "coupling.l=auto",
             "regions.dem_lead=0"]
VELOCITY = ["load.kind=velocity", "load.magnitude=1 m/s", "bc.clamped=[]"]


def report(msg: str) -> None:
    print(f"[coupled3d] {msg}")  # visible with pytest -s


def engines(overrides):
    scene = load_scene(SCENE, OVERRIDES + overrides)
    return scene, {"dem": build_dem(scene), "cnem": build_cnem(scene)}


def test_weights_and_partition():
    """Weighted masses add up to the beam's mass; alpha = 1 gives back the unweighted K; the
    bridge dofs cover the zone; the DEM lies in its extent and the CNEM carries no load."""
    scene, e = engines([])
    d, c = e["dem"], e["cnem"]
    b0, b1 = scene.bridge
    assert d.state.x[:, 0].min() >= b0 and c.x0[:, 0].max() <= b1 + 1e-12
    assert c.loaded.size == 0 and not c.free_end and d.loaded.size > 0
    total = float(d.wmass.sum() + c.mass[0::3].sum())
    exact = scene.material.rho * math.pi * scene.geometry.diameter**2 / 4 * scene.geometry.length
    report(f"weighted mass {total:.5g} kg against rho V = {exact:.5g} kg")
    assert abs(total / exact - 1) < 0.03
    assert np.all(d.w_particle > 0) and np.all(c.alpha > 0)
    xb_c, xb_d = c.x0[c.bridge, 0], d.state.x[d.bridge, 0]
    assert xb_c.min() < b0 and xb_c.max() >= b1 - 1e-12 and xb_d.min() < b0 + 2 * scene.dem.mean_radius
    assert xb_d.max() > b1
    K1 = weighted_stiffness(c.ni, scene.material.E, scene.material.nu, np.ones(c.n_nodes), a=c.stabilisation)
    K0 = stiffness(c.ni, scene.material.E, scene.material.nu, a=c.stabilisation)
    assert abs(K1 - K0).max() <= 1e-12 * abs(K0).max()
    # the weighted elastic energy is the sum of the weighted cell energies
    u = np.random.default_rng(0).standard_normal(c.x0.shape) * 1e-6
    e_n, e_s = c.cell_energies(u)
    assert math.isclose(e_n.sum() + e_s.sum(), 0.5 * u.ravel() @ (c.K @ u.ravel()), rel_tol=1e-10)


def test_bridge_bonds_come_first(monkeypatch):
    """The coupled DEM stores the bonds of its bridge particles first: the split step's two bond
    passes are the contiguous ranges [0, m1) and [m1, m), the bonds are those of the packing in
    its own order (same pairs, rest lengths, stiffnesses and weights, reordered), and a step gives
    bit for bit the positions of the unreordered build (each particle's bonds are summed in the
    same order)."""
    import dem_solver.beam3d as beam3d

    scene, e = engines([])
    d = e["dem"]
    with monkeypatch.context() as mp:  # the same build with the reordering switched off
        mp.setattr(beam3d, "bonds_touching",
                   lambda pairs, particles, n: (np.arange(len(pairs), dtype=np.int64), np.zeros(0, np.int64)))
        plain = build_dem(scene)
    dt = 0.5 * d.critical_dt()
    d.start(dt)
    plain.start(dt)
    first, rest = d._split
    m = d.bonds.m
    k = len(first)
    assert k and len(rest)
    assert first == range(0, k) and rest == range(k, m)  # contiguous: the range kernel's two passes
    touches = np.isin(d.bonds.pairs, d.bridge).any(axis=1)
    assert touches[:k].all() and not touches[k:].any()
    # the packing's order interleaves them: index arrays for the subset kernel
    assert isinstance(plain._split[0], np.ndarray) and not np.array_equal(plain._split[0], np.arange(k))
    ka = np.lexsort((d.bonds.pairs[:, 1], d.bonds.pairs[:, 0]))
    kb = np.lexsort((plain.bonds.pairs[:, 1], plain.bonds.pairs[:, 0]))
    assert np.array_equal(d.bonds.pairs[ka], plain.bonds.pairs[kb])
    for name in ("L0", "EA", "EI", "GJ"):
        assert np.array_equal(getattr(d.bonds, name)[ka], getattr(plain.bonds, name)[kb]), name
    assert np.array_equal(d.w_bond[ka], plain.w_bond[kb])
    g = np.random.default_rng(3).standard_normal((d.bridge.size, 3))
    for _ in range(20):
        for eng in (d, plain):
            eng.predict()
            eng.predict_rest()
            eng.correct(g)
    assert np.array_equal(d.state.x, plain.state.x) and np.array_equal(d.state.v, plain.state.v)


def test_uniform_velocity_is_consistent():
    """(a) Both models at 1 m/s along x: residual ~ round-off, velocities stay uniform."""
    scene, e = engines(VELOCITY)
    run = run_local(scene, e, n_steps=50)
    res = max(run.residual)
    d, c = e["dem"], e["cnem"]
    spread = max(np.ptp(d.state.v[:, 0]), np.ptp(c.v[:, 0]))
    transverse = max(np.abs(d.state.v[:, 1:]).max(), np.abs(c.v[:, 1:]).max())
    report(f"uniform velocity: residual {res:.3g} m/s, axial spread {spread:.3g} m/s, transverse {transverse:.3g} m/s")
    assert res < 1e-12
    assert spread < 1e-10 and transverse < 1e-10
    assert abs(d.state.v[:, 0].mean() - 1.0) < 1e-12 and abs(c.v[:, 0].mean() - 1.0) < 1e-12
    E = run.total_energy()
    assert np.max(np.abs(E - E[0])) < 1e-10 * E[0]


def test_tension_step_energy_and_constraint():
    """(b) 1000 N step at the DEM free end, clamped CNEM end: constraint < 1e-8 m/s every step, energy
    balance within 1 % of the external work over ~100 us (the wave crosses the beam ~5 times)."""
    scene, e = engines([])
    run = run_local(scene, e, n_steps=800)
    res = np.array(run.residual)
    E = run.total_energy()
    W = run.series("dem", "energy/external_work") + run.series("cnem", "energy/external_work")
    err = float(np.max(np.abs(E - E[0])))
    report(f"tension: dt = {run.dt:.4g} s, {run.n_steps} steps, Cond(A) = {run.coupler.cond_A:.4g}, max residual "
           f"{res.max():.3g} m/s, energy balance {err:.3g} J against W_max {np.max(np.abs(W)):.4g} J "
           f"({err / np.max(np.abs(W)):.3g}), zone volume lost {run.coupler.volume_lost:.2f}")
    assert np.all(res < 1e-8)
    assert err < 0.01 * np.max(np.abs(W))
    assert np.all(np.isfinite(run.series("dem", "free_end/displacement")))


def test_unstable_local_run_is_reported():
    """dt at 3x the coupled critical step (on purpose): the in-process run stops with the processes'
    blow-up message within its 400 steps instead of returning NaN histories."""
    from common.errors import SolverError

    _, e = engines([])
    dt_crit = min(x.critical_dt() for x in e.values())
    scene, e = engines([f"time.dt={3 * dt_crit}", "time.allow_unstable=true"])
    with pytest.raises(SolverError, match="blow-up detected at step"):
        run_local(scene, e, n_steps=400)


@pytest.mark.integration
def test_coupled_run_over_processes(tmp_path):
    """(c) The same scene over the real processes: exit 0 and the three results files. The DEM packs
    cold (an empty cache): its set-up progress reaches the launcher, which says when the packing ended."""
    exe = Path(sys.executable).parent / "bdcouple"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "common.cli.main"]
    run = tmp_path / "run"
    sets = [a for o in OVERRIDES + ["time.duration=20us"] for a in ("--set", o)]
    out = subprocess.run(cmd + ["run", SCENE, *sets, "--run-dir", str(run), "--no-progress"], capture_output=True,
                         text=True, timeout=180, env={**os.environ, "BDCOUPLE_CACHE": str(tmp_path / "cache")})
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert re.search(r"dem: packing \d+ spheres: done in [\d.]+ s", out.stderr), out.stderr[-3000:]
    assert list((tmp_path / "cache").glob("packing-*.npz")), "the cold packing was not cached"
    for name in ("dem.h5", "cnem.h5", "interface.h5"):
        assert (run / name).exists(), name
    itf = read_results(run / "interface.h5")
    assert itf["attrs"]["status"] == "ok" and itf["attrs"]["dim"] == 3
    assert np.max(itf["residual"]) < 1e-8
    assert itf["multipliers/lambda"].shape[1:] == (itf["attrs"]["n_mediator"], 3)
    # transport.affinity = auto: a 3D run the launcher started gives the DEM's stepping thread a core
    dem = read_results(run / "dem.h5")
    if len(os.sched_getaffinity(0)) >= 2:
        cpus = sorted(os.sched_getaffinity(0))
        assert dem["attrs"]["affinity"] == (f"affinity: stepping thread on CPU {cpus[-1]}, the other threads on "
                                            f"{cpus[:-1]}"), dem["attrs"]["affinity"]
        assert itf["attrs"]["affinity"].startswith(f"affinity: all threads on CPUs {cpus[:-1]}")
    report(f"processes: {itf['attrs']['n_steps']} steps, wall {itf['attrs']['wall_time_s']:.2f} s, "
           f"max residual {np.max(itf['residual']):.3g} m/s")
