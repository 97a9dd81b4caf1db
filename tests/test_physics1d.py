"""1D physics without messaging: dispersion, coupling operators, energy balance, reflection.

Every number checked here is a conservation law, an analytic relation, or a
bound the method must meet; the tolerances say why they are what they are.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from cnem_solver.bar1d import build_bar
from dem_solver.chain1d import build_chain
from interface_server.coupling import Coupler, SideData, mediator_nodes
from interface_server.local import run_local
from common.numerics.weights import continuum_weight


# ------------------------------------------------------------------ weights
def test_weights_shapes_and_clipping():
    s = np.linspace(-0.5, 1.5, 201)
    for kind in ("constant", "linear", "cubic"):
        a = continuum_weight(s, kind, 0.05, 0.3)
        assert np.all(a[s < 0] == 1.0) and np.all(a[s > 1] == 0.0)
        inside = a[(s >= 0) & (s <= 1)]
        assert inside.min() >= 0.05 - 1e-15 and inside.max() <= 0.95 + 1e-15
    cub = continuum_weight(np.array([0.25, 0.5, 0.75]), "cubic", 1e-9)
    assert np.allclose(cub, [1 - 3 / 16 + 2 / 64, 0.5, 1 - 27 / 16 + 54 / 64], atol=1e-12)


# ------------------------------------------------------------------ dispersion (paper eqs. 7, 14)
def _measure_omega(model, mode: np.ndarray, periods: float = 20.0) -> float:
    """Angular frequency of a standing eigenmode from zero crossings of node 0's displacement."""
    s = model.sys
    s.u[:] = mode * 1e-9
    s.v[:] = 0.0
    dt = 0.5 * model.critical_dt()
    s.start(dt)
    omega_guess = None
    t, u0 = [0.0], [s.u[0]]
    crossings = []
    while len(crossings) < 2 * periods + 1:
        s.predict()
        s.correct(None, None)
        t.append(s.t)
        u0.append(s.u[0])
        if u0[-2] * u0[-1] < 0:
            t_c = t[-2] + (t[-1] - t[-2]) * u0[-2] / (u0[-2] - u0[-1])
            crossings.append(t_c)
    period = 2.0 * (crossings[-1] - crossings[0]) / (len(crossings) - 1)
    omega_num = 2 * math.pi / period
    # undo the central-difference shift: sin(omega_num dt / 2) = (dt/2) omega_semi
    return 2.0 / dt * math.sin(omega_num * dt / 2.0), omega_num, dt


@pytest.mark.parametrize("j", [5, 40, 150])
def test_chain_dispersion(scene_factory, j):
    scene = scene_factory("chain1d-step", model="dem", bc__clamped="[]", load__kind="none")
    chain = build_chain(scene)
    n, r = chain.n_dofs, chain.spacing
    k = j * math.pi / (n * r)  # free-free chain eigenmode cos(k r (i + 1/2))
    mode = np.cos(k * r * (np.arange(n) + 0.5))
    omega_semi, omega_num, dt = _measure_omega(chain, mode)
    c = scene.material.bar_speed
    theory = 2 * c / r * abs(math.sin(k * r / 2))  # eq. (7) with C/m = c^2/r^2 (eq. 11)
    # 1 % is the project's bound; the measurement itself is good to ~1e-4 (20 periods, linear zero crossings)
    assert omega_semi == pytest.approx(theory, rel=1e-2)
    # the time-discrete relation, eq. (22): sin(omega dt / 2) = sqrt(C/m) dt sin(k r / 2)
    assert omega_num == pytest.approx(2 / dt * math.asin(dt / 2 * theory), rel=1e-3)


@pytest.mark.parametrize("j", [3, 10, 30])
def test_bar_dispersion(scene_factory, j):
    scene = scene_factory("chain1d-step", model="cnem", bc__clamped="[]", load__kind="none")
    bar = build_bar(scene)
    x, h = bar.sys.x, bar.spacing
    L = x[-1] - x[0]
    k = j * math.pi / L  # lumped free-free bar eigenmode cos(k x)
    omega_semi, omega_num, dt = _measure_omega(bar, np.cos(k * x))
    c = scene.material.bar_speed
    theory = 2 * c / h * abs(math.sin(k * h / 2))  # eq. (14)
    assert omega_semi == pytest.approx(theory, rel=1e-2)
    assert omega_num == pytest.approx(2 / dt * math.asin(dt / 2 * theory), rel=1e-3)  # eq. (23)


@pytest.mark.parametrize("model,k_spacing", [("dem", 0.6), ("dem", 1.5), ("cnem", 0.6), ("cnem", 1.5)])
def test_group_velocity(scene_factory, model, k_spacing):
    """A narrow-band packet's energy centroid moves at v_gr = c cos(k s / 2) (paper eqs. 17, 18; s = r or h)."""
    from common.numerics.model1d import Model1D  # noqa: F401  (the engines are Model1D)

    base = scene_factory(model=model)
    spacing = 2 * base.dem.mean_radius if model == "dem" else base.cnem.h
    k = k_spacing / spacing
    width = 6 * 2 * math.pi / k  # six wavelengths: narrow band, so the centroid moves at v_gr
    # a bar long enough that the whole packet (+-3.5 widths) stays clear of both ends
    scene = scene_factory(model=model, load__kh=k * base.cnem.h, load__width=f"{width}",
                          geometry__length=f"{20 * width}", load__center=f"{12 * width}", regions__dem_start="0.04",
                          outputs__checkpoints="[]")
    eng = (build_chain if model == "dem" else build_bar)(scene)
    s = eng.sys
    dt = 0.8 * eng.critical_dt()
    eng.start(dt)
    xm = 0.5 * (s.x[1:] + s.x[:-1])

    def centroid():
        ke, ie = s.kinetic_per_node(), s.internal_per_spring()
        return (np.dot(s.x, ke) + np.dot(xm, ie)) / (ke.sum() + ie.sum())

    t, xc = [0.0], [centroid()]
    n = int(4 * width / base.material.bar_speed / dt)  # travel ~ four widths
    for _ in range(n):
        s.predict()
        s.correct(None, None)
        t.append(s.t)
        xc.append(centroid())
    speed = -np.polyfit(t, xc, 1)[0]  # the packet travels toward -x
    c = scene.material.bar_speed
    omega_semi = 2 * c / spacing * math.sin(k * spacing / 2)
    vg_semi = c * math.cos(k * spacing / 2)  # eqs. (17), (18)
    # with central differences (eqs. 22-24), d omega / dk = v_gr,semi / cos(omega dt / 2)
    vg_discrete = vg_semi / math.sqrt(1 - (dt / 2 * omega_semi) ** 2)
    assert speed == pytest.approx(vg_discrete, rel=1e-3)  # measured 3e-5; the project's bound is 1 %


# ------------------------------------------------------------------ coupling operators
def _coupler(scene):
    d, c = build_chain(scene), build_bar(scene)
    cp = scene.coupling
    sides = {"cnem": SideData.from_message("cnem", c.bridge_description()),
             "dem": SideData.from_message("dem", d.bridge_description())}
    return Coupler(sides["cnem"], sides["dem"], scene.bridge, cp.h_B, cp.junction_length, 1e-8), sides


@pytest.mark.parametrize("l", ["0", "auto", "0.5mm"])
def test_linear_field_consistency(scene_factory, l):
    """The same linear velocity field on both sides leaves a zero residual (same quadrature both sides)."""
    scene = scene_factory(coupling__l=l, coupling__h_B="0.3mm")
    cpl, sides = _coupler(scene)
    vc = 2.0 + 30.0 * sides["cnem"].positions[:, 0]
    vd = 2.0 + 30.0 * sides["dem"].positions[:, 0]
    r = cpl.residual(vc, vd)
    assert np.max(np.abs(r)) < 1e-12 * 3.5  # round-off on O(3 m/s) velocities
    out = cpl.solve(vc, vd)
    assert np.max(np.abs(out["g_cnem"])) < 1e-3 and np.max(np.abs(out["g_dem"])) < 1e-3  # no spurious force


def test_correction_enforces_constraint(scene_factory):
    scene = scene_factory()
    cpl, sides = _coupler(scene)
    rng = np.random.default_rng(0)
    vc = rng.normal(size=sides["cnem"].ids.size)
    vd = rng.normal(size=sides["dem"].ids.size)
    out = cpl.solve(vc, vd)
    assert out["residual_before"] > 0.1
    assert out["residual"] < 1e-10  # A is factorised exactly: round-off times Cond(A) ~ 1e2
    assert cpl.cond_A > 1.0


def test_mediator_independent_spacing():
    x = mediator_nodes(0.04, 0.044, 3e-4)
    assert x[0] == 0.04 and x[-1] == 0.044
    assert np.allclose(np.diff(x), np.diff(x)[0]) and abs(np.diff(x)[0] - 3e-4) < 3e-5


# ------------------------------------------------------------------ coupled runs
def _energy_fractions(run):
    e0 = run.total_energy()[0]
    d, c = run.samples["dem"][-1], run.samples["cnem"][-1]
    return (d["energy/pure"] / e0, c["energy/pure"] / e0, (d["energy/overlap"] + c["energy/overlap"]) / e0,
            run.total_energy()[-1] / e0)


def _run(scene):
    return run_local(scene, {"dem": build_chain(scene), "cnem": build_bar(scene)})


@pytest.mark.parametrize("weight", ["linear", "cubic"])
@pytest.mark.parametrize("kh", [0.25, 0.5])
def test_continuous_weights_transmit_low_frequencies(scene_factory, weight, kh):
    run = _run(scene_factory(coupling__weight=weight, load__kh=kh))
    R, T, trapped, total = _energy_fractions(run)
    assert R < 0.01  # the project's bound: < 1 % reflected for k h_C <= 0.5
    assert abs(total - 1.0) < 0.01  # no external work: energy conserved within 1 %
    assert abs(R + T + trapped - total) < 1e-12
    assert max(run.residual) < 1e-10  # the velocity constraint holds to round-off every step


def test_packet_above_cutoff_cannot_enter(scene_factory):
    """k > pi / h_C: the continuum has no such wave; the energy comes back (kh = 4)."""
    run = _run(scene_factory(load__kh=4.0, time__duration="12us"))
    R, T, trapped, total = _energy_fractions(run)
    assert T < 1e-3 and R > 0.99


@pytest.mark.parametrize("alpha", [0.3, 0.5, 0.8])
def test_constant_weights_bond_form_conserve_energy(scene_factory, alpha):
    run = _run(scene_factory(coupling__weight="constant", coupling__alpha=alpha))
    R, T, trapped, total = _energy_fractions(run)
    assert abs(total - 1.0) < 0.01  # bond weighting keeps action = reaction: energy conserved
    assert R < 0.05  # and reflects little of a low-frequency packet (measured 0.2-0.5 %)


def test_constant_weights_particle_form_reflect_and_break_energy(scene_factory):
    """The per-particle form of eq. (69): strong reflection at alpha = 0.8, energy gained at 0.3."""
    r08 = _energy_fractions(_run(scene_factory(coupling__weight="constant", coupling__alpha=0.8,
                                               coupling__force_weighting="particle")))
    r03 = _energy_fractions(_run(scene_factory(coupling__weight="constant", coupling__alpha=0.3,
                                               coupling__force_weighting="particle")))
    assert r08[0] > 0.3 and r08[3] < 0.8  # measured: 44 % reflected, 55 % of the energy left
    assert r03[3] > 1.3  # measured: ~190 % of the initial energy (energy created where the weight jumps)


def test_uniform_velocity_zero_residual(scene_factory):
    scene = scene_factory("chain1d-step", load__kind="velocity", load__magnitude="2 m/s", bc__clamped="[]",
                          time__duration="1us")
    run = _run(scene)
    assert max(run.residual) < 1e-12  # consistent: both sides carry the same field, nothing to correct
    v = run.series("dem", "checkpoints/velocity")
    assert np.allclose(v, 2.0, rtol=0, atol=1e-9)


def test_condition_number_of_a_singular_matrix_is_inf():
    """A semi-definite A (a constraint no dof can meet) gives Cond = inf, not a negative ratio."""
    import math

    import scipy.sparse as sp

    from interface_server.coupling import condition_number

    assert condition_number(sp.csr_matrix(np.diag([2.0, 1.0]))) == pytest.approx(2.0)
    v = np.array([1.0, -1.0, 0.5])
    singular = sp.csr_matrix(np.outer(v, v))  # rank 1: two directions unconstrained
    assert math.isinf(condition_number(singular))
