"""``regions.dem = "auto"``: the region rule on hand-computed profiles, the criterion's stress on closed
forms, the full-CNEM pre-run of ``spall-bar`` against the 1D spall theory, and the resolver."""
from __future__ import annotations

import math

import numpy as np
import pytest

from common.errors import SceneError
from common.io.scene import load_scene
from common.numerics import auto_region as ar
from common.numerics.spall import spall_theory


# ----------------------------------------------------------------------------- the rule, by hand
def _tent(xs, centre, top, slope):
    return top - slope * np.abs(xs - centre)


def test_interval_margins_and_layout_by_hand():
    # a tent 0.8 at x = 50 mm falling 0.02 per mm: over 0.5 exactly on [35, 65] mm
    xs = np.arange(0.0, 101.0) * 1e-3
    iv = ar.exceeding_intervals(xs, _tent(xs, 50e-3, 0.8, 20.0), 0.5)
    assert len(iv) == 1 and iv[0] == pytest.approx((35e-3, 65e-3), abs=1e-12)
    # margin: 5 diameters of R = 0.5 mm = 5 mm, against c_P t_load = 5000 m/s x 2 us = 10 mm: the larger
    m, why = ar.margin(0.5e-3, 5000.0, 2e-6)
    assert m == pytest.approx(10e-3) and "c_P t_load" in why
    m0, why0 = ar.margin(0.5e-3, 5000.0, 0.0)            # no load time: the diameters
    assert m0 == pytest.approx(5e-3) and "diameters" in why0
    regions = ar.widen_and_merge(iv, m, 0.1, min_gap=2 * 5e-3)
    assert regions == [pytest.approx((25e-3, 75e-3), abs=1e-12)]
    # the layout: the DEM over the region only, a zone (L_B = 5 mm) wholly outside it on either side
    lay = ar.layout(regions, 0.1, 5e-3, min_cnem=2e-3)
    assert lay.model == "coupled" and lay.dem_start == pytest.approx(20e-3) and lay.dem_end == pytest.approx(80e-3)
    assert lay.dem_span == pytest.approx((25e-3, 75e-3))
    assert lay.dem_fraction == pytest.approx(1.0)         # no particle where the criterion does not ask for one
    # a region near the body's end: the DEM to the end there, one zone
    end = ar.layout([(30e-3, 96e-3)], 0.1, 5e-3, min_cnem=2e-3)
    assert end.dem_end is None and end.dem_span == pytest.approx((30e-3, 0.1)) and "x = length" in end.notes[0]
    # two regions 25 mm apart (more than two zones and 2 mm of pure CNEM): two DEM regions, four zones
    two = ar.layout([(25e-3, 35e-3), (60e-3, 70e-3)], 0.1, 5e-3, min_cnem=2e-3)
    assert two.dem_regions == (pytest.approx((20e-3, 40e-3)), pytest.approx((55e-3, 75e-3)))
    assert two.dem_fraction == pytest.approx(1.0) and not two.notes
    # 10 mm apart (under 2 x 5 + 2 mm): one DEM region over both, the gap filled, and said so
    close = ar.layout([(25e-3, 35e-3), (45e-3, 70e-3)], 0.1, 5e-3, min_cnem=2e-3)
    assert not close.dem_regions and close.dem_span == pytest.approx((25e-3, 70e-3))
    assert any("[35, 45] mm" in n for n in close.notes)


def test_regions_merge_below_two_zones_and_clip():
    xs = np.arange(0.0, 101.0) * 1e-3
    two = np.maximum(_tent(xs, 30e-3, 0.6, 20.0), _tent(xs, 70e-3, 0.6, 20.0))   # [25, 35] and [65, 75] mm
    iv = ar.exceeding_intervals(xs, two, 0.5)
    assert iv == [pytest.approx((25e-3, 35e-3), abs=1e-12), pytest.approx((65e-3, 75e-3), abs=1e-12)]
    # widened by 5 mm: [20, 40] and [60, 80], gap 20 mm; merged when two zones are wider than that
    assert ar.widen_and_merge(iv, 5e-3, 0.1, min_gap=2 * 5e-3) == [pytest.approx((20e-3, 40e-3)),
                                                                      pytest.approx((60e-3, 80e-3))]
    assert ar.widen_and_merge(iv, 5e-3, 0.1, min_gap=2 * 12e-3) == [pytest.approx((20e-3, 80e-3))]
    # the body's ends clip, and a layer over the threshold at the end is its own interval end
    end = ar.exceeding_intervals(xs, np.where(xs > 95.5e-3, 0.9, 0.1), 0.5)
    assert end == [pytest.approx((95e-3 + 0.4 / 0.8 * 1e-3, 0.1))]
    assert ar.widen_and_merge(end, 5e-3, 0.1, 0.0)[0][1] == pytest.approx(0.1)


def test_layout_without_dem_and_without_room():
    assert ar.layout([], 0.1, 5e-3, 2e-3).model == "cnem"
    # a region from 6 mm: the zone of 5 mm would leave 1 mm of pure CNEM, under the 2 mm the coupling needs
    full = ar.layout([(6e-3, 0.1)], 0.1, 5e-3, 2e-3)
    assert full.model == "dem" and full.dem_span == (0.0, 0.1) and "whole body is DEM" in full.notes[0]
    assert ar.layout([(7e-3, 0.1)], 0.1, 5e-3, 2e-3).dem_start == pytest.approx(2e-3)
    assert ar.layout([(7e-3, 0.1)], 0.1, 5e-3, 2e-3, dem_lead=3e-3).model == "dem"   # the lead must fit too
    # no room below the region but room above it: the DEM from x = 0, one zone at its end
    start = ar.layout([(6e-3, 50e-3)], 0.1, 5e-3, 2e-3)
    assert start.model == "coupled" and start.dem_start == 0.0 and start.dem_end == pytest.approx(55e-3)


def test_layers_grouped_along_x():
    rng = np.random.default_rng(3)
    x = np.repeat([0.0, 1e-3, 2e-3], 5) + rng.uniform(-1e-8, 1e-8, 15)   # three jittered layers
    v = rng.uniform(size=15)
    ids, xl = ar.layer_ids(x, 0.25e-3)
    assert xl == pytest.approx([0.0, 1e-3, 2e-3], abs=1e-8) and np.bincount(ids).tolist() == [5, 5, 5]
    _, peak = ar.layer_profile(x, v, 0.25e-3)
    assert peak.tolist() == [v[ids == k].max() for k in range(3)]


# ----------------------------------------------------------------------------- the criterion's stress
def test_criterion_in_uniaxial_tension_shear_and_rotation():
    E, nu, st = 72.5e9, 0.17, 50e6
    lam, mu = E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))
    s = 60e6
    uni = np.diag([s / E, -nu * s / E, -nu * s / E])[None]            # uniaxial stress s along x
    sig = ar.stress(uni, lam, mu)
    assert sig[0] == pytest.approx(np.diag([s, 0.0, 0.0]), abs=1e-6 * s)
    # both criteria are 1 at the strength in uniaxial tension (what the DEM's strength is calibrated by)
    assert ar.criterion_ratio(sig, "principal", st)[0] == pytest.approx(s / st, rel=1e-12)
    assert ar.criterion_ratio(sig, "hydrostatic", st)[0] == pytest.approx(s / st, rel=1e-12)
    g = 1e-4                                                          # simple shear: tau = mu g
    shear = ar.stress(np.array([[[0, g, 0], [0, 0, 0], [0, 0, 0]]], float), lam, mu)
    assert ar.criterion_ratio(shear, "principal", st)[0] == pytest.approx(mu * g / 2 / st * 2, rel=1e-9)
    assert ar.criterion_ratio(shear, "hydrostatic", st)[0] == pytest.approx(0.0, abs=1e-12)
    rot = np.array([[[0, 1e-3, 0], [-1e-3, 0, 0], [0, 0, 0]]])        # a small rotation: no stress
    assert np.abs(ar.stress(rot, lam, mu)).max() == 0.0
    assert ar.criterion_kind("beam_stress") == "principal" and ar.criterion_kind("hydrostatic") == "hydrostatic"
    with pytest.raises(ValueError):
        ar.criterion_ratio(sig, "tresca", st)


# ----------------------------------------------------------------------------- the pre-run
def _spall_check(overrides, t_tol):
    from interface_server.auto_region import choose_from, prerun

    s = load_scene("spall-bar", ["model=coupled", "regions.dem=auto"] + overrides)
    m, ld = s.material, s.load
    th = spall_theory(s.geometry.length, m.E, m.rho, ld.magnitude, m.tensile_strength, ld.pulse_duration,
                      ld.rise_time)
    pre = prerun(s)
    assert s.load.face == "start"                 # struck at x = 0 as the coupled run is: the free face x = L
    first = np.where(np.isnan(pre.mean_first), np.inf, pre.mean_first)
    j = int(np.argmin(first))
    dist = s.geometry.length - pre.mean_x[j]
    # where and when the section-mean tension first reaches the strength: the 1D theory's spall plane.
    # Time: the 3D bar rings (its free face overshoots the 1D stress by 6-8 %, docs/validation.md 9.2) and
    # the full DEM's first spall is +4.3-5.5 % late on this bar: t_tol. Position: within the pulse's rise
    # c t_r (2.9 mm), over which the 1D front itself is spread
    assert first[j] == pytest.approx(th["time"], rel=t_tol)
    assert abs(dist - th["distance"]) < th["c"] * ld.rise_time
    # the reflected tension's peak away from the free face is sigma0 (3 sigma_t), +-12 % (the same ringing)
    far = (s.geometry.length - pre.mean_x > 12e-3) & (s.geometry.length - pre.mean_x < 28e-3)
    assert np.median(pre.mean_peak[far]) == pytest.approx(ld.magnitude / m.tensile_strength, rel=0.12)
    ch = choose_from(pre, s)
    # the elastic reflected pulse puts 3 sigma_t of tension through the whole bar within 16 us: the region
    # is the whole bar, no room for a zone, and the statement says so
    assert ch.model == "dem" and "whole body is DEM" in ch.statement()
    # the full DEM keeps the pre-run's struck face, so that the record's x are the run's
    assert ch.overrides("rec.json", face=s.load.face) == ["model=dem", "load.face=start", 'regions.auto_record="rec.json"']
    return pre, ch, th


def test_prerun_spall_bar_against_the_1d_theory():
    """h_C = 1 mm (800 nodes, ~2 s): measured t +3.3 %, the plane 4.0 mm from the free face (theory 6.2)."""
    _spall_check(["cnem.h=1mm"], t_tol=0.05)


@pytest.mark.slow
def test_prerun_spall_bar_scene_resolution():
    """The scene's own h_C = 0.5 mm (5 120 nodes, ~20 s): measured t +1.0 %, the plane 4.0 mm off the face."""
    _spall_check([], t_tol=0.03)


def test_resolver_pins_a_full_cnem_when_nothing_exceeds(tmp_path, monkeypatch):
    from interface_server.auto_region import scene_overrides

    monkeypatch.setenv("BDCOUPLE_CACHE", str(tmp_path))
    s = load_scene("validation-tension", ["model=coupled", "regions.dem=auto", "material.tensile_strength=50MPa",
                                          "cnem.h=5mm", "time.duration=60us"])
    lines = scene_overrides(s)
    assert lines[0] == "model=cnem" and lines[1].startswith("regions.auto_record=")
    # 1000 N on 314 mm^2 is 3.2 MPa; its dynamic peak stays near twice that: far under half of 50 MPa
    import json
    rec = json.loads((tmp_path / "auto-region").joinpath(next((tmp_path / "auto-region").iterdir()).name).read_text())
    assert 0.02 < rec["peak"] < 0.25 and rec["model"] == "cnem"
    pinned = load_scene("validation-tension", ["model=coupled", "regions.dem=auto", "material.tensile_strength=50MPa",
                                               "cnem.h=5mm", "time.duration=60us"] + lines)
    assert pinned.model == "cnem" and scene_overrides(pinned) == []          # pinned once
    assert scene_overrides(load_scene("validation-tension", ["model=coupled"])) == []   # given regions: nothing
    with pytest.raises(SceneError, match="tensile_strength"):
        scene_overrides(load_scene("validation-tension", ["model=coupled", "regions.dem=auto"]))
    with pytest.raises(SceneError, match="1D"):
        scene_overrides(load_scene("chain1d-step", ["regions.dem=auto"]))
    assert math.isfinite(rec["prerun"]["wall_s"])


def test_run_writes_the_record_and_regions_png(tmp_path, monkeypatch):
    """``bdcouple run`` of a coupled scene with regions.dem = auto whose criterion stays under the threshold:
    it runs as a full CNEM (~5 s), keeps the pre-run's record and draws regions.png."""
    import json

    from common.cli.main import main
    from common.io.report import summarize
    from common.io.report_regions import RECORD_NAME

    monkeypatch.setenv("BDCOUPLE_CACHE", str(tmp_path / "cache"))
    run_dir = tmp_path / "run"
    sets = ["model=coupled", "regions.dem=auto", "material.tensile_strength=50MPa", "cnem.h=5mm",
            "time.duration=40us", "outputs.interval=20"]
    code = main(["run", "validation-tension", *sum((["--set", s] for s in sets), []), "--run-dir", str(run_dir),
                 "--no-progress", "--report", "--yes"])
    assert code == 0
    rec = json.loads((run_dir / RECORD_NAME).read_text())
    assert rec["model"] == "cnem" and len(rec["nodes"]["peak"]) == len(rec["nodes"]["x"]) > 100
    # the section mean never exceeds the layer's largest node
    assert max(rec["section"]["peak"]) <= rec["peak"] + 1e-12 and len(rec["section"]["x"]) == len(rec["layers_x"])
    s = summarize(run_dir)
    assert s["model"] == "cnem" and s["auto_region_model"] == "cnem" and s["auto_region_peak"] == rec["peak"]
    assert s["auto_regions"] == [] and (run_dir / "report" / "regions.png").stat().st_size > 10_000


def test_the_cheaper_of_the_layouts_holding_the_regions():
    lay = ar.layout([(30e-3, 40e-3)], 40e-3, 2.5e-3, 1e-3)
    assert lay.model == "coupled" and ar.cheapest(lay, 5.0, 6.0) is lay          # coupled estimated cheaper: kept
    full = ar.cheapest(lay, 7.0, 2.5)                                              # the continuum costs more
    assert full.model == "dem" and full.dem_span == (0.0, 40e-3) and full.regions == lay.regions
    assert "2.8 times the full DEM" in full.notes[-1]
    assert ar.cheapest(ar.layout([], 40e-3, 2.5e-3, 1e-3), 9.0, 1.0).model == "cnem"   # no DEM stays no DEM


def test_prerun_leaves_out_the_load_platen():
    """The DEM's bonds within LOAD_GRIP diameters of the loaded face never break: the pre-run keeps no node
    there, and on the notched box in tension its criterion then peaks at the notch (before, the point loads'
    concentration next to the face, 143 % of the strength at x = 95 mm, outranked the notch's 142 %)."""
    from dem_solver.beam3d import LOAD_GRIP
    from interface_server.auto_region import prerun

    scene = load_scene("notched-fracture", ["regions.dem=auto"])
    pre = prerun(scene)
    grip = LOAD_GRIP * 2.0 * scene.dem.mean_radius
    assert np.all(pre.x[:, 0] <= scene.geometry.length - grip)
    g = scene.geometry
    x_peak = float(pre.x[np.argmax(pre.peak), 0])
    assert abs(x_peak - g.notch_x) <= 0.5 * g.notch_width + scene.cnem.h   # the notch's layer or its neighbour
