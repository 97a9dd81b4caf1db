"""Contacts between unbonded spheres (dem_solver.contacts): Hertz's law, Mindlin friction, energy and
momentum in collisions, the Verlet neighbour list against brute force, the kernels against their
plain-Python references."""
from __future__ import annotations

import math

import numpy as np
import pytest

from dem_solver import bonds as bd
from dem_solver.contacts import (ContactField, ContactMaterial, carry_history, carry_history_reference,
                                 contact_energy, contact_energy_reference, contact_forces, contact_forces_reference,
                                 contact_resultants, filter_pairs, filter_pairs_reference, neighbour_pairs_reference,
                                 pair_incidence, scatter_contacts)

SILICA = dict(E=72.5e9, nu=0.17)
RHO = 2200.0


def _hertz(E1, nu1, E2, nu2, R1, R2, delta):
    Es = 1.0 / ((1 - nu1**2) / E1 + (1 - nu2**2) / E2)
    Rs = 1.0 / (1.0 / R1 + 1.0 / R2)
    return 4.0 / 3.0 * Es * math.sqrt(Rs) * delta**1.5, Es, Rs


def _pair(R1, R2, delta, direction=(0.3, -0.5, 0.8)):
    e = np.asarray(direction, float) / np.linalg.norm(direction)
    x = np.array([[1e-3, -2e-3, 0.5e-3], [0.0, 0.0, 0.0]])
    x[1] = x[0] + (R1 + R2 - delta) * e
    return x, e


def _zeros(n):
    return np.zeros((n, 3)), np.zeros((n, 3))


# ---------------------------------------------------------------------- Hertz's law
@pytest.mark.parametrize("parallel", [False, True])
def test_two_spheres_follow_hertz_force_overlap_law(parallel):
    R1, R2 = 1.0e-4, 1.7e-4
    E, nu = np.array([72.5e9, 210e9]), np.array([0.17, 0.3])
    mat = ContactMaterial(E=E, nu=nu)
    for rel in (1e-6, 1e-4, 1e-3, 1e-2, 5e-2):
        delta = rel * R1
        x, e = _pair(R1, R2, delta)
        cf = ContactField(np.array([R1, R2]), mat, parallel=parallel)
        f, t = _zeros(2)
        assert cf.add_forces(x, *_zeros(2), f, t, 1e-9) == 1
        F, _, _ = _hertz(E[0], nu[0], E[1], nu[1], R1, R2, delta)
        # the overlap R1 + R2 - |x_j - x_i| is rounded at ~1e-16 |x| / delta relative (~1e-8 at delta = 1e-6 R)
        np.testing.assert_allclose(f[1] @ e, F, rtol=1e-6)
        np.testing.assert_allclose(f[1], F * e, rtol=0, atol=1e-6 * F)     # along the centre line, j pushed away
        np.testing.assert_array_equal(f[0], -f[1])                          # action = reaction
        np.testing.assert_array_equal(t, 0.0)                               # frictionless: no torque
    # separated: no force
    x, _ = _pair(R1, R2, -1e-3 * R1)
    f, t = _zeros(2)
    assert ContactField(np.array([R1, R2]), mat).add_forces(x, *_zeros(2), f, t, 1e-9) == 0
    assert not f.any()


def test_energy_gradient_is_the_force():
    rng = np.random.default_rng(11)
    n = 40
    radius = rng.uniform(0.8e-4, 1.2e-4, n)
    x = rng.uniform(0.0, 6e-4, (n, 3))
    cf = ContactField(radius, ContactMaterial(**SILICA))
    f, t = _zeros(n)
    nc = cf.add_forces(x, *_zeros(n), f, t, 1e-9)
    assert nc >= 15                                             # many overlaps of many sizes
    # central differences, h = 1e-9 m (1e-5 R): truncation ~ (h/delta)^2 U''' small for delta >~ 1e-7 m,
    # round-off ~ 1e-16 U / h; checked on the particles with a contact
    h = 1e-9
    touched = np.flatnonzero(np.linalg.norm(f, axis=1) > 0)
    assert len(touched) >= 15
    for p in touched[:12]:
        for a in range(3):
            xp, xm = x.copy(), x.copy()
            xp[p, a] += h
            xm[p, a] -= h
            grad = (cf.energy(xp) - cf.energy(xm)) / (2 * h)
            assert abs(-grad - f[p, a]) <= 1e-5 * np.abs(f[p]).max() + 1e-12, (p, a)


# ---------------------------------------------------------------------- collisions
def _verlet(cf, x, v, w, m, inertia, dt, steps, record=None):
    """Velocity Verlet: half-kick, drift, contact forces at mid-step velocities, half-kick."""
    n = len(x)
    f, t = _zeros(n)
    cf.add_forces(x, v, w, f, t, 0.0)
    for _ in range(steps):
        v += 0.5 * dt * f / m[:, None]
        w += 0.5 * dt * t / inertia[:, None]
        x += dt * v
        f[:] = 0.0
        t[:] = 0.0
        cf.add_forces(x, v, w, f, t, dt)
        v += 0.5 * dt * f / m[:, None]
        w += 0.5 * dt * t / inertia[:, None]
        if record is not None:
            record(x, v, w)


def _spheres(R):
    m = RHO * 4.0 / 3.0 * np.pi * R**3
    return m, 0.4 * m * R**2


def _contact_time(m, R, v):
    """Hertz's contact duration 2.87 (m*^2 / (R* E*^2 v))^(1/5) (Johnson, Contact Mechanics, 11.2)."""
    _, Es, Rs = _hertz(SILICA["E"], SILICA["nu"], SILICA["E"], SILICA["nu"], R[0], R[1], 1.0)
    ms = m[0] * m[1] / (m[0] + m[1])
    return 2.87 * (ms**2 / (Rs * Es**2 * v)) ** 0.2


def test_head_on_elastic_collision_conserves_energy():
    R = np.array([1.0e-4, 1.5e-4])
    m, inertia = _spheres(R)
    vrel = 2.0
    tc = _contact_time(m, R, vrel)
    dt = tc / 400
    x = np.array([[0.0, 0.0, 0.0], [R.sum() + 20 * dt * vrel, 0.0, 0.0]])
    v = np.array([[vrel * m[1] / m.sum(), 0, 0], [-vrel * m[0] / m.sum(), 0, 0]])   # centre of mass at rest
    w = np.zeros((2, 3))
    cf = ContactField(R, ContactMaterial(**SILICA))
    e0 = 0.5 * np.sum(m * np.sum(v**2, axis=1))
    err, umax = [], [0.0]

    def rec(x, v, w):
        u = cf.energy(x)
        umax[0] = max(umax[0], u)
        err.append(abs(0.5 * np.sum(m * np.sum(v**2, axis=1)) + u - e0))

    _verlet(cf, x, v, w, m, inertia, dt, int(1.6 * tc / dt) + 40, rec)
    assert umax[0] > 0.9 * e0                       # the collision stored nearly all the energy elastically
    assert cf.n_contacts == 0 and x[1, 0] - x[0, 0] > R.sum()   # and is over
    # velocity Verlet's energy error is O((omega dt)^2) ~ (pi / 400)^2 of the stored energy at the
    # peak and returns near zero after separation; 1e-4 of the energy is the goal
    assert max(err) < 1e-4 * e0
    e = (v[1, 0] - v[0, 0]) / vrel                  # separation speed / approach speed
    assert abs(e - 1.0) < 1e-4                      # restitution 1: no damping
    np.testing.assert_allclose(v[:, 1:], 0.0, atol=0)                     # head-on: stays on the line


def test_oblique_collision_with_friction_conserves_momenta():
    # serial kernel: the parallel one computes the same per-pair resultants (test_force_kernels_equal_python_reference)
    # and costs a thread launch per step
    R = np.array([1.0e-4, 1.3e-4])
    m, inertia = _spheres(R)
    vrel = 1.0
    tc = _contact_time(m, R, vrel)
    dt = tc / 300
    b = 0.4 * R.sum()                               # impact parameter
    x = np.array([[0.0, 0.0, 0.0], [math.sqrt(R.sum() ** 2 - b**2) + 20 * dt * vrel, b, 0.2 * b]])
    v = np.array([[0.3, 0.1, -0.2], [0.3 - vrel, 0.1, -0.2]])
    w = np.array([[0.0, 0.0, 3e3], [1e3, -2e3, 0.0]])
    cf = ContactField(R, ContactMaterial(**SILICA, friction=0.3))
    w0 = w.copy()

    def momenta(x, v, w):
        return (np.sum(m[:, None] * v, axis=0),
                np.sum(m[:, None] * np.cross(x, v), axis=0) + np.sum(inertia[:, None] * w, axis=0))

    p0, L0 = momenta(x, v, w)
    p_scale = np.sum(m * np.linalg.norm(v, axis=1))
    L_scale = np.sum(m * np.linalg.norm(x, axis=1) * np.linalg.norm(v, axis=1)
                     + inertia * np.linalg.norm(w, axis=1))
    worst = [0.0, 0.0]
    slid = [0]
    spin = [0.0]

    def rec(x, v, w):
        p, L = momenta(x, v, w)
        worst[0] = max(worst[0], np.abs(p - p0).max() / p_scale)
        worst[1] = max(worst[1], np.abs(L - L0).max() / L_scale)
        if cf.n_contacts:
            d = x[1] - x[0]
            nv = d / np.linalg.norm(d)
            f, t = _zeros(2)
            # the tangential force never exceeds mu F_n (checked on the stored history, dt = 0)
            fr, _, _, _ = contact_forces_reference(x, v, w, R, cf.material, cf.pairs, cf.xi, 0.0)
            fn = fr[1] @ nv
            ft = np.linalg.norm(fr[1] - fn * nv)
            assert ft <= 0.3 * fn * (1 + 1e-12)
            slid[0] += ft > 0.3 * fn * (1 - 1e-9)
            spin[0] = max(spin[0], np.abs(w - w0).max())

    _verlet(cf, x, v, w, m, inertia, dt, int(3 * tc / dt), rec)
    assert cf.n_contacts == 0                       # the collision is over
    # friction acted on the spins (the stuck contact's tangential spring gives much of it back later)
    assert spin[0] > 0.1 * np.abs(w0).max()
    assert slid[0] > 0                              # and the contact slid for part of it
    # velocity Verlet conserves both momenta exactly when every pair's forces and torques have zero
    # resultant and zero moment (they do, lever arms a_i + a_j = d): ~1e-16 per step over ~500 steps
    assert worst[0] < 1e-13
    assert worst[1] < 1e-13


def test_mindlin_stick_stiffness_and_coulomb_cap():
    R1, R2, delta = 1.0e-4, 1.2e-4, 1e-7
    x, e = _pair(R1, R2, delta, direction=(1.0, 0.0, 0.0))
    mat = ContactMaterial(**SILICA, friction=0.4)
    Fn, Es, Rs = _hertz(SILICA["E"], SILICA["nu"], SILICA["E"], SILICA["nu"], R1, R2, delta)
    G = SILICA["E"] / (2 * (1 + SILICA["nu"]))
    kt = 8.0 / (2 * (2 - SILICA["nu"]) / G) * math.sqrt(Rs * delta)
    dt = 1e-9
    for vt, stick in ((1e-3, True), (1e3, False)):
        cf = ContactField(np.array([R1, R2]), mat)
        v = np.array([[0.0, 0.0, 0.0], [0.0, vt, 0.0]])
        f, t = _zeros(2)
        cf.add_forces(x, v, np.zeros((2, 3)), f, t, dt)
        # delta from positions ~1e-3 m is rounded at ~1e-12 relative: 1e-9 against the analytic values
        np.testing.assert_allclose(f[1, 0], Fn, rtol=1e-9)
        if stick:
            assert kt * vt * dt < 0.4 * Fn
            np.testing.assert_allclose(f[1, 1], -kt * vt * dt, rtol=1e-9)
        else:
            assert kt * vt * dt > 0.4 * Fn
            np.testing.assert_allclose(f[1, 1], -0.4 * f[1, 0], rtol=1e-14)   # the cap, to round-off
        assert f[1, 2] == 0.0
        # torque of the tangential force at the contact point, arm R2 - delta/2 from j on the -x side
        np.testing.assert_allclose(t[1], [0.0, 0.0, -(R2 - delta / 2) * f[1, 1]], rtol=1e-14, atol=0)
        np.testing.assert_allclose(t[0], [0.0, 0.0, -(R1 - delta / 2) * f[1, 1]], rtol=1e-14, atol=0)
        np.testing.assert_allclose(cf.energies()[1], 0.5 * f[1, 1] ** 2 / kt, rtol=1e-12)


# ---------------------------------------------------------------------- neighbour list
def _cloud(n=500, seed=3):
    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.5e-4, 1.5e-4, n)                      # polydisperse, 3:1
    L = (np.sum(4 / 3 * np.pi * radius**3) / 0.35) ** (1 / 3)    # compactness 0.35: many near pairs
    x = rng.uniform(0.0, L, (n, 3))
    return rng, x, radius


def _as_set(p):
    return {tuple(r) for r in np.asarray(p).tolist()}


def test_neighbour_list_equals_brute_force_and_rebuilds_exactly_when_needed():
    rng, x, radius = _cloud()
    n = len(x)
    near = neighbour_pairs_reference(x, radius, 0.0)             # the overlapping pairs
    bonded = near[rng.random(len(near)) < 0.5]                   # half of them bonded
    skin = 0.3e-4
    cf = ContactField(radius, ContactMaterial(**SILICA), skin=skin, bonded=bonded)
    assert cf.update(x) and cf.rebuilds == 1
    ref = neighbour_pairs_reference(x, radius, skin, bonded)
    assert len(ref) > 300
    np.testing.assert_array_equal(cf.pairs, ref)                 # the same pairs, sorted by (i, j)
    assert not (_as_set(cf.pairs) & _as_set(np.sort(bonded, axis=1)))
    # random moves all below half the skin: no rebuild, and every pair that overlaps now is listed
    x_build = x.copy()
    for _ in range(3):
        d = rng.normal(size=(n, 3))
        d *= (0.998 * skin / 2 * rng.random(n) / np.linalg.norm(d, axis=1))[:, None]
        x = x_build + d
        assert not cf.update(x) and cf.rebuilds == 1
        now = _as_set(neighbour_pairs_reference(x, radius, 0.0, bonded))
        assert now <= _as_set(cf.pairs)
    # one particle just past half the skin: rebuilt, equal to brute force at the new positions
    x = x_build.copy()
    x[17] += np.array([0.0, 1.002 * skin / 2, 0.0])
    assert cf.needs_rebuild(x)
    x[17] = x_build[17] + np.array([0.0, 0.998 * skin / 2, 0.0])
    assert not cf.needs_rebuild(x)
    d = rng.normal(size=(n, 3))
    d *= (1.5 * skin * rng.random(n) / np.linalg.norm(d, axis=1))[:, None]
    x = x_build + d
    assert cf.update(x) and cf.rebuilds == 2
    np.testing.assert_array_equal(cf.pairs, neighbour_pairs_reference(x, radius, skin, bonded))


def test_set_bonded_updates_the_list_like_a_rebuild():
    rng, x, radius = _cloud(300, seed=8)
    near = neighbour_pairs_reference(x, radius, 0.0)
    bonded = near[rng.random(len(near)) < 0.7]
    skin = 0.3e-4
    mat = ContactMaterial(**SILICA, friction=0.5)
    cf = ContactField(radius, mat, skin=skin, bonded=bonded)
    n = len(x)
    f, t = _zeros(n)
    v = rng.normal(size=(n, 3))
    cf.add_forces(x, v, np.zeros((n, 3)), f, t, 1e-8)            # some tangential histories
    hist = {tuple(p): cf.xi[k].copy() for k, p in enumerate(cf.pairs.tolist()) if cf.xi[k].any()}
    assert len(hist) > 10
    alive = rng.random(len(bonded)) < 0.6                        # 40 % of the bonds break
    cf.set_bonded(bonded[alive])
    assert cf.rebuilds == 1                                      # no rebuild
    np.testing.assert_array_equal(cf.pairs, neighbour_pairs_reference(x, radius, skin, bonded[alive]))
    for k, p in enumerate(cf.pairs.tolist()):                   # histories kept, freed pairs start at zero
        np.testing.assert_array_equal(cf.xi[k], hist.get(tuple(p), np.zeros(3)))
    # bonding pairs again (new bonds, in either order) takes them out
    cf.set_bonded(bonded[:, ::-1])
    np.testing.assert_array_equal(cf.pairs, neighbour_pairs_reference(x, radius, skin, bonded))
    # and a later rebuild agrees
    cf.rebuild(x)
    np.testing.assert_array_equal(cf.pairs, neighbour_pairs_reference(x, radius, skin, bonded))
    # release (bonds that just broke), in two batches, one pair twice and one never bonded: as set_bonded
    broken = np.flatnonzero(~alive)
    assert cf.release(bonded[broken[:10]][:, ::-1]) == 10
    assert cf.release(np.concatenate([bonded[broken[5:]], [[0, 1]] if [0, 1] not in bonded.tolist() else []]
                                     ).astype(np.int64)) == len(broken) - 10
    assert cf.rebuilds == 2
    np.testing.assert_array_equal(cf.pairs, neighbour_pairs_reference(x, radius, skin, bonded[alive]))
    cf.set_bonded(bonded[alive])                                 # consistent with the released state: no change
    np.testing.assert_array_equal(cf.pairs, neighbour_pairs_reference(x, radius, skin, bonded[alive]))
    cf.rebuild(x)
    np.testing.assert_array_equal(cf.pairs, neighbour_pairs_reference(x, radius, skin, bonded[alive]))


# ---------------------------------------------------------------------- kernels against references
def _small_case(friction, seed=5, n=30):
    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.7e-4, 1.3e-4, n)
    x = rng.uniform(0.0, 4e-4, (n, 3))
    pairs = neighbour_pairs_reference(x, radius, 0.2e-4)
    E = rng.uniform(50e9, 200e9, n)
    nu = rng.uniform(0.1, 0.35, n)
    mat = ContactMaterial(E=E, nu=nu, friction=friction)
    v = rng.normal(size=(n, 3))
    w = 1e4 * rng.normal(size=(n, 3))
    xi = 1e-8 * rng.normal(size=(len(pairs), 3))                 # histories, not yet tangent: projected
    return x, v, w, radius, mat, pairs, xi


@pytest.mark.parametrize("friction", [None, 0.5])
def test_force_kernels_equal_python_reference(friction):
    x, v, w, radius, mat, pairs, xi = _small_case(friction)
    n = len(x)
    c_e, c_g = mat.compliances(n)
    dt = 1e-8
    fr, tr, xir, ncr = contact_forces_reference(x, v, w, radius, mat, pairs, xi, dt)
    assert ncr >= 10
    fs = friction is not None
    f, t = _zeros(n)
    xs = xi.copy()
    nc = contact_forces(x, v, w, radius, c_e, c_g, pairs, xs, fs and friction or 0.0, fs, dt, f, t)
    fp, tp = np.zeros((len(pairs), 3)), np.zeros((len(pairs), 2, 3))
    xp = xi.copy()
    ncp = contact_resultants(x, v, w, radius, c_e, c_g, pairs, xp, fs and friction or 0.0, fs, dt, fp, tp)
    inc = (np.empty(n + 1, np.int64), np.empty(2 * len(pairs), np.int64), np.empty(2 * len(pairs), np.int64))
    pair_incidence(pairs, n, *inc)
    f2, t2 = _zeros(n)
    scatter_contacts(*inc, fp, tp, fs, f2, t2)
    assert nc == ncp == ncr
    # the same formulas in another operation order: round-off of a few tens of operations
    for a, ref in ((f, fr), (f2, fr), (t, tr), (t2, tr)):
        np.testing.assert_allclose(a, ref, rtol=0, atol=1e-12 * max(np.abs(ref).max(), 1e-300))
    if fs:
        assert np.abs(tr).max() > 0
        for a in (xs, xp):
            np.testing.assert_allclose(a, xir, rtol=0, atol=1e-12 * np.abs(xir).max())
    out = np.zeros(2)
    contact_energy(x, radius, c_e, c_g, pairs, xs if fs else xi, fs, out)
    un, ut = contact_energy_reference(x, radius, mat, pairs, xir if fs else xi)
    np.testing.assert_allclose(out, [un, ut], rtol=1e-12, atol=0)


def test_list_kernels_equal_python_reference():
    rng = np.random.default_rng(21)
    n = 40
    cand = np.array([(i, j) for i in range(n) for j in rng.permutation(np.arange(i + 1, n))[:5]],
                    np.int64).reshape(-1, 2)
    bonded = cand[rng.random(len(cand)) < 0.3][:, ::-1]          # either orientation
    keys = np.unique(np.sort(bonded, axis=1) @ np.array([n, 1]))
    a, b = keys // n, keys % n
    ends, other = np.concatenate([a, b]), np.concatenate([b, a])
    order = np.argsort(ends, kind="stable")
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(ends, minlength=n), out=ptr[1:])
    out = np.empty_like(cand)
    k = filter_pairs(cand, len(cand), ptr, np.ascontiguousarray(other[order]), out)
    np.testing.assert_array_equal(out[:k], filter_pairs_reference(cand, bonded))
    # incidence: the counting sort gives bonds.incidence's lexsort order
    pairs = out[:k]
    inc = (np.empty(n + 1, np.int64), np.empty(2 * k, np.int64), np.empty(2 * k, np.int64))
    pair_incidence(pairs, n, *inc)
    for a_, b_ in zip(inc, bd.incidence(pairs, n)):
        np.testing.assert_array_equal(a_, b_)
    # histories across a list change
    old = pairs[rng.random(k) < 0.7]
    old_xi = rng.normal(size=(len(old), 3))
    new = filter_pairs_reference(np.concatenate([pairs[rng.random(k) < 0.7], cand[:7]]), np.zeros((0, 2)))
    new = np.unique(new, axis=0)
    new_xi = np.full((len(new), 3), np.nan)
    carry_history(old, old_xi, new, new_xi)
    np.testing.assert_array_equal(new_xi, carry_history_reference(old, old_xi, new))


def test_bench_contact_steps_rebuild_at_the_drifts_rate():
    """bdcouple bench dem's steps with contacts: a rigid drift of skin / (2 (period + 1/2)) per step makes
    the fastest particle (the drift plus mm/s of random velocity, 1e-12 m per step) cross skin / 2 at
    the 101st step after each build, so 500 steps rebuild 4 times; the rebuilds are part of the
    contact pass, which is part of the step, so their share of the step is below that of the pass."""
    from dem_solver.bench import _contact_steps, _cylinder_packing
    from dem_solver.state import BondSet, ParticleState

    pk = _cylinder_packing(300)
    st = ParticleState.from_spheres(pk.positions, pk.radii, 2200.0 / 0.63)
    b = BondSet.from_positions(pk.positions, pk.radii, pk.bond_pairs, 232.5e9, 0.6994, 0.3)
    r = _contact_steps(st, b, steps=5, period=100)
    assert r["cstep_steps"] == 500 and r["cstep_rebuilds"] == 4
    assert 0.0 < r["cstep_rebuild_share_step"] < r["cstep_rebuild_share_contacts"] < 1.0
    assert r["cstep_pairs"] > 0
