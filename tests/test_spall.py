"""The spall bar end to end (real process): a pulse-loaded silica bar whose DEM breaks near its free end."""
from __future__ import annotations

import math

import h5py
import numpy as np
import pytest

from common.numerics.loads import pulse_shape
from common.numerics.spall import spall_theory
from test_integration import bdcouple, summary

pytestmark = pytest.mark.integration

# a coarse bar (R = 0.4 mm: ~1 100 particles, 5 diameters across) with an explicit micro strength:
# the checks below hold whatever the strength calibration says
COARSE = ["--set", "dem.mean_radius=0.4mm", "--set", "dem.strength=60MPa"]


def test_pulse_shape_and_theory():
    assert [pulse_shape(t, 1.0, 5.0) for t in (-1, 0, 0.5, 1, 3, 5, 6)] == [0, 0, 0.5, 1, 0.5, 0, 0]
    th = spall_theory(0.04, 72.5e9, 2200.0, 150e6, 50e6, 7e-6)
    c = math.sqrt(72.5e9 / 2200.0)
    assert th["distance"] == pytest.approx(50e6 * c * 7e-6 / (2 * 150e6), rel=1e-14)   # sigma_t Lambda / (2 sigma0)
    assert th["time"] == pytest.approx(0.04 / c + th["distance"] / c, rel=1e-14)
    assert not spall_theory(0.04, 72.5e9, 2200.0, 40e6, 50e6, 7e-6)["spalls"]          # below the strength


def test_spall_bar_breaks_near_its_free_end(tmp_path):
    run = tmp_path / "run"
    out = bdcouple("run", "spall-bar", *COARSE, "--run-dir", str(run), "--no-progress", timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    s = summary(run)
    L, E, rho = 0.04, 72.5e9, 2200.0
    c = math.sqrt(E / rho)
    assert s["broken_bonds"] > 0 and s["fracture_note"] is None
    # nothing breaks before the front has reached the free end and come back as tension (the struck
    # face is the load's platen; the compression alone breaks no particle's bonds)
    assert s["first_failure_time"] > L / c
    assert s["spall_distance"] < L / 2 and s["theory_spall_distance"] == pytest.approx(
        spall_theory(L, E, rho, 150e6, 50e6, 7e-6, 0.5e-6)["distance"], rel=1e-12)
    # the energy budget (kinetic + elastic + released + contact = work of the pulse) closes: measured
    # 8.8e-5 at R = 0.25 mm (4.4e-5 with no bond breaking); 1e-3 fails a bond's energy counted twice
    # or lost at its break (2.4e-3 when a bond broken after the force pass kept its energy in a sample)
    assert s["energy_drift"] < 1e-3
    with h5py.File(run / "dem.h5", "r") as f:
        v = f["rear_face/velocity"][:]
        damage = f["fields/damage"][-1]
        t_fail = f["fracture/bond_t_fail"][-1]
        mid = f["fracture/bond_midpoint"][:]
    # the free face first moves at twice the particle velocity of the pulse's peak, 2 sigma0 / (rho c)
    # (1D); 15 %: the coarse bar's dispersion rounds the 0.5 us rise (3 diameters long)
    assert -v.min() == pytest.approx(2 * 150e6 / (rho * c), rel=0.15)
    assert np.isfinite(t_fail).sum() == s["broken_bonds"] and damage.max() > 0
    assert np.all(mid[np.isfinite(t_fail), 0] < L - 3 * 0.8e-3)   # no bond of the platen broke
    from test_dataset_units import _check_file

    assert _check_file(run / "dem.h5", 3) >= 20  # the fracture, section and rear-face datasets say their units too
    rep = bdcouple("report", str(run))
    assert rep.returncode == 0, rep.stderr
    assert (run / "report" / "crack.png").stat().st_size > 10_000 and (run / "report" / "free_face.png").exists()


def test_spall_bar_as_a_continuum_says_it_cannot_fracture(tmp_path):
    run = tmp_path / "run"
    out = bdcouple("run", "spall-bar", "--set", "model=cnem", "--set", "cnem.h=1mm", "--run-dir", str(run),
                   "--no-progress", timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    s = summary(run)
    assert "cannot fracture" in s["fracture_note"] and s["spall_distance"] is None
    assert s["theory_spall_distance"] is not None


def test_struck_face_from_the_scene():
    """load.face: "auto" strikes x = 0 in a coupled pulse scene (the DEM, at x = L, holds the free face) and
    x = L otherwise; "start" takes a pulse only; the engines put the load and the free face at opposite ends
    (the load's resultant, per unit magnitude, +x at x = L, -x at x = 0: load_factor is negative, compressive)."""
    from common.errors import SceneError
    from common.io.scene import load_scene
    from common.numerics.spall import free_face
    from dem_solver.beam3d import build_beam

    assert load_scene("spall-bar").load.face == "end"
    assert load_scene("spall-bar", ["model=cnem"]).load.face == "end"
    assert load_scene("spall-bar", ["model=coupled"]).load.face == "start"
    with pytest.raises(SceneError, match="load.face"):
        load_scene("validation-tension", ["load.face=start"])
    assert free_face(0.04, "end") == (0.0, -1.0) and free_face(0.04, "start") == (0.04, 1.0)
    L, d = 0.04, 0.8e-3
    for face, sign in (("end", 1.0), ("start", -1.0)):
        b = build_beam(load_scene("spall-bar", ["dem.mean_radius=0.4mm", f"load.face={face}"]))
        x_load, x_rear = b.x0[b.loaded, 0], b.x0[b.rear, 0]
        near_load = x_load > L - d if face == "end" else x_load < d
        near_free = x_rear < d if face == "end" else x_rear > L - d
        assert near_load.all() and near_free.all()
        assert b.load_dir[:, 0].sum() == pytest.approx(sign, rel=1e-12)
        xm = b.statics()["fracture/bond_midpoint"][:, 0]
        grip = np.isinf(b.failure.strength)       # the platen: the bonds within 3 diameters of the loaded face
        assert np.all(np.abs(xm[grip] - (L if face == "end" else 0.0)) < 3 * d)
        # a uniform velocity +x: the momentum between the free face and each cut grows towards the far end, and
        # is signed along the face's inward normal (a rigid motion pulls no section: its rate is 0)
        b.state.v[:, 0] = 1.0
        p = b.section_momentum()
        assert np.all(np.sign(p) == (1.0 if face == "end" else -1.0)) and np.all(np.diff(np.abs(p)) > 0)


def test_coupled_spall_bar_breaks_in_the_dem(tmp_path):
    """model = coupled: the continuum takes the blow at x = 0, the DEM at the free end x = L spalls; the
    summary measures the plane from x = L (the theory's x_s within a third of the bar)."""
    run = tmp_path / "run"
    out = bdcouple("run", "spall-bar", "--set", "model=coupled", *COARSE, "--set", "cnem.h=1mm",
                   "--set", "regions.dem_start=16mm", "--set", "coupling.on_crack_in_zone=warn",
                   "--run-dir", str(run), "--no-progress", "--yes", timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    s = summary(run)
    assert s["broken_bonds"] > 0 and s["spall_distance"] is not None
    assert s["spall_distance"] < 0.04 / 3
    with h5py.File(run / "dem.h5", "r") as f:
        v = f["rear_face/velocity"][:]
    c, rho = math.sqrt(72.5e9 / 2200.0), 2200.0
    # the free face x = L flies off along +x at ~2 sigma0 / (rho c); 20 %: the coarse bar and the coupling
    assert v.max() == pytest.approx(2 * 150e6 / (rho * c), rel=0.2)
