"""The notched box in dynamic tension (scene ``notched-fracture``): the ligament between the notches cracks,
in the full DEM and in the coupled model whose DEM covers only [30, 70] mm (CNEM | DEM | CNEM).

The coupled DEM holds the full DEM's own particles there (``dem.packing = "body"``), so that the two runs
differ by the coupling only: the first bond to break is the same bond, at nearly the same time. In process
(the same engines as the processes; ``bdcouple verify notched`` runs them over Zenoh with three packings)."""
from __future__ import annotations

import numpy as np
import pytest

from common.io.scene import load_scene
from interface_server.local import build_engines, run_local


def _run(model: str):
    scene = load_scene("notched-fracture", [f"model={model}"])
    eng = build_engines(scene)
    run = run_local(scene, eng, record_every=10)
    return scene, eng, run


def _fracture(eng):
    d = eng["dem"]
    tf = d.failure.t_fail
    broken = np.isfinite(tf)
    p = d.bonds.pairs[broken]
    mid = 0.5 * (d.x0[p[:, 0]] + d.x0[p[:, 1]])
    k = int(np.argmin(tf[broken]))
    return float(tf[broken][k]), mid[k], mid, int(broken.sum())


def _budget(run):
    """max |work - (kinetic + elastic + released + contact)| over the run, and the largest work (J)."""
    tot, work = 0.0, 0.0
    for r in run.samples:
        s = lambda k: run.series(r, k) if k in run.samples[r][0] else 0.0  # noqa: E731
        tot = tot + s("energy/kinetic") + s("energy/internal") + s("energy/released") + s("energy/contact")
        work = work + s("energy/external_work")
    return float(np.max(np.abs(work - tot))), float(np.max(np.abs(work)))


@pytest.fixture(scope="module")
def runs():
    return {m: _run(m) for m in ("dem", "coupled")}


def test_coupled_cracks_the_ligament_as_the_full_dem(runs):
    scene, dem_eng, _ = runs["dem"]
    _, cpl_eng, cpl = runs["coupled"]
    g = scene.geometry
    t_d, x_d, mid_d, n_d = _fracture(dem_eng)
    t_c, x_c, mid_c, n_c = _fracture(cpl_eng)
    # the front reaches the notch at (L - notch_x) / c = 8.7 us; the ligament fails a few us later
    assert 8.7e-6 < t_d < scene.time.duration
    # the same first bond: its midpoint is the full DEM's (the same particles); the time within 5 %
    # (measured +1.1 % here, +0.3 and -0.5 % with two other packings: docs/validation.md 13.1)
    np.testing.assert_allclose(x_c, x_d, rtol=0, atol=1e-12)
    assert t_c == pytest.approx(t_d, rel=0.05)
    # every broken bond in the ligament: within three diameters of the notch (both models), none in a zone
    near = 0.5 * g.notch_width + 6 * scene.dem.mean_radius
    for mid in (mid_d, mid_c):
        assert np.all(np.abs(mid[:, 0] - g.notch_x) < near)
        assert np.all(np.abs(mid[:, 2]) < 0.5 * g.height - g.notch_depth + 2 * scene.dem.mean_radius)
    assert cpl_eng["dem"].crack_in_zone is None
    # as many broken bonds by the end (measured 78 against 80; the crack is still running at 17 us: 25 %)
    assert n_c == pytest.approx(n_d, rel=0.25)
    assert len(cpl.coupler.couplers) == 2


@pytest.mark.parametrize("model", ["dem", "coupled"])
def test_energy_budget_closes(runs, model):
    """work = kinetic + elastic + released + contact within 1 % of the work (measured 1.9e-4 and 1.7e-4 of it)."""
    err, work = _budget(runs[model][2])
    assert work > 0 and err < 0.01 * work


def test_the_lead_beyond_the_zones_cannot_break(runs):
    """The particles packed beyond a zone (the lead, weight eps, unconstrained) are no material: their bonds
    have no strength limit; every bond inside the DEM region keeps its own."""
    scene, eng, _ = runs["coupled"]
    d = eng["dem"]
    p = d.bonds.pairs
    xm = 0.5 * (d.x0[p[:, 0], 0] + d.x0[p[:, 1], 0])
    (a, b), = scene.dem_regions
    lead = (xm < a) | (xm > b)
    assert lead.any() and np.all(np.isinf(d.failure.strength[lead]))
    assert np.all(np.isfinite(d.failure.strength[~lead]))
