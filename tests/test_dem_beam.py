"""The 3D DEM beam engine on small specimens: energy balance, clamping, and statics consistent with dynamics.

Micro parameters are not calibrated here (see the calibration tests), so the
checks do not compare with the macroscopic E directly: they compare the
beam's static response with its own vibration, which must agree whatever
the effective modulus (the mass is exact by construction).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from common.io.scene import load_scene
from common.numerics.beam_theory import dominant_frequency
from dem_solver.beam3d import CLAMP_DEPTH, build_beam
from interface_server.local import run_local

SMALL = ["dem.mean_radius=2mm", "outputs.interval=1"]  # ~700 particles across D = 20 mm


@pytest.fixture(scope="module")
def tension_run(tmp_path_factory):
    scene = load_scene("validation-tension", SMALL + ["time.duration=300us"])
    beam = build_beam(scene)
    return scene, beam, run_local(scene, {"dem": beam})


def test_mass_and_clamp(tension_run):
    scene, beam, run = tension_run
    g, m = scene.geometry, scene.material
    # the packing runs CLAMP_DEPTH mean radii into the support behind the clamped face x = 0
    depth = CLAMP_DEPTH * scene.dem.mean_radius
    assert beam.state.mass.sum() == pytest.approx(m.rho * math.pi * g.diameter**2 / 4 * (g.length + depth), rel=1e-12)
    assert np.array_equal(beam.clamped, beam.x0[:, 0] < 0.0)  # fixed: the particles centred behind the face
    assert beam.x0[:, 0].min() < -0.5 * depth  # the support holds more than one layer
    x = beam.state.x
    assert np.allclose(x[beam.clamped], beam.x0[beam.clamped], atol=0)  # clamped particles never move
    assert beam.clamped.sum() > 10 and beam.loaded.size > 10


def test_linear_analysis_matches_the_run(tension_run):
    """dem_solver.linear's static solve and axial mode are what the time-domain run measures."""
    from common.numerics.beam_theory import beam_theory, response_metrics
    from dem_solver import linear
    scene, beam, run = tension_run
    g, m, F = scene.geometry, scene.material, scene.load.magnitude
    res = response_metrics(run.series("dem", "time"), run.series("dem", "free_end/displacement")[:, 0])
    lin = linear.linearise(beam)
    u_static = F * linear.axial_profile(beam, lin)["u_end"]
    f0 = linear.fundamental(beam, "step", beam_theory("step", F, g.length, g.diameter, m.E, m.nu, m.rho)["f0"], lin)
    print(f"u_mean {res['u_mean']:.5g} static {u_static:.5g}; f0 {res['f0']:.5g} linear {f0:.5g}")
    # ~4 periods of an undamped step response: its time mean over whole periods is the static value
    # up to the higher modes' share (measured 0.06 %), the estimated f0 the mode's (measured 0.03 %)
    assert res["u_mean"] == pytest.approx(u_static, rel=5e-3)
    assert res["f0"] == pytest.approx(f0, rel=3e-3)


def test_step_load_energy_balance(tension_run):
    _, _, run = tension_run
    total = run.total_energy()  # kinetic + elastic - external work, starts at 0
    work = run.series("dem", "energy/external_work")
    # velocity Verlet: the balance holds to O(dt^2) of the work (measured 8e-5)
    assert np.max(np.abs(total)) < 5e-4 * np.max(np.abs(work))


def test_bending_load_energy_balance():
    """The transverse load acts on the end face: forces plus couples (L - x_i) e_x x f_i, whose work
    over the particles' turns enters external_work: the balance closes as in tension."""
    scene = load_scene("validation-bending", SMALL + ["time.duration=150us"])
    beam = build_beam(scene)
    assert beam._has_couple and np.abs(beam.load_couple[:, 2]).sum() > 0
    run = run_local(scene, {"dem": beam})
    total = run.total_energy()
    work = run.series("dem", "energy/external_work")
    # same O(dt^2) bound as in tension; without the couples' work it is off by 3.6 % of the work here
    assert np.max(np.abs(total)) < 5e-4 * np.max(np.abs(work))


def test_face_equivalent_load_and_probe():
    """The loaded particles' forces and couples have the resultant and moment of the same forces put
    at the face points (L, y_i, z_i); a rigid motion moves the probe as it moves those face points."""
    from dem_solver.state import quat_from_rotvec, quat_rotate
    scene = load_scene("validation-bending", SMALL + ["time.duration=10us"])
    beam = build_beam(scene)
    L = scene.geometry.length
    x, f, c = beam.x0[beam.loaded], beam.load_dir, beam.load_couple
    face = x.copy()
    face[:, 0] = L
    o = np.array([L, 0.0, 0.0])
    assert np.allclose(np.sum(np.cross(x - o, f) + c, axis=0), np.sum(np.cross(face - o, f), axis=0),
                       rtol=0, atol=1e-15)  # round-off of a unit-magnitude share
    assert np.allclose(f.sum(axis=0), [0.0, 1.0, 0.0], atol=1e-12)
    # rigid rotation phi about a point p plus a translation s, applied to every particle
    phi, p, s = np.array([1e-3, -2e-3, 3e-3]), np.array([0.01, 0.002, -0.001]), np.array([1e-5, 2e-5, -3e-6])
    q = quat_from_rotvec(np.broadcast_to(phi, (beam.state.n, 3)).copy())
    beam.state.x[:] = p + quat_rotate(q, beam.x0 - p) + s
    beam.state.q[:] = q
    expected = (p + quat_rotate(q[:face.shape[0]], face - p) + s - face).mean(axis=0)
    assert np.allclose(beam.free_end_response()["free_end/displacement"], expected, rtol=1e-12, atol=1e-18)


def test_static_response_matches_vibration(tension_run):
    """u_mean = F L / (E_eff A) and f0 = sqrt(E_eff / rho) / (4 L) must give the same E_eff."""
    scene, _, run = tension_run
    g, m, F = scene.geometry, scene.material, scene.load.magnitude
    t = run.series("dem", "time")
    u = run.series("dem", "free_end/displacement")[:, 0]
    A = math.pi * g.diameter**2 / 4
    E_static = F * g.length / (A * u.mean())
    f0 = dominant_frequency(t, u)
    E_dynamic = m.rho * (4 * g.length * f0) ** 2
    # measured 2.5 % (585 particles) and 0.25 % (R = 1 mm, 4547): the loaded end's extra compliance
    # enters the static estimate only; 5 % leaves room for packing-to-packing scatter
    assert E_dynamic == pytest.approx(E_static, rel=0.05)
    assert 0.5 * m.E < E_static < 2.0 * m.E  # uncalibrated micro parameters: the right order


def test_free_vibration_conserves_energy():
    scene = load_scene("validation-initial-velocity", SMALL + ["time.duration=150us", "bc.clamped=[]"])
    run = run_local(scene, {"dem": build_beam(scene)})
    e = run.series("dem", "energy/kinetic") + run.series("dem", "energy/internal")
    # the slow drift (mean of the last tenth against the first tenth) below the project's 0.5 %;
    # the instantaneous value oscillates by O((omega dt)^2) around it
    k = max(1, e.size // 10)
    assert abs(e[-k:].mean() / e[:k].mean() - 1) < 5e-3
    v = run.series("dem", "checkpoints/velocity")
    assert np.allclose(v[-1], 1.0, atol=1e-6)  # free rigid translation at 1 m/s: bonds stay unloaded


@pytest.mark.parametrize("kind,scene_name,mag", [("transverse", "validation-bending", "1000 N"),
                                                 ("torque", "validation-torsion", "10 N m")])
def test_loads_move_the_free_end_the_right_way(kind, scene_name, mag):
    scene = load_scene(scene_name, SMALL + ["time.duration=60us"])
    run = run_local(scene, {"dem": build_beam(scene)})
    if kind == "transverse":
        uy = run.series("dem", "free_end/displacement")[:, 1]
        assert uy.max() > 0 and uy.max() > 10 * np.abs(run.series("dem", "free_end/displacement")[:, 2]).max()
    else:
        rot = run.series("dem", "free_end/rotation")
        assert rot.max() > 0  # positive torque about +x turns the free end positively


def test_only_the_largest_bonded_body_is_kept():
    from dem_solver.beam3d import largest_bonded_component

    # a 4-chain, a detached bonded pair and a rattler
    pairs = np.array([[0, 1], [1, 2], [2, 3], [4, 5]])
    assert largest_bonded_component(7, pairs).tolist() == [True] * 4 + [False] * 3


@pytest.mark.parametrize("model", ["dem", "coupled"])
def test_recorded_energy_from_the_force_pass(model):
    """On a recorded step the bond energy comes out of the step's force pass (split or not): it equals
    the separate energy kernel at the same state bit for bit, and off-record steps compute it afresh."""
    scene = load_scene("validation-tension", SMALL + [f"model={model}", "outputs.interval=3"])
    beam = build_beam(scene)
    beam.start(0.5 * beam.critical_dt())
    for k in range(1, 8):
        beam.predict(k % 3 == 0)  # the loop's recorder says which steps it samples (here every third)
        if hasattr(beam, "predict_rest"):
            beam.predict_rest()
        beam.correct(np.zeros((beam.bridge.size, 3)) if model == "coupled" else None)
        direct = float(np.sum(beam.dyn.field.energy(beam.state.x, beam.state.q)))
        assert beam.sample()["energy/internal"] == direct
    assert beam._energy_step == 6 and beam.step == 7  # step 7 was not recorded: computed afresh above


def test_torque_load_has_no_net_force_and_the_probe_ignores_translation():
    """The torque shares sum to zero force and to a unit moment about x (the end slab's centroid is
    off the axis in a random packing: shares taken about the axis were a net transverse force, which
    excited the first bending mode and read as rotation); the probe's least-squares rotation reads a
    small rigid rotation about x exactly and a translation as 0."""
    from common.numerics.sampling import section_rotation
    scene = load_scene("validation-torsion", SMALL + ["time.duration=10us"])
    beam = build_beam(scene)
    x, f = beam.x0[beam.loaded], beam.load_dir
    assert np.allclose(f.sum(axis=0), 0.0, atol=1e-12)  # round-off of unit-torque shares ~1e2 /m
    assert np.allclose(np.cross(x, f).sum(axis=0) + beam.load_couple.sum(axis=0), [1.0, 0.0, 0.0], atol=1e-12)
    theta, s = 1e-6, np.array([3e-7, -2e-6, 5e-7])
    d = theta * np.cross(np.array([1.0, 0.0, 0.0]), x - x.mean(axis=0)) + s
    assert section_rotation(x, d) == pytest.approx(theta, rel=1e-12)
    assert abs(section_rotation(x, np.broadcast_to(s, x.shape))) < 1e-18


def test_inertia_matched_mass_carries_the_polar_inertia():
    """dem.mass = inertia (the default): the spheres carry the cylinder's mass and its polar moment of inertia
    M D^2 / 8 (to round-off: two densities solve the two equations exactly); the uniform density
    carries the mass only, its polar inertia short by the outer centres' ~R from the surface."""
    scene = load_scene("validation-torsion", SMALL)
    D, rho = scene.geometry.diameter, scene.material.rho
    # the packed cylinder: the beam plus the clamp's support behind x = 0
    volume = math.pi * D**2 / 4 * (scene.geometry.length + CLAMP_DEPTH * scene.dem.mean_radius)

    def polar(st):
        return float(np.sum(st.mass * (st.x[:, 1] ** 2 + st.x[:, 2] ** 2) + st.inertia))

    uniform = build_beam(load_scene("validation-torsion", SMALL + ["dem.mass=uniform"])).state
    matched = build_beam(scene).state                                  # the default
    assert np.array_equal(uniform.x, matched.x)
    for st in (uniform, matched):
        assert st.mass.sum() == pytest.approx(rho * volume, rel=1e-12)
    J = rho * volume * D**2 / 8
    assert polar(matched) == pytest.approx(J, rel=1e-12)
    assert polar(uniform) < 0.95 * J        # D/R = 10: the outer layer's mass sits ~R inside the surface
    dens = matched.mass / (4.0 / 3.0 * math.pi * matched.radius**3)
    assert np.unique(np.round(dens / dens.min(), 12)).size == 2 and 1.0 < dens.max() / dens.min() < 2.0
