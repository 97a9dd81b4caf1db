"""Verification of the 3D mediator space and coupling operators (interface_server.coupling3d).

Synthetic bridge (SI units): a beam of diameter D = 2 mm along x, bridging zone x in
[1, 3] mm (L_B = 8 h_C). CNEM side: the cylinder node set of the CNEM solver (h_C = 0.25 mm)
on [0, 3] mm, the nodes with x >= b0 - 1.5 h_C (those whose support meets the zone); DEM
side: a packing of 2000 spheres (~0.63 compact, R ~ 0.08 mm) of the DEM subdomain's first
2.4 mm, [1, 3.4] mm. Masses: rho V weighted by a linear alpha clipped to [0.05, 0.95].
Mediator h_B = 0.3 mm (coarse, ~ h_C: ~270 nodes). Everything seeded. Run with
``pytest -s`` to see the measured numbers.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy.spatial import Delaunay

from cnem_solver.nodes import box_nodes, cylinder_nodes
from common.errors import ProtocolError
from dem_solver.geometry import Cylinder
from dem_solver.packing import pack
from interface_server.coupling import Coupler, SideData
from interface_server.coupling3d import (Circle, Coupler3D, Rectangle, Slab, _gauss_rule, cond_vs_l,
                                         covered_slab, make_coupler, tet_rule)

R, B0, B1, H_C, H_B = 1e-3, 1e-3, 3e-3, 0.25e-3, 0.3e-3
RHO, DT = 2200.0, 1e-8


def report(msg: str) -> None:
    print(f"[coupling3d] {msg}")  # visible with pytest -s


def alpha_c(x):
    return np.clip(1.0 - (x - B0) / (B1 - B0), 0.05, 0.95)


@pytest.fixture(scope="module")
def sides():
    ns = cylinder_nodes(3e-3, 2 * R, H_C, seed=1)
    xc = ns.x[ns.x[:, 0] >= B0 - 1.5 * H_C]
    mc = RHO * math.pi * R**2 * 3e-3 / ns.n * alpha_c(xc[:, 0])
    p = pack(Cylinder(length=2.4e-3, diameter=2 * R, origin=(B0, 0.0, 0.0)), n_particles=2000, seed=3,
             progress=False)
    xd = p.positions
    ad = np.where(xd[:, 0] > B1, 1.0, 1.0 - alpha_c(xd[:, 0]))
    md = RHO * 4.0 / 3.0 * math.pi * p.radii**3 / 0.63 * ad
    return (SideData(np.arange(len(xc)), xc, mc, 1e-8), SideData(np.arange(len(xd)), xd, md, 1e-8),
            p.mean_radius)


_CACHE: dict = {}


@pytest.fixture(scope="module")
def coupler(sides):
    """Couplers by (quadrature, h1, l / h_B, refine), built once per module."""
    cnem, dem, _ = sides

    def get(quadrature="gauss", h1="gradient", l_rel=1.0, refine=0):
        key = (quadrature, h1, l_rel, refine)
        if key not in _CACHE:
            _CACHE[key] = Coupler3D(cnem, dem, (B0, B1), H_B, l_rel * H_B, DT, section=R, quadrature=quadrature,
                                    h1=h1, refine=refine)
        return _CACHE[key]
    return get


def linear_field(x, seed=0):
    rng = np.random.default_rng(seed)
    a, B = rng.standard_normal(3), rng.standard_normal((3, 3)) / R     # m/s, 1/s
    return a + x @ B.T


# ---------------------------------------------------------------------- building blocks
@pytest.mark.parametrize("refine", [0, 1])
def test_tet_rule_is_degree_two(refine):
    bary, w = tet_rule(refine)
    assert bary.shape == (4 * 8**refine, 4) and np.all(w > 0)
    assert abs(w.sum() - 1.0) < 1e-14
    assert np.allclose(bary.sum(axis=1), 1.0, atol=1e-15) and np.all(bary > 0)
    # int lambda_i^2 = 2! 3! / 5! = 1/10, int lambda_i lambda_j = 3! / 5! = 1/20 (fractions of the volume)
    assert abs(w @ bary[:, 0] ** 2 - 0.1) < 1e-14
    assert abs(w @ (bary[:, 1] * bary[:, 2]) - 0.05) < 1e-14


def test_covered_slab_exact_on_boxes():
    """The hull of a box [0.2, 1] x [-0.4, 0.4]^2 contains the disk slab shrunk to R = 0.4 and x0 = 0.2."""
    g = np.array(np.meshgrid([0.2, 1.0], [-0.4, 0.4], [-0.4, 0.4], indexing="ij")).reshape(3, -1).T
    s = covered_slab(Slab(0.0, 0.9, Circle(0.5)), {"box": g})
    # linprog (HiGHS) with feasibility tolerance 1e-10 on O(1) data; a vertex solution is exact to round-off
    assert abs(s.x0 - 0.2) < 1e-10 and abs(s.x1 - 0.9) < 1e-12 and abs(s.section.radius - 0.4) < 1e-10
    # rectangular section: a uniform inset of 0.1 brings (-0.5, 0.5)^2 inside (-0.4, 0.4)^2
    s = covered_slab(Slab(0.3, 0.9, Rectangle((-0.5, -0.5), (0.5, 0.5))), {"box": g})
    assert abs(s.x0 - 0.3) < 1e-12 and np.allclose(s.section.lo, -0.4, atol=1e-10)
    assert np.allclose(s.section.hi, 0.4, atol=1e-10)
    # nothing to shrink when the cloud covers the slab
    s = covered_slab(Slab(0.3, 0.9, Circle(0.3)), {"box": g})
    assert (s.x0, s.x1, s.section.radius) == (0.3, 0.9, 0.3)


def test_zone_shrunk_to_particle_hull(sides, coupler):
    """Particle centres stop ~R_p inside the lateral surface and the DEM subdomain's end face at b0."""
    cnem, dem, rp = sides
    cp = coupler()
    s = cp.slab
    report(f"zone [{B0 * 1e3:g}, {B1 * 1e3:g}] mm x R {R * 1e3:g} mm -> [{s.x0 * 1e3:.4f}, {s.x1 * 1e3:.4f}] mm x "
           f"R {s.section.radius * 1e3:.4f} mm (R_p = {rp * 1e3:.4f} mm): {100 * cp.volume_lost:.1f} % dropped")
    assert 0 <= B1 - s.x1 <= 2e-6 * H_B                 # the CNEM end face is at b1: only the margin 1e-6 h_B
    assert 0.3 * rp < s.x0 - B0 < 2.0 * rp
    assert 0.5 * rp < R - s.section.radius < 2.5 * rp
    # every mediator node lies in the zone and every quadrature point inside both hulls
    tol = 1e-12 * R                                     # round-off of the layer / ring positions
    assert np.all((cp.x_B[:, 0] >= s.x0 - tol) & (cp.x_B[:, 0] <= s.x1 + tol))
    assert np.all(np.hypot(cp.x_B[:, 1], cp.x_B[:, 2]) <= s.section.radius + tol)
    q = _gauss_rule(cp.tri_B, 0)[0].value_points
    for side in (cnem, dem):
        assert np.all(Delaunay(side.positions).find_simplex(q) >= 0)


# ---------------------------------------------------------------------- consistency
CASES = [("gauss", "gradient", 0.0), ("gauss", "gradient", 1.0), ("scni", "gradient", 0.0),
         ("scni", "gradient", 1.0), ("gauss", "strain", 1.0)]


@pytest.mark.parametrize("quadrature,h1,l_rel", CASES)
def test_linear_field_leaves_no_residual(sides, coupler, quadrature, h1, l_rel):
    """The same linear velocity on both sides: C_C v_C - c_D v_D = 0 to round-off (shared quadrature).

    Both interpolants reproduce linear fields and their gradients exactly; the residual is the
    round-off of ~50-term rows (1e-15 measured), against ~1e-3 for a mismatched rule (next test).
    """
    cnem, dem, _ = sides
    cp = coupler(quadrature, h1, l_rel)
    vc, vd = linear_field(cnem.positions), linear_field(dem.positions)
    r = cp.C_C @ vc.ravel() - cp.c_D @ vd.ravel()
    rel = np.abs(r).max() / np.abs(cp.C_C @ vc.ravel()).max()
    report(f"linear field, {quadrature}/{h1}, l = {l_rel:g} h_B: |C_C v_C - c_D v_D| / |C_C v_C| = {rel:.2e}")
    assert rel < 1e-11


def test_mismatched_quadrature_leaves_a_residual(sides, coupler):
    """Negative control: C_C with the 4-point rule, c_D with its 8-fold subdivision -> visible residual."""
    cnem, dem, _ = sides
    a, b = coupler(), coupler(refine=1)
    vc, vd = linear_field(cnem.positions), linear_field(dem.positions)
    rel = np.abs(a.C_C @ vc.ravel() - b.c_D @ vd.ravel()).max() / np.abs(a.C_C @ vc.ravel()).max()
    report(f"linear field, C_C (4-point rule) vs c_D (refined rule): relative residual {rel:.2e}")
    assert rel > 1e-5


def test_A_symmetric_positive_definite(coupler):
    for key in [("gauss", "gradient", 1.0), ("gauss", "strain", 1.0), ("scni", "gradient", 0.0)]:
        cp = coupler(*key)
        A = cp.A.toarray()
        assert A.shape == (3 * cp.n_mediator,) * 2
        assert np.abs(A - A.T).max() <= 1e-14 * np.abs(A).max()       # products of the same factors
        ev = np.linalg.eigvalsh(A)
        assert ev[0] > 0
        assert abs(ev[-1] / ev[0] / cp.cond_A - 1.0) < 1e-8
        report(f"A {key}: {A.shape}, eigenvalues [{ev[0]:.3e}, {ev[-1]:.3e}], Cond(A) = {cp.cond_A:.4g}")


@pytest.mark.parametrize("quadrature,h1", [("gauss", "gradient"), ("gauss", "strain"), ("scni", "gradient")])
def test_solve_enforces_constraint_and_momentum(sides, coupler, quadrature, h1):
    """Random predicted velocities: after v + dt/2 g the residual is round-off, and the corrections
    exchange no net momentum (sum M g_C + sum m g_D = 0: partition of unity on a shared rule)."""
    cnem, dem, _ = sides
    cp = coupler(quadrature, h1)
    rng = np.random.default_rng(7)
    vc, vd = rng.standard_normal((cnem.ids.size, 3)), rng.standard_normal((dem.ids.size, 3))
    res = cp.solve(vc, vd)
    assert res["g_cnem"].shape == vc.shape and res["g_dem"].shape == vd.shape
    quick = cp.solve(vc, vd, residual=False)  # the process's unrecorded steps: same corrections, no check
    assert quick["residual"] is None and np.array_equal(quick["g_dem"], res["g_dem"])
    assert res["lambda"].shape == (cp.n_mediator, 3)
    ratio = res["residual"] / res["residual_before"]
    p = cnem.masses @ res["g_cnem"] + dem.masses @ res["g_dem"]
    scale = np.abs(cnem.masses[:, None] * res["g_cnem"]).sum(axis=0)
    report(f"{quadrature}/{h1}: residual {res['residual_before']:.3e} -> {res['residual']:.3e} m/s, "
           f"net momentum rate / scale {np.abs(p / scale).max():.1e}")
    assert ratio < 1e-12                                  # round-off of A lambda = r, Cond(A) ~ 1e2
    assert np.all(np.abs(p) < 1e-12 * scale)
    assert np.allclose(cp.residual(vc + 0.5 * DT * res["g_cnem"], vd + 0.5 * DT * res["g_dem"]), 0.0,
                       atol=1e-12 * res["residual_before"])


def test_constant_velocity_gives_no_correction(sides, coupler):
    cnem, dem, _ = sides
    cp = coupler()
    v = np.array([1.0, -2.0, 0.5])
    same = cp.solve(np.tile(v, (cnem.ids.size, 1)), np.tile(v, (dem.ids.size, 1)))
    jump = cp.solve(np.tile(v, (cnem.ids.size, 1)), np.zeros((dem.ids.size, 3)))
    g0 = np.abs(jump["g_dem"]).max()
    assert np.abs(same["g_dem"]).max() < 1e-12 * g0 and np.abs(same["g_cnem"]).max() < 1e-12 * g0
    # a velocity jump between the sides is taken out: both move to a common velocity
    vc = v + 0.5 * DT * jump["g_cnem"]
    vd = 0.5 * DT * jump["g_dem"]
    assert jump["residual"] < 1e-12 * jump["residual_before"]
    assert np.all(np.abs(cp.residual(vc, vd)) < 1e-12)


# ---------------------------------------------------------------------- conditioning
def test_cond_vs_l_has_a_minimum(coupler):
    """Paper Fig. 27: Cond(A) falls with l to a minimum at l_opt (~ h_B for a coarse mediator), then grows."""
    cp = coupler()
    t0 = time.perf_counter()
    cv = cond_vs_l(cp)
    t = time.perf_counter() - t0
    report(f"Cond(A) vs l (h_B = {H_B * 1e3:g} mm, {cp.n_mediator} mediator nodes, {t:.1f} s): "
           + ", ".join(f"{l / H_B:.3g}:{c:.3g}" for l, c in zip(cv.l[::3], cv.cond[::3])))
    report(f"l_opt = {cv.l_opt * 1e3:.4f} mm = {cv.l_opt / H_B:.3f} h_B, Cond = {cv.cond_opt:.4g} "
           f"(L2: {cv.cond[0]:.4g}; l = 10 h_B: {cv.cond[-1]:.4g})")
    i = int(np.argmin(cv.cond))
    assert 0 < i < cv.l.size - 1
    assert np.all(np.diff(cv.cond[: i + 1]) < 0) and np.all(np.diff(cv.cond[i:]) > 0)
    assert cv.cond[0] > 3 * cv.cond_opt and cv.cond[-1] > 1e3 * cv.cond_opt
    assert 0.2 < cv.l_opt / H_B < 2.0                  # paper Table 5: 230 um for h_B = 320 um (0.72)
    assert cv.cond_opt <= cv.cond.min()


# ---------------------------------------------------------------------- sizes, timings, other shapes
def test_sizes_and_timings(sides, coupler):
    cnem, dem, _ = sides
    _CACHE.pop(("gauss", "gradient", 1.0, 0), None)       # time a fresh set-up
    cp = coupler()
    rng = np.random.default_rng(1)
    vc, vd = rng.standard_normal((cnem.ids.size, 3)), rng.standard_normal((dem.ids.size, 3))
    cp.solve(vc, vd)
    n = 50
    t0 = time.perf_counter()
    for _ in range(n):
        cp.solve(vc, vd)
    t_step = (time.perf_counter() - t0) / n
    report(f"sizes: {cnem.ids.size} CNEM nodes, {dem.ids.size} particles, {cp.n_mediator} mediator nodes, "
           f"{len(cp.tri_B.tets)} mediator tets, {cp.n_quadrature} quadrature points; C_C nnz {cp.C_C.nnz}, "
           f"c_D nnz {cp.c_D.nnz}, A nnz {cp.A.nnz}")
    report(f"set-up {cp.setup_time:.2f} s (" + ", ".join(f"{k} {v:.2f}" for k, v in cp.timings.items())
           + f"), solve {1e3 * t_step:.3f} ms per step")
    assert cp.setup_time < 30.0 and t_step < 0.01          # generous: shared, loaded test machines


def test_box_zone(coupler):
    """A rectangular section: CNEM grid nodes and uniformly random 'particle centres' in a box."""
    L = 1e-3
    ns = box_nodes((3 * L, L, L), 0.25 * L, seed=2)
    rng = np.random.default_rng(5)
    xd = rng.uniform([1 * L, 0, 0], [3.5 * L, L, L], size=(1500, 3))
    cnem = SideData(np.arange(ns.n), ns.x, np.full(ns.n, 1e-6), 1e-8)
    dem = SideData(np.arange(len(xd)), xd, np.full(len(xd), 1e-7), 1e-8)
    cp = Coupler3D(cnem, dem, (1 * L, 3 * L), 0.34 * L, 0.34 * L, DT, section=Rectangle((0.0, 0.0), (L, L)))
    s = cp.slab
    assert s.section.lo[0] > 0 and s.section.hi[0] < L        # random points do not reach the faces
    vc, vd = linear_field(ns.x, 3), linear_field(xd, 3)
    rel = np.abs(cp.C_C @ vc.ravel() - cp.c_D @ vd.ravel()).max() / np.abs(cp.C_C @ vc.ravel()).max()
    res = cp.solve(rng.standard_normal((ns.n, 3)), rng.standard_normal((len(xd), 3)))
    report(f"box: {cp.n_mediator} mediator nodes, section inset {s.section.lo[0] / L:.3f} L, linear residual "
           f"{rel:.1e}, Cond(A) {cp.cond_A:.3g}, after solve {res['residual'] / res['residual_before']:.1e}")
    assert rel < 1e-11 and res["residual"] < 1e-12 * res["residual_before"]


def test_bad_input(sides, coupler):
    cnem, dem, _ = sides
    far = SideData(dem.ids, dem.positions + np.array([5e-3, 0.0, 0.0]), dem.masses, dem.dt_crit)
    with pytest.raises(ProtocolError, match="dem"):
        Coupler3D(cnem, far, (B0, B1), H_B, H_B, DT, section=R)
    cp = coupler()
    with pytest.raises(ProtocolError, match="shape"):
        cp.solve(np.zeros((cnem.ids.size, 2)), np.zeros((dem.ids.size, 3)))


def test_make_coupler_picks_by_dimension(sides, coupler):
    cnem, dem, _ = sides
    x = np.linspace(0.0, 1.0, 11)[:, None]
    one = SideData(np.arange(11), x, np.ones(11), 1e-3)
    assert isinstance(make_coupler(one, one, (0.2, 0.8), 0.2, 0.1, 1e-4), Coupler)
    cp = make_coupler(cnem, dem, (B0, B1), H_B, 0.0, DT)     # section: a disk through the outer CNEM nodes
    assert isinstance(cp, Coupler3D) and cp.l == 0.0
    assert R <= cp.section.radius < 1.01 * R and abs(cp.slab.section.radius - coupler().slab.section.radius) < 1e-9 * R
    with pytest.raises(ProtocolError, match="dimension"):
        make_coupler(one, dem, (B0, B1), H_B, 0.0, DT)
