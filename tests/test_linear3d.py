"""The linear (static and modal) analysis of 3D scenes, and what it says about the coupled bending beam.

(a) On single models the assembled static solve gives each engine's own static answer (the CNEM's
    ``static_displacement``, the DEM's ``dem_solver.linear.static_response``): an independent path
    to the same number. (b) The coupled static solution meets the constraint and the coupled system
    has the right rigid modes' absence (clamped: K positive definite on the constrained space).
(c) docs/bending.md: on the default validation-bending the coupled beam is no stiffer than the
    continuum it is made of (the full CNEM of its own node layout), static and modal; (d) the
    coupled CNEM's node layers are no coarser than the full CNEM's (at most h apart: ceil(L / h)
    layer intervals; round() gave the subdomain [0, 90 mm] 22 of 4.091 mm, the defect that made the
    coupled beam stiffer than its full CNEM) and (e) so the default coupled beam lies between its two
    models. (f) With the layouts equal the coupled beam lies between
    its full CNEM and full DEM, and (g) the coupling's settings (h_B, l) move it by less than 0.15 %:
    the coupling adds no bending stiffness of its own. (h) The torque's linear response equals each
    engine's own static solve.
"""
from __future__ import annotations

import numpy as np
import pytest

from common.io.scene import load_scene
from interface_server.linear3d import _errors, analyse, compare
from interface_server.local import build_engines

SMALL = ["geometry.diameter=20mm", "geometry.length=100mm", "dem.mean_radius=2mm", "cnem.h=5mm",
         "coupling.h_B=5mm", "coupling.L_B=10mm", "regions.dem_start=80mm"]


def test_single_models_match_their_engines():
    """(a) Full CNEM and full DEM (small scene): the assembled solve equals each engine's own static
    solve to 1e-9 (two sparse LUs of the same matrix; round-off only)."""
    from dem_solver import linear
    sc = load_scene("validation-bending", SMALL + ["model=cnem"])
    e = build_engines(sc)
    r = analyse(sc, e, modes=0)
    c = e["cnem"]
    ref = c.free_end_response(c.static_displacement())["free_end/displacement"][1]
    assert r["u"] == pytest.approx(ref, rel=1e-9)
    sd = load_scene("validation-bending", SMALL + ["model=dem"])
    e = build_engines(sd)
    r = analyse(sd, e, modes=0)
    assert r["u"] == pytest.approx(sd.load.magnitude * linear.static_response(e["dem"]), rel=1e-9)


def test_coupled_static_meets_the_constraint():
    """(b) Small coupled bending scene: C u = 0 to 1e-10 of |C| |u| (the saddle point's second row),
    and the lowest modes are elastic (f0 > 0, participation along y above a third: the first bending
    mode, not a spurious mode of the constrained system)."""
    sc = load_scene("validation-bending", SMALL + ["model=coupled"])
    r = analyse(sc)
    ls, u = r["system"], r["u_field"]
    Cu = ls.C @ u
    assert np.abs(Cu).max() <= 1e-10 * abs(ls.C).max() * np.abs(u).max() * ls.C.getnnz(axis=1).max()
    assert r["u"] > 0 and r["f0"] > 0 and r["participation"] > 1 / 3


def test_coupled_bending_is_no_stiffer_than_its_continuum():
    """(c) Default validation-bending (R = 1 mm, h_C = h_B = 4 mm): the coupled beam's static tip and
    f0 against Timoshenko lie between the full CNEM of its own node layout and the DEM side: no more
    than 0.2 % stiffer than that CNEM (measured: 0.10 % softer; the issue's report was 0.7 % stiffer
    than the full CNEM), no more than 0.5 % softer (the DEM part [b0, L] carries ~1.2 % of the tip
    deflection and is ~7 % softer than the CNEM: ~0.1 %). The f0 bound likewise (measured -0.19 %)."""
    out = compare("validation-bending", [])
    c, own = out["coupled"], out["cnem_own_layout"]
    assert own["du"] - 0.002 <= c["du"] <= own["du"] + 0.005, (c, own)
    assert own["df"] - 0.005 <= c["df"] <= own["df"] + 0.002, (c, own)


def test_coupled_cnem_layers_no_coarser_than_the_full_cnem():
    """(d) The coupled CNEM's node layers are no farther apart than those of the full CNEM it is compared
    with (equal, or finer: a finer CNEM is softer, nearer the converged beam at this size)."""
    ec = build_engines(load_scene("validation-bending", ["model=coupled"]))["cnem"]
    ef = build_engines(load_scene("validation-bending", ["model=cnem"]))["cnem"]
    assert ec.nodes.spacing_x <= ef.nodes.spacing_x * (1 + 1e-12)


def _between(c: dict, a: dict, b: dict, key: str) -> bool:
    """c's error lies between a's and b's, or is smaller in size than both (issue 19's criterion)."""
    lo, hi = sorted((a[key], b[key]))
    return lo <= c[key] <= hi or abs(c[key]) <= min(abs(a[key]), abs(b[key]))


@pytest.fixture(scope="module")
def default_models():
    """Static tip and f0 of the default validation-bending's full CNEM and full DEM (R = 1 mm)."""
    out = {}
    for model in ("cnem", "dem"):
        sc = load_scene("validation-bending", [f"model={model}"])
        out[model] = _errors(sc, analyse(sc))
    return out


def test_default_coupled_bending_between_its_models(default_models):
    """(e) The default coupled validation-bending's static tip and f0 lie between its full CNEM's and its
    full DEM's (against Timoshenko), or nearer than both. Measured: coupled -2.58 % / +1.09 % (23 layers
    of 3.913 mm on [0, 90 mm]), full CNEM -3.41 % / +1.65 %, full DEM +2.84 % / -1.57 %; with round()'s
    22 layers of 4.091 mm it was -4.05 % / +1.81 %, the stiffest of the three (d)."""
    sc = load_scene("validation-bending", ["model=coupled"])
    c = _errors(sc, analyse(sc))
    assert _between(c, default_models["cnem"], default_models["dem"], "du"), (c, default_models)
    assert _between(c, default_models["cnem"], default_models["dem"], "df"), (c, default_models)


def test_coupled_bending_between_its_models_with_the_same_layers(default_models):
    """(f) With the bridging zone moved to [82, 92] mm the coupled CNEM [0, 92 mm] has 23 layers of
    4.000 mm, the full CNEM's: the coupled static tip and f0 then lie between the full CNEM's and the
    full DEM's, strictly (no tolerance: measured -3.32 % / +1.42 % against the CNEM's -3.41 % / +1.65 %
    and the DEM's +2.84 % / -1.57 %, margins 0.09 and 0.23 points on the CNEM side, the side a coupling
    that added stiffness would cross), and within 0.5 % of the CNEM (the DEM part carries ~1 % of the
    tip deflection and is ~6 % softer than the CNEM: ~0.1 %)."""
    sc = load_scene("validation-bending", ["model=coupled", "regions.dem_start=82mm"])
    r = analyse(sc)
    assert r["system"].engines["cnem"].nodes.spacing_x == pytest.approx(0.004, rel=1e-12)
    c, cn = _errors(sc, r), default_models["cnem"]
    assert _between(c, cn, default_models["dem"], "du") and _between(c, cn, default_models["dem"], "df"), \
        (c, default_models)
    assert abs(c["du"] - cn["du"]) < 0.005 and abs(c["df"] - cn["df"]) < 0.005, (c, cn)


def test_coupling_settings_leave_the_bending_stiffness():
    """(g) Default validation-bending: the mediator spacing h_B = 2-5 mm (408 to 51 nodes) and the H1
    term's l = 0 (L2) to h_B move the coupled static tip by less than 0.15 % (measured: 0.12 %, the
    finest mediator the stiffest) and f0 by less than 0.05 % (measured 0.01 %). A constraint that
    locked the cross-section's rotations across a coarse mediator, or an H1 term that stiffened the
    zone, would move them by the CNEM's and DEM's difference, ~6 %, times the zone's share."""
    us, fs = [], []
    for o in (["coupling.h_B=2mm"], ["coupling.h_B=3mm"], [], ["coupling.h_B=5mm"], ["coupling.l=0mm"]):
        sc = load_scene("validation-bending", ["model=coupled"] + o)
        r = analyse(sc)
        us.append(r["u"])
        fs.append(r["f0"])
    assert (max(us) - min(us)) / min(us) < 0.0015, us
    assert (max(fs) - min(fs)) / min(fs) < 0.0005, fs


@pytest.mark.parametrize("model", ["cnem", "dem"])
def test_torque_matches_the_engines(model):
    """(h) Torsion (small scene): the assembled solve's rotation equals the engine's own static solve's
    to 1e-9 (round-off of two LUs), and its f0 is the torsion mode (participation in rotation > 0.5)."""
    from dem_solver import linear
    sc = load_scene("validation-torsion", SMALL + [f"model={model}"])
    e = build_engines(sc)
    r = analyse(sc, e)
    if model == "cnem":
        c = e["cnem"]
        ref = c.free_end_response(c.static_displacement())["free_end/rotation"]
    else:
        ref = sc.load.magnitude * linear.static_response(e["dem"])
    assert r["u"] == pytest.approx(ref, rel=1e-9)
    assert r["participation"] > 0.5
