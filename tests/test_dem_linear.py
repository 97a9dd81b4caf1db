"""dem_solver.linear against a bonded chain's closed forms: static compliance, axial and torsion modes."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from dem_solver import linear
from dem_solver.state import BondSet, ParticleState

R, DENSITY, E_MU, R_MU, NU_MU = 1e-3, 7800.0, 200e9, 0.7, 0.3


def chain(n: int = 12, kind: str = "step"):
    """n spheres along x at spacing 2 R, neighbours bonded, sphere 0 clamped, the last one loaded."""
    x = np.zeros((n, 3))
    x[:, 0] = 2 * R * np.arange(n)
    st = ParticleState.from_spheres(x, R, DENSITY)
    pairs = np.column_stack([np.arange(n - 1), np.arange(1, n)])
    bonds = BondSet.from_positions(st.x, st.radius, pairs, E_MU, R_MU, NU_MU)
    clamped = np.zeros(n, bool)
    clamped[0] = True
    scene = SimpleNamespace(geometry=SimpleNamespace(length=float(x[-1, 0]), diameter=2 * R),
                            load=SimpleNamespace(kind=kind))
    load_dir = np.array([[1.0, 0.0, 0.0] if kind == "step" else [0.0, 1.0, 0.0]])
    return SimpleNamespace(state=st, bonds=bonds, clamped=clamped, x0=x.copy(), loaded=np.array([n - 1]),
                           load_dir=load_dir, scene=scene)


def fixed_free_chain(k: float, m: float, n: int, j: int = 1) -> float:
    """Mode j (Hz) of n equal masses m joined by springs k, the first spring to a wall: 2 sqrt(k/m) sin((2j-1) pi / (2 (2n+1)))."""
    return 2.0 * math.sqrt(k / m) * math.sin((2 * j - 1) * math.pi / (2 * (2 * n + 1))) / (2 * math.pi)


def test_static_axial_response_of_a_chain():
    b = chain()
    n_springs = b.state.n - 1
    k = b.bonds.EA[0] / (2 * R)
    p = linear.axial_profile(b, window=(0.0, 1.0))
    # springs in series: u = n F / k; the displacement is linear in x from the clamped centre at x = 0
    assert p["u_end"] == pytest.approx(n_springs / k, rel=1e-10)
    assert abs(p["x_clamp"]) < 1e-9 * R and abs(p["end"]) < 1e-9
    assert linear.static_response(b) == pytest.approx(n_springs / k, rel=1e-10)


def test_static_bending_of_a_chain_is_the_cantilever():
    """Euler-Bernoulli beam elements are nodally exact for a tip load: u = F L^3 / (3 EI)."""
    b = chain(kind="transverse")
    L = b.scene.geometry.length
    assert linear.static_response(b) == pytest.approx(L**3 / (3 * b.bonds.EI[0]), rel=1e-9)


def test_axial_and_torsion_modes_of_a_chain():
    b = chain()
    n = b.state.n - 1
    k_ax, k_tor = b.bonds.EA[0] / (2 * R), b.bonds.GJ[0] / (2 * R)
    f_ax = fixed_free_chain(k_ax, b.state.mass[1], n)
    f_tor = fixed_free_chain(k_tor, b.state.inertia[1], n)
    # a straight chain's axial, torsional and bending dofs decouple: the closed forms are exact
    assert linear.fundamental(b, "step", f_ax) == pytest.approx(f_ax, rel=1e-8)
    assert linear.fundamental(b, "torque", f_tor) == pytest.approx(f_tor, rel=1e-8)
    ms = linear.modes(b, k=30)
    axial = max(ms, key=lambda m: m["participation"][0])
    assert np.all((axial["participation"] >= -1e-12) & (axial["participation"] <= 1 + 1e-12))
    # effective-mass fraction of the chain's first mode, phi_i = sin(i theta), theta = pi / (2 n + 1)
    # (8 / pi^2 = 81 % in the continuum limit)
    phi = np.sin(np.arange(1, n + 1) * math.pi / (2 * n + 1))
    assert axial["participation"][0] == pytest.approx(phi.sum() ** 2 / (n * np.sum(phi**2)), rel=1e-8)
    assert axial["participation"][1] < 1e-10 and axial["participation"][3] < 1e-10
