"""The run estimate (common.numerics.cost) and the size guard of ``bdcouple run``.

The counts are the solvers' own formulas repeated in common/ (which may not import them): they
are compared here with the solvers' real node sets, packings and critical time steps.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from common.cli.launcher import refuse_oversized
from common.cli.main import main
from common.errors import RunSizeError
from common.io.scene import builtin_scenes, load_scene
from common.numerics import cost

# the bond parameters written out: these tests must not depend on the calibration curve's resolver
BONDS = ["dem.E_mu=233.3GPa", "dem.r_mu=0.6999"]


@pytest.mark.parametrize("length,diameter,h", [(0.1, 0.02, 0.004), (0.1, 0.02, 0.002), (0.012, 0.002, 0.00047),
                                               (0.02, 0.002, 0.00047), (0.0087, 0.0174, 0.004), (0.05, 0.003, 0.0011)])
@pytest.mark.parametrize("rule", ["ceil", "round"])  # the CNEM's layers and the mediator's
def test_cylinder_node_count_is_the_node_sets(length, diameter, h, rule):
    from cnem_solver.nodes import cylinder_nodes

    expected = cylinder_nodes(length, diameter, h, layers=rule).x.shape[0]
    assert cost._layers(length, h, rule) * cost._rings(diameter / 2, h) == expected  # exact: the same formula


@pytest.mark.parametrize("name,overrides", [
    ("validation-tension", ["dem.mean_radius=2mm"]),
    ("validation-tension", ["model=coupled", "dem.mean_radius=2mm", "cnem.h=5mm", "coupling.h_B=5mm"]),
    ("validation-torsion", ["dem.mean_radius=2.5mm", "bc.clamped=[]"]),
])
def test_particle_count_is_the_packers(name, overrides):
    """The packer's n for the DEM's domain (cylinder plus the clamp's depth), to the particle."""
    import inspect

    import dem_solver.packing as packing
    from dem_solver.beam3d import CLAMP_DEPTH

    scene = load_scene(name, overrides + BONDS)
    assert CLAMP_DEPTH == cost.CLAMP_DEPTH_RADII
    assert inspect.signature(packing.pack).parameters["target_compactness"].default == cost.PACKING_COMPACTNESS
    x0, x1 = scene.dem_extent
    clamped = "left" in scene.bc.clamped and x0 == 0.0
    volume = math.pi * scene.geometry.diameter**2 / 4 * (x1 - x0 + CLAMP_DEPTH * scene.dem.mean_radius * clamped)
    radii = packing._draw_radii(np.random.default_rng(0), volume, None, scene.dem.mean_radius,
                                scene.dem.dispersion, cost.PACKING_COMPACTNESS)
    assert cost.particle_count(scene) == radii.size


def test_1d_counts_and_critical_step_are_the_engines():
    """1D: the chain's and the bar's dof counts exactly; dt_crit 2R/c and h/c of the full models to
    1e-3, and within 2 % of the coupled (weighted) engines."""
    from cnem_solver.bar1d import build_bar
    from dem_solver.chain1d import build_chain

    for model in ("dem", "cnem", "coupled"):
        scene = load_scene("chain1d-step", [f"model={model}"])
        engines = ([build_chain(scene)] if model != "cnem" else []) + ([build_bar(scene)] if model != "dem" else [])
        expected = [n for n in (cost.particle_count(scene), cost.cnem_node_count(scene)) if n]
        assert sorted(e.n_dofs for e in engines) == sorted(expected)
        real = min(e.critical_dt() for e in engines)
        # full: a finite clamped bar's omega_max lies O(1/n^2) below the infinite chain's 2c/h (n = 51:
        # 1.2e-4); coupled: the weights move it by ~1 % (the interface's log: 6.896e-8 against 6.968e-8 s)
        assert cost.critical_dt(scene) == pytest.approx(real, rel=0.02 if model == "coupled" else 1e-3)
    assert cost.mediator_node_count(load_scene("chain1d-step")) == 11   # [10, 12] mm at 0.2 mm (the interface's log)


@pytest.mark.parametrize("overrides", [["dem.mean_radius=2mm"], ["model=cnem", "cnem.h=8mm"],
                                       ["model=cnem", "cnem.h=4mm"]])
def test_3d_critical_step_estimate_within_its_factor(overrides):
    """The 3D estimates R/c and h/c_P times the measured factors: within 1.5x of the solvers'
    Lanczos dt_crit (the factor the estimate is documented to)."""
    from interface_server.local import build_engines

    scene = load_scene("validation-tension", overrides + BONDS)
    real = min(e.critical_dt() for e in build_engines(scene).values())
    ratio = cost.critical_dt(scene) / real
    assert 1 / 1.5 < ratio < 1.5, ratio


def test_the_1s_chain_is_refused_naming_its_size(tmp_path, caplog):
    """The issue's case: time.duration = 1 s on chain1d-step is 7.2e7 steps; refused, nothing made."""
    scene = load_scene("chain1d-step", ["time.duration=1s"])
    c = math.sqrt(scene.material.E / scene.material.rho)
    expected_steps = math.ceil(1.0 / (scene.time.safety * 2 * scene.dem.mean_radius / c) - 1e-9)
    est = cost.estimate(scene)
    assert est.steps == expected_steps and est.too_long
    with caplog.at_level(logging.ERROR, logger="bdcouple"):
        code = main(["run", "chain1d-step", "--set", "time.duration=1s", "--out", str(tmp_path / "o")])
    assert code == 2 and "--yes" in caplog.text and f"{expected_steps:,} steps" in caplog.text
    assert not (tmp_path / "o").exists()
    refuse_oversized(scene, est, yes=True)  # --yes lifts it


def test_a_run_beyond_this_machines_memory_is_refused_even_with_yes():
    scene = load_scene("validation-tension", ["dem.mean_radius=10um", "time.duration=1us"])
    est = cost.estimate(scene)
    assert est.particles > 1e9
    with pytest.raises(RunSizeError, match="memory"):
        refuse_oversized(scene, est, yes=True)


def test_builtin_scenes_start_without_yes():
    """The built-in scenes as shipped (and their reference models) are under the guard's limits."""
    for name in builtin_scenes():
        for model in (("cnem",) if name == "notched-beam" else ("coupled", "dem", "cnem")):
            est = cost.estimate(load_scene(name, [f"model={model}"]))
            assert not est.too_long, (name, model, est.lines())


def test_check_prints_the_estimate(capsys):
    assert main(["check", "chain1d-step", "--set", "time.duration=1s"]) == 0
    err = capsys.readouterr().err
    assert "run estimate:" in err and "71,7" in err and "refuses it without --yes" in err
