"""Brittle bond failure: the stress of a bond's section, breaking at the analytic load, released energy."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dem_solver import integrator as vv
from dem_solver.bonds import bond_energy_reference
from dem_solver.failure import BondFailure, BreakableBondField, bond_stress_reference
from dem_solver.state import BondSet, ParticleState, quat_from_rotvec, quat_multiply

E_MU, R_MU, NU_MU = 233.3e9, 0.6999, 0.3
R = 0.5e-3
DENSITY = 2200.0 / 0.63


def pair(direction):
    e = np.asarray(direction, float) / np.linalg.norm(direction)
    st = ParticleState.from_spheres(np.array([[0.0, 0.0, 0.0], 2 * R * e]), R, DENSITY)
    return st, BondSet.from_positions(st.x, st.radius, np.array([[0, 1]]), E_MU, R_MU, NU_MU), e


def field_of(bonds, strength, mode="normal", n=2):
    return BreakableBondField(bonds, n, BondFailure(np.full(bonds.m, strength), mode))


def first_breaking(field, states):
    """Index of the first configuration (x, q) of the sequence at which the bond breaks."""
    f, t = np.zeros((field.n, 3)), np.zeros((field.n, 3))
    for k, (x, q) in enumerate(states):
        field.add_forces(x, q, range(0, field.bonds.m), f, t)
        if field.failure.count:
            return k
    return None


def test_axial_failure_at_the_analytic_strain():
    """sigma = E_mu (L - L0) / L0: the bond breaks at the first stretch past sigma_t L0 / E_mu."""
    rng = np.random.default_rng(1)
    st, b, e = pair(rng.normal(size=3))
    sigma_t = 50e6
    d_c = sigma_t * b.L0[0] / E_MU
    steps = (np.arange(400) + 0.5) * d_c / 200        # increments of d_c / 200, none on d_c
    seq = [(st.x + np.outer([0.0, 1.0], d * e), st.q) for d in steps]
    k = first_breaking(field_of(b, sigma_t), seq)
    assert k is not None and steps[k - 1] <= d_c < steps[k]


def test_bending_failure_at_the_analytic_rotation():
    """End j turned by theta about a normal to the chord: end moments 2 EI theta / L and 4 EI theta / L,
    sigma = 4 E_mu r_b theta / L; it breaks at theta_c = sigma_t L / (4 E_mu r_b)."""
    rng = np.random.default_rng(2)
    st, b, e = pair(rng.normal(size=3))
    axis = np.cross(e, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    sigma_t = 80e6
    th_c = sigma_t * b.L0[0] / (4.0 * E_MU * b.r_b[0])
    thetas = (np.arange(400) + 0.5) * th_c / 200
    seq = []
    for th in thetas:
        q = st.q.copy()
        q[1] = quat_multiply(quat_from_rotvec(th * axis), q[1])
        seq.append((st.x, q))
    k = first_breaking(field_of(b, sigma_t), seq)
    assert k is not None and thetas[k - 1] <= th_c < thetas[k]


def test_combined_stress_is_the_sum_of_the_axial_and_bending_peaks():
    """Stretch d and end rotation theta together: sigma = E_mu d / L0 + 4 E_mu r_b theta / L (L = L0 + d);
    the exact rotation of the end direction relative to the chord is theta here (the chord does not turn)."""
    rng = np.random.default_rng(3)
    st, b, e = pair(rng.normal(size=3))
    axis = np.cross(e, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    d, th = 1e-4 * b.L0[0], 2e-4
    x = st.x + np.outer([0.0, 1.0], d * e)
    q = st.q.copy()
    q[1] = quat_multiply(quat_from_rotvec(th * axis), q[1])
    L = b.L0[0] + d
    expected = E_MU * d / b.L0[0] + 4.0 * E_MU * b.r_b[0] * th / L
    field = field_of(b, 1e12)
    # 1e-12: the formula and the kernel differ only by round-off (the end rotation's atan2 is exact)
    assert field.stress(x, q)[0] == pytest.approx(expected, rel=1e-12)
    assert bond_stress_reference(x, q, b)[0] == pytest.approx(expected, rel=1e-12)
    # compression alone: the axial part, negative (1e-10: the moved chord's direction is off d0 by
    # round-off, ~1e-16 rad, whose bending stress 4 E_mu r_b th / L is ~1e-4 Pa of the 2.3e7)
    xc = st.x - np.outer([0.0, 1.0], d * e)
    assert field.stress(xc, st.q)[0] == pytest.approx(-E_MU * d / b.L0[0], rel=1e-10)


def cluster(rng, shape=(4, 3, 3), jitter=0.05):
    a = 2.0 * R
    g = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(-1, 3) * a
    x = g + rng.uniform(-jitter, jitter, g.shape) * a
    pairs = np.array(sorted(cKDTree(x).query_pairs(1.5 * a)), dtype=np.int64)
    st = ParticleState.from_spheres(x, R * (1 + rng.uniform(-0.05, 0.05, len(x))), DENSITY)
    st.q[:] = quat_from_rotvec(rng.normal(size=(len(x), 3)))
    return st, BondSet.from_positions(st.x, st.radius, pairs, E_MU, R_MU, NU_MU, q=st.q)


@pytest.mark.parametrize("mode", ["normal", "von_mises"])
def test_kernel_stress_matches_the_reference(mode):
    rng = np.random.default_rng(4)
    st, b = cluster(rng)
    x = st.x + rng.normal(size=st.x.shape) * 1e-3 * 2 * R
    q = quat_multiply(quat_from_rotvec(rng.normal(size=st.x.shape) * 1e-3), st.q)
    got = field_of(b, 1e12, mode, n=st.n).stress(x, q)
    ref = bond_stress_reference(x, q, b, mode)
    # round-off of the same formulas summed in another order: 1e-12 of the largest stress
    assert np.abs(got - ref).max() < 1e-12 * np.abs(ref).max()


def broken_set(b, n, x, q, strength, mode="normal", vol=None):
    """The bonds one pass of the kernel breaks at x, q with per-bond strengths (a fresh field); the
    pass that also writes the energies (another kernel for ``normal``) must break the same, in the
    same order, with the same forces and released energy to the bit."""
    runs = []
    for energy in (None, np.empty(b.m)):
        field = BreakableBondField(b, n, BondFailure(strength, mode, volume=vol))
        f, t = np.zeros((n, 3)), np.zeros((n, 3))
        field.begin_pass()
        field.add_forces(x, q, range(0, b.m), f, t, energy=energy)
        field.end_pass(x, q)
        runs.append((field.failure.broken[:field.failure.count].copy(), f, t, field.failure.released_energy))
    (b1, f1, t1, r1), (b2, f2, t2, r2) = runs
    assert np.array_equal(b1, b2) and np.array_equal(f1, f2) and np.array_equal(t1, t2) and r1 == r2
    return set(b1.tolist())


@pytest.mark.parametrize("load", ["random", "stretch"])
def test_normal_filter_keeps_the_stress_decisions(load):
    """The kernel checks the normal stress by a filter in the forces' own terms (fa + kb g sqrt(m2) against
    (1 - 1e-9) sigma_t A, squared: no division, no square root) and the section stress only past it, so
    its decisions are the stress's own to the last bit: a bond at exactly its stress holds, one a single
    ulp weaker breaks. Both branches of the filter: random motions (bending decides, d > 0) and a pure
    stretch (the axial force alone exceeds, d < 0). Against the plain-Python reference the decisions
    agree at strengths 1e-12 off its stress (the round-off between the two: ~1e-15)."""
    rng = np.random.default_rng(11)
    st, b = cluster(rng)
    if load == "random":
        x = st.x + rng.normal(size=st.x.shape) * 1e-3 * 2 * R
        q = quat_multiply(quat_from_rotvec(rng.normal(size=st.x.shape) * 1e-3), st.q)
    else:
        x = st.x.mean(axis=0) + (1.0 + 1e-3) * (st.x - st.x.mean(axis=0))
        q = st.q
    sig = field_of(b, 1e12, n=st.n).stress(x, q)
    pos = sig > 0
    assert pos.sum() >= b.m // 3                   # enough bonds at stake (all of them for the stretch)
    if load == "stretch":
        # the bending part is round-off: the axial term decides
        assert np.all(np.abs(sig / (E_MU * ((np.linalg.norm(x[b.pairs[:, 1]] - x[b.pairs[:, 0]], axis=1)
                                                - b.L0) / b.L0)) - 1.0) < 1e-9)
    never = np.full(b.m, 1e12)
    at = np.where(pos, sig, never)
    assert broken_set(b, st.n, x, q, at) == set()
    ulp_below = np.where(pos, np.nextafter(sig, -np.inf), never)
    assert broken_set(b, st.n, x, q, ulp_below) == set(np.flatnonzero(pos).tolist())
    ref = bond_stress_reference(x, q, b)
    for fac, expect in ((1.0 - 1e-12, pos), (1.0 + 1e-12, np.zeros(b.m, bool))):
        assert broken_set(b, st.n, x, q, np.where(pos, fac * ref, never)) == set(np.flatnonzero(expect).tolist())
    # mixed strengths: each bond as its own stress decides
    mixed = np.where(pos, sig * rng.choice([1.0 - 1e-10, 1.0 + 1e-10], b.m), never)
    assert broken_set(b, st.n, x, q, mixed) == set(np.flatnonzero(sig > mixed).tolist())


def test_hydrostatic_filter_keeps_the_stress_decisions():
    """The particles' filter (virial against (1 - 1e-9) 6 V times their weakest bond's strength, no
    division) passes every particle the hydrostatic stress could break: one stretched bond (each
    particle's virial a single term, so the reference's stress is the kernel's to the bit) holds at
    a strength equal to that stress and breaks at one a single ulp below."""
    rng = np.random.default_rng(12)
    st, b, e = pair(rng.normal(size=3))
    vol = np.full(2, 4.0 / 3.0 * np.pi * R**3 / 0.63)
    x = st.x + np.outer([0.0, 1.0], 1e-4 * b.L0[0] * e)
    sh = BreakableBondField(b, 2, BondFailure(np.ones(1), "hydrostatic", volume=vol)).stress(x, st.q)
    assert sh[0] == sh[1] > 0
    assert broken_set(b, 2, x, st.q, np.full(1, sh[0]), "hydrostatic", vol) == set()
    assert broken_set(b, 2, x, st.q, np.full(1, np.nextafter(sh[0], 0.0)), "hydrostatic", vol) == {0}


def test_broken_bonds_carry_no_force_and_book_their_energy():
    """Strengths between the bonds' stresses: exactly the bonds above break, the forces are those of
    the others, and the released energy is the broken bonds' energy at that configuration."""
    rng = np.random.default_rng(5)
    st, b = cluster(rng)
    x = st.x + rng.normal(size=st.x.shape) * 2e-3 * 2 * R
    q = quat_multiply(quat_from_rotvec(rng.normal(size=st.x.shape) * 2e-3), st.q)
    sig = bond_stress_reference(x, q, b)
    strength = np.quantile(sig, 0.7)
    field = field_of(b, strength, n=st.n)
    f, t = np.zeros((st.n, 3)), np.zeros((st.n, 3))
    u = np.empty(b.m)
    field.add_forces(x, q, range(0, b.m), f, t, energy=u)
    dead = sig > strength
    assert field.failure.count == dead.sum() and set(field.failure.broken[:field.failure.count]) == set(
        np.flatnonzero(dead))
    u_ref = bond_energy_reference(x, q, b)
    assert field.failure.released_energy == pytest.approx(u_ref[dead].sum(), rel=1e-12)
    assert np.all(u[dead] == 0.0) and np.allclose(u[~dead], u_ref[~dead], rtol=1e-12)
    # a breaking bond acts through this step; removed, the forces are those of the survivors
    full, _ = vv.BondForceField(b, st.n).forces(x, q)
    assert np.allclose(f, full, rtol=0, atol=1e-12 * np.abs(full).max())
    field.remove_broken_forces(x, q, f, t, None, None)
    keep = BondSet(b.pairs[~dead], b.L0[~dead], b.d0[~dead], b.m0[~dead], b.E_mu[~dead], b.nu_mu[~dead],
                   b.r_b[~dead], b.A[~dead], b.I[~dead], b.J[~dead])
    f2, t2 = vv.BondForceField(keep, st.n).forces(x, q)
    assert np.allclose(f, f2, rtol=0, atol=1e-12 * np.abs(f2).max())
    assert np.allclose(t, t2, rtol=0, atol=1e-12 * np.abs(t2).max())
    # broken for good: unloading does not heal them, and they act no more
    f.fill(0.0)
    t.fill(0.0)
    field.add_forces(st.x, st.q, range(0, b.m), f, t)
    assert field.failure.count == dead.sum() and np.abs(f).max() < 1e-12 * np.abs(f2).max()


def test_energy_budget_of_a_breaking_cluster():
    """A bonded block pulled apart by opposite velocities of its two halves: kinetic + elastic +
    released energy stays the initial kinetic energy (no load works on it) while bonds break.
    1e-4: velocity Verlet's O(dt^2) energy fluctuation at dt = 0.05 dt_crit (measured 1.7e-5 with 33
    of 285 bonds broken, 2.6 % of the energy released); a bond removed before its step's last
    half-kick instead would leave an O(dt) error per break (4.6e-3 here)."""
    rng = np.random.default_rng(6)
    st, b = cluster(rng, shape=(6, 3, 3), jitter=0.02)
    v0 = 2.0                                       # m/s, enough to break bonds of sigma_t = 20 MPa
    st.v[:, 0] = np.where(st.x[:, 0] > st.x[:, 0].mean(), v0, -v0)
    failure = BondFailure(np.full(b.m, 20e6))
    dt = 0.05 * vv.critical_time_step(st, b)
    dyn = vv.init(st, b, failure=failure)
    e0 = st.kinetic_energy()
    worst = 0.0
    for _ in range(1500):
        vv.step(st, dyn, dt)
        e = st.kinetic_energy() + dyn.elastic_energy(st) + failure.released_energy
        worst = max(worst, abs(e / e0 - 1.0))
    assert failure.count > 0 and failure.released_energy > 0
    assert worst < 1e-4


def test_bad_failure_settings_are_refused():
    with pytest.raises(ValueError, match="mode"):
        BondFailure(np.ones(3), "tresca")
    with pytest.raises(ValueError, match="positive"):
        BondFailure(np.array([1.0, 0.0]))
    st, b, _ = pair([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="strengths"):
        BreakableBondField(b, 2, BondFailure(np.ones(3)))
    with pytest.raises(ValueError, match="serial"):
        vv.init(st, b, failure=BondFailure(np.ones(1)), parallel=True)


def test_hydrostatic_failure_of_a_stretched_pair():
    """Two particles, one bond stretched by d: each particle's hydrostatic stress is N L / (6 V)
    (N = EA d / L0, L = L0 + d); both lose the bond at the first stretch past that strength."""
    rng = np.random.default_rng(7)
    st, b, e = pair(rng.normal(size=3))
    vol = np.full(2, 4.0 / 3.0 * np.pi * R**3 / 0.63)
    sigma_t = 30e6
    EA, L0 = b.EA[0], b.L0[0]
    # N L / (6 V) = sigma_t: EA d (L0 + d) / L0 = 6 V sigma_t, a quadratic in d
    d_c = (-L0 + np.sqrt(L0**2 + 4 * L0 * 6 * vol[0] * sigma_t / EA)) / 2
    steps = (np.arange(400) + 0.5) * d_c / 200
    field = BreakableBondField(b, 2, BondFailure(np.full(1, sigma_t), "hydrostatic", volume=vol))
    assert field.stress(st.x + np.outer([0, 1], d_c * e), st.q) == pytest.approx([sigma_t] * 2, rel=1e-12)
    f, t = np.zeros((2, 3)), np.zeros((2, 3))
    for k, d in enumerate(steps):
        field.begin_pass()
        x = st.x + np.outer([0.0, 1.0], d * e)
        field.add_forces(x, st.q, range(0, 1), f, t)
        field.end_pass(x, st.q)
        if field.failure.count:
            break
    assert steps[k - 1] <= d_c < steps[k]
    # compression never breaks it: the hydrostatic stress is negative
    field2 = BreakableBondField(b, 2, BondFailure(np.full(1, sigma_t), "hydrostatic", volume=vol))
    field2.begin_pass()
    xc = st.x - np.outer([0.0, 1.0], 10 * d_c * e)
    field2.add_forces(xc, st.q, range(0, 1), f, t)
    field2.end_pass(xc, st.q)
    assert field2.failure.count == 0


def test_hydrostatic_energy_budget_of_a_breaking_cluster():
    """The torn block of the bond criterion's budget test, with the particle criterion (1e-4 likewise)."""
    rng = np.random.default_rng(6)
    st, b = cluster(rng, shape=(6, 3, 3), jitter=0.02)
    st.v[:, 0] = np.where(st.x[:, 0] > st.x[:, 0].mean(), 2.0, -2.0)
    vol = 4.0 / 3.0 * np.pi * st.radius**3 / 0.63
    failure = BondFailure(np.full(b.m, 5e6), "hydrostatic", volume=vol)
    dt = 0.05 * vv.critical_time_step(st, b)
    dyn = vv.init(st, b, failure=failure)
    e0 = st.kinetic_energy()
    worst = 0.0
    for _ in range(1500):
        vv.step(st, dyn, dt)
        worst = max(worst, abs((st.kinetic_energy() + dyn.elastic_energy(st) + failure.released_energy) / e0 - 1))
    assert failure.count > 0 and worst < 1e-4
