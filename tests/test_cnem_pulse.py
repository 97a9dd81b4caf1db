"""A smooth axial pulse along a thin CNEM bar keeps the shape its discrete dispersion predicts.

Bar 160 h x 2 h x 2 h (box grid nodes, h = 1 m, seeded jitter, 1449 nodes), E = 1 Pa,
nu = 0.3, rho = 1 kg/m^3 (bar speed c0 = 1 m/s), free ends, a = 0.5 sub-cell
stabilisation (the scene default). Initial state: a right-going Gaussian velocity
pulse v_x = V exp(-((x - x0)/w)^2), w = 8 h, x0 = 40 h, with the matching displacement
u_x = -(1/c0) int v_x dx, put on the discrete longitudinal branch (the Ritz shapes below;
a section-uniform start also launches lateral waves that stay behind), stepped by
velocity Verlet at half the critical time step over a travel of 80 h (80 s).

Prediction: the layer-mean axial profile expanded in the free-free cosines cos(k_n x),
k_n = n pi / L, each advanced at the frequency omega_n of the discrete system's
longitudinal branch, from a Rayleigh-Ritz of K and M on the trial fields cos(k_n x) {1, y^2,
z^2} e_x, sin(k_n x) {y, y^3} e_y, sin(k_n x) {z, z^3} e_z (Love's kinematics with
warping: omega_n is the discrete branch's frequency from above, to O((k r)^4)), and by
Verlet's own dispersion sin(Omega dt / 2) = omega dt / 2. Checked: the simulated
layer-mean velocity against that prediction, and the energy left behind the pulse (the
checkerboard noise a spurious-mode-ridden nodal integration sheds there).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.special import erf

from cnem_solver.nodes import box_nodes
from common.numerics.nn3d import Triangulation
from common.numerics.scni import lumped_mass, scni, stiffness

E, NU, RHO, H = 1.0, 0.3, 1.0, 1.0
NX, NS = 160, 2
W, X0, TRAVEL = 8.0, 40.0, 80.0


def report(msg: str) -> None:
    print(f"[pulse] {msg}")  # visible with pytest -s


@pytest.fixture(scope="module")
def bar():
    ns = box_nodes((NX * H, NS * H, NS * H), H, origin=(0.0, -NS * H / 2, -NS * H / 2), seed=0)
    tri = Triangulation(ns.x)
    return ns.x, scni(tri)


def branch_modes(K: sp.csr_matrix, m: np.ndarray, x: np.ndarray, ks: np.ndarray):
    """omega(k) (len(ks),) of the longitudinal branch by Rayleigh-Ritz on Love-type trial fields
    (module doc) and the Ritz vectors (3n, len(ks)), scaled so that their layer-mean axial
    displacement is cos(k x)."""
    n = x.shape[0]
    y, z = x[:, 1], x[:, 2]
    mn = m[0::3]
    om, vecs = [], []
    for k in ks:
        c, s = np.cos(k * x[:, 0]), np.sin(k * x[:, 0])
        fields = []
        for comp, f in ((0, c), (0, c * y**2), (0, c * z**2), (0, c * y**2 * z**2), (1, s * y), (1, s * y * z**2),
                        (2, s * z), (2, s * z * y**2)):
            v = np.zeros((n, 3))
            v[:, comp] = f
            fields.append(v.ravel())
        V = np.stack(fields, axis=1)
        Kr = V.T @ (K @ V)
        Mr = V.T @ (m[:, None] * V)
        Lc = np.linalg.cholesky(Mr)
        Li = np.linalg.inv(Lc)
        lam, Q = np.linalg.eigh(Li @ Kr @ Li.T)
        P = V @ (Li.T @ Q)                                   # M-orthonormal Ritz vectors
        j = int(np.argmax((P.T @ (m * V[:, 0])) ** 2))       # the one that moves along x most
        phi = P[:, j]
        ux = phi[0::3]
        scale = (mn * ux) @ c / ((mn * c) @ c)               # its mean axial part along cos(k x)
        om.append(math.sqrt(max(lam[j], 0.0)))
        vecs.append(phi / scale)
    return np.array(om), np.stack(vecs, axis=1)


def run_pulse(x: np.ndarray, ni, a: float) -> dict:
    K = stiffness(ni, E, NU, a=a)
    m = lumped_mass(ni, RHO)
    n = x.shape[0]
    c0 = math.sqrt(E / RHO)
    V0 = 1e-3
    # initial state on the discrete longitudinal branch: the Ritz shapes of the free-free cosines
    # cos(k_n x), n = 1..NX, plus the rigid translation (n = 0), from the DCT-I of the profile
    L = NX * H
    ks = np.arange(1, NX + 1) * math.pi / L
    om, Phi = branch_modes(K, m, x, ks)
    e_x = np.zeros((n, 3))
    e_x[:, 0] = 1.0
    om = np.concatenate([[0.0], om])
    Phi = np.concatenate([e_x.reshape(-1, 1), Phi], axis=1)
    ks = np.concatenate([[0.0], ks])
    xl = np.arange(NX + 1) * H
    C = np.cos(np.outer(xl, ks))
    wts = np.full(NX + 1, H)
    wts[[0, -1]] *= 0.5
    norm = np.full(NX + 1, 2.0 / L)
    norm[[0, -1]] = 1.0 / L
    dct = lambda f: norm * (C.T @ (wts * f))                     # noqa: E731
    v_hat = dct(V0 * np.exp(-(((xl - X0) / W) ** 2)))
    u_hat = dct(-(V0 / c0) * W * math.sqrt(math.pi) / 2 * (1 + erf((xl - X0) / W)))
    u = (Phi @ u_hat).reshape(n, 3)
    v = (Phi @ v_hat).reshape(n, 3)
    # critical step by power iteration on M^-1 K
    rng = np.random.default_rng(1)
    q = rng.standard_normal(3 * n)
    for _ in range(200):
        q = (K @ q) / m
        lam_max = np.linalg.norm(q)
        q /= lam_max
    dt_c = 2.0 / math.sqrt(lam_max * 1.05)
    steps = int(math.ceil(TRAVEL / c0 / (0.5 * dt_c)))
    dt = TRAVEL / c0 / steps
    U, Vv = u.ravel().copy(), v.ravel().copy()
    acc = -(K @ U) / m
    e0 = 0.5 * Vv @ (m * Vv) + 0.5 * U @ (K @ U)
    for _ in range(steps):
        Vv += 0.5 * dt * acc
        U += dt * Vv
        acc = -(K @ U) / m
        Vv += 0.5 * dt * acc
    e1 = 0.5 * Vv @ (m * Vv) + 0.5 * U @ (K @ U)
    # layer means (mass weighted) and the prediction
    layer = np.rint(x[:, 0] / H).astype(int)
    mn = m[0::3]
    ml = np.bincount(layer, weights=mn)
    mean = lambda f: np.bincount(layer, weights=mn * f) / ml                       # noqa: E731
    om_num = 2.0 / dt * np.arcsin(np.minimum(om * dt / 2, 1.0))
    T = steps * dt
    v_pred = C @ (-om_num * np.sin(om_num * T) * u_hat + np.cos(om_num * T) * v_hat)
    vx = Vv.reshape(n, 3)[:, 0]
    v_sim = mean(vx)
    corr = float(v_sim @ (ml * v_pred) / math.sqrt((v_sim @ (ml * v_sim)) * (v_pred @ (ml * v_pred))))
    rel = float(math.sqrt(((v_sim - v_pred) ** 2 @ ml) / (v_pred**2 @ ml)))
    # non-dispersive comparison: the pulse translated at c0
    v_c0 = V0 * np.exp(-(((xl - X0 - c0 * T) / W) ** 2))
    rel_c0 = float(math.sqrt(((v_sim - v_c0) ** 2 @ ml) / (v_c0**2 @ ml)))
    # energy behind the pulse (x < centre - 3 w): kinetic + the region's share of u.K u
    behind = x[:, 0] < X0 + c0 * T - 3 * W
    bd = np.repeat(behind, 3)
    Vb = np.where(bd, Vv, 0.0)
    Ub = np.where(bd, U, 0.0)
    e_behind = 0.5 * Vb @ (m * Vb) + 0.5 * Ub @ (K @ Ub)
    # node-to-node noise: deviation of the nodal axial velocity from its layer mean
    noise = 0.5 * np.sum(mn * (vx - v_sim[layer]) ** 2)
    lateral = 0.5 * np.sum(mn[:, None] * Vv.reshape(n, 3)[:, 1:] ** 2)
    return {"a": a, "steps": steps, "dt": dt, "corr": corr, "rel": rel, "rel_c0": rel_c0,
            "behind": float(e_behind / e0), "noise": float(noise / e0), "lateral": float(lateral / e0),
            "drift": float(e1 / e0 - 1)}


def test_pulse_keeps_its_predicted_shape(bar):
    x, ni = bar
    res = {a: run_pulse(x, ni, a) for a in (0.5, 0.0)}
    for a, r in res.items():
        report(f"a = {a}: {r['steps']} steps, shape correlation {r['corr']:.5f}, rel. L2 error "
               f"{r['rel']:.2%} (translated at c0: {r['rel_c0']:.2%}), energy behind {r['behind']:.1e}, "
               f"axial node-to-node noise {r['noise']:.1e}, lateral KE {r['lateral']:.1e}, drift {r['drift']:+.1e}")
    r, r0 = res[0.5], res[0.0]
    # measured (seed 0): corr 0.9993, L2 error 3.7 % against 13 % for a plain translation at c0;
    # the rest is scattering by the irregular (jittered-grid Delaunay) mesh, which grows
    # steeply with k h (w = 6 h: 7 %, w = 10 h: 2.3 %)
    assert r["corr"] > 0.998 and r["rel"] < 0.06 and r["rel"] < 0.4 * r["rel_c0"]
    # energy left behind the pulse: measured 1.8e-3 of the total (a = 0.5); bound 5e-3
    assert r["behind"] < 5e-3
    # plain SCNI sheds an order of magnitude more (measured 2.3e-2) through its spurious modes
    assert r0["behind"] > 3 * r["behind"]
    # Verlet at half the critical step: the energy is conserved to O(omega dt)^2 oscillation
    assert abs(r["drift"]) < 1e-4 and abs(r0["drift"]) < 1e-4
