"""The coupling-parameter advisor: the paper section 4.3 rules, "auto" in scenes, ``bdcouple advise``.

Rule values are checked against the paper's own numbers (section 4.2.5: the optimal h_B of Figs.
38-40; Fig. 41: L_B = 10 mm on the validation beam); the advisor on a small validation beam
(R = 2 mm, h_C = 5 mm: ~110 particles, ~380 nodes, builds in ~1 s).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from common.errors import SceneError
from common.io.scene import load_scene
from common.numerics.coupling_rules import bridging_width, mediator_spacing, resolve
from interface_server.studies.advise import adjusted_h_B, advise, detached_particles, deviation, explain_rules

SMALL = ["dem.mean_radius=2mm", "cnem.h=5mm"]


def test_rules_reproduce_the_paper_choices():
    # validation beam (h_C = 4 mm, R = 1 mm): the paper's L_B = 10 mm (Fig. 41)
    assert bridging_width(4e-3, 1e-3).value == pytest.approx(10e-3, rel=1e-12)
    # paper 4.2.5 optimal h_B / h_D, with the paper beam's h_C = 0.47 mm: 3 (h_C = 10 h_D, L_B = 2 mm),
    # 2 (h_C = 5 h_D, L_B = 2 mm), 9 (h_C = 10 h_D, L_B = 6 mm); the rule within 15 % of each (the paper
    # tried whole multiples of h_D only: its optimum is known to +-0.5 h_D)
    h_C = 0.47e-3
    for ratio, L_B, paper in ((10, 2e-3, 3), (5, 2e-3, 2), (10, 6e-3, 9)):
        h_D = h_C / ratio
        got = mediator_spacing(h_C, h_D, L_B).value / h_D
        assert abs(got / paper - 1) < 0.15, (ratio, L_B, got, paper)


def test_rules_bounds_and_order():
    # h_D <= h_B <= min(h_C, L_B / 2) whatever the inputs
    for h_C, h_D, L_B in ((4e-3, 1e-3, 10e-3), (1e-3, 1e-3, 3e-3), (5e-3, 0.1e-3, 50e-3), (2e-3, 0.5e-3, 1.5e-3)):
        h = mediator_spacing(h_C, h_D, L_B).value
        assert min(h_D, h_C, L_B / 2) - 1e-15 <= h <= min(h_C, L_B / 2) + 1e-15
    # a wide zone widens h_B in proportion (paper Fig. 40), up to h_C
    assert mediator_spacing(0.47e-3, 0.047e-3, 6e-3).value == pytest.approx(
        3 * mediator_spacing(0.47e-3, 0.047e-3, 2e-3).value, rel=0.1)
    # L_B first, then h_B from it, then l = h_B; a given h_B asks two mediator cells of L_B
    ch = resolve(None, None, None, h_C=4e-3, h_D=1e-3)
    assert ch["l"].value == ch["h_B"].value and ch["h_B"].value <= ch["L_B"].value / 2
    assert resolve(8e-3, None, None, h_C=4e-3, h_D=1e-3)["L_B"].value == pytest.approx(16e-3)
    kept = resolve(3e-3, 12e-3, 1e-3, h_C=4e-3, h_D=1e-3)
    assert [kept[k].value for k in ("h_B", "L_B", "l")] == [3e-3, 12e-3, 1e-3]
    assert not any(c.auto for c in kept.values())
    with pytest.raises(ValueError):
        bridging_width(0.0, 1e-3)


def test_scene_auto_values():
    s = load_scene("validation-tension", ["model=coupled", "coupling.h_B=auto", "coupling.L_B=auto"])
    assert s.coupling.auto == ("h_B", "L_B", "l")
    assert s.coupling.L_B == pytest.approx(10e-3) and s.coupling.h_B == pytest.approx(2e-3)
    assert s.coupling.junction_length == s.coupling.h_B
    assert s.bridge == pytest.approx((80e-3, 90e-3))
    given = load_scene("validation-tension", ["model=coupled"])
    assert given.coupling.auto == ("l",) and given.coupling.h_B == 4e-3      # the scenes' coarse h_B = h_C
    # the resolved text keeps "auto": every process resolves it the same way
    assert 'h_B = "auto"' in s.text


def test_scene_auto_bad_requests():
    # the rule's zone does not fit: the error names the field, says it was auto and what to do
    with pytest.raises(SceneError, match=r"coupling\.L_B.*auto = 0\.01 m.*set it by hand"):
        load_scene("validation-tension", ["model=coupled", "coupling.L_B=auto", "regions.dem_start=95mm"])
    with pytest.raises(SceneError, match=r"coupling\.h_B.*\"auto\""):
        load_scene("validation-tension", ["model=coupled", "coupling.h_B=fine"])
    with pytest.raises(SceneError, match=r"coupling\.h_B.*>0"):
        load_scene("validation-tension", ["model=coupled", "coupling.h_B=-1mm"])


def test_advise_small_beam_counts_and_cond():
    adv = advise("validation-tension", SMALL + ["coupling.h_B=auto"])
    h_D, h_C = 2e-3, 5e-3
    assert adv.values["h_B"] == pytest.approx(math.sqrt(h_D * h_C))       # L_B = 10 mm < 4.26 h_C: no widening
    assert adv.values["l"] == adv.values["h_B"]
    c = adv.counts
    assert c["mediator"] > 8 and c["particles_in_zone"] > 20 and c["cnem_in_zone"] > 20
    assert c["particles_bridge"] >= c["particles_in_zone"] and 0 <= c["uncovered"] < 1
    assert adv.cond_A > 1 and np.isfinite(adv.cond_A) and adv.l_opt > 0
    text = adv.text()
    for word in ("L_B = 10 mm", "h_B = 3.162 mm", "Cond(A)", "l_opt", "mediator nodes", "particles"):
        assert word in text, word


def test_advise_warns_and_refuses():
    scene = load_scene("validation-tension", ["model=coupled"] + SMALL + ["coupling.h_B=1mm", "coupling.weight=linear",
                                                                          "coupling.eps=0.01"])
    values, lines, warns = explain_rules(scene)
    warns = "\n".join(warns)
    assert "outside h_D" in warns and "weight = linear" in warns and "eps = 0.01" in warns
    assert "narrower than the rule's 20 mm" in warns    # 5 particle diameters of R = 2 mm
    assert values["h_B"] == 1e-3 and any("given (the rule would choose" in line for line in lines)
    with pytest.raises(SceneError, match="coupled"):
        advise("validation-tension", SMALL + ["model=dem"])
    with pytest.raises(SceneError, match="dim"):
        advise("chain1d-step")


def test_deviation_sign_and_adjustment():
    t = np.linspace(0.0, 1e-4, 500)
    ref = 1.0 - np.cos(2e4 * math.pi * t)
    assert deviation(t, ref, t, ref)["sign"] == 0
    inward = deviation(t, 1.0 - 0.9 * np.cos(2e4 * math.pi * t), t, ref)
    outward = deviation(t, 1.0 - 1.1 * np.cos(2e4 * math.pi * t), t, ref)
    assert inward["sign"] == -1 and outward["sign"] == 1
    assert inward["swing"] == pytest.approx(0.9, rel=1e-3) and inward["rel_l2"] > 0
    s = load_scene("validation-tension", ["model=coupled", "coupling.h_B=2mm"])   # h_D = 1, h_C = 4 mm
    assert adjusted_h_B(s, -1) == pytest.approx(math.sqrt(2e-3 * 4e-3), rel=1e-3)   # grows toward h_C
    assert adjusted_h_B(s, 1) == pytest.approx(math.sqrt(2e-3 * 1e-3), rel=1e-3)    # shrinks toward h_D
    assert adjusted_h_B(s, 0) == 2e-3


def test_advise_check_runs_and_recommends():
    """--check on the small beam: one reference and one or two coupled runs of one period (~5 s)."""
    adv = advise("validation-tension", SMALL, check=True, l_curve=False)
    ck = adv.check
    assert ck["first"]["rel_l2"] < 0.2 and np.isfinite(ck["first"]["swing"])
    assert ck["recommended_h_B"] in (ck["h_B"], ck.get("adjusted_h_B"))
    if ck["first"]["sign"] != 0:
        assert "second" in ck and (ck["adjusted_h_B"] > ck["h_B"]) == (ck["first"]["sign"] < 0)
    assert "check:" in adv.text()


def test_dem_lead_extends_the_dem_only():
    s = load_scene("validation-tension", ["model=coupled", "regions.dem_lead=3mm"])
    assert s.dem_extent == pytest.approx((77e-3, 100e-3)) and s.bridge == pytest.approx((80e-3, 90e-3))
    assert s.cnem_extent == pytest.approx((0.0, 90e-3))
    assert load_scene("validation-tension", ["model=dem", "regions.dem_lead=3mm"]).dem_extent == (0.0, 0.1)
    with pytest.raises(SceneError, match=r"regions\.dem_lead.*below dem_start"):
        load_scene("validation-tension", ["model=coupled", "regions.dem_lead=80mm"])
    values, lines, warns = explain_rules(load_scene("validation-tension", ["model=coupled", "regions.dem_lead=0"]))
    assert values["dem_lead"] == pytest.approx(3e-3) and any("dem_lead" in w for w in warns)
    # "auto" (the validation scenes' own value): three mean radii of the run, no warning
    for radius, lead in (("1mm", 3e-3), ("0.4mm", 1.2e-3)):
        s = load_scene("validation-tension", ["model=coupled", f"dem.mean_radius={radius}"])
        assert s.regions.dem_lead == pytest.approx(lead) and s.dem_extent == pytest.approx((80e-3 - lead, 0.1))
        assert not any("dem_lead" in w for w in explain_rules(s)[2])
    with pytest.raises(SceneError, match=r"regions\.dem_lead.*\"auto\""):
        load_scene("validation-tension", ["regions.dem_lead=3R"])


def test_detached_particles_found():
    class _S:
        n = 5

    class _B:
        pairs = np.array([[0, 1], [1, 2], [3, 4]])

    class _D:
        state, bonds = _S(), _B()

    assert detached_particles(_D()) == [3, 4]      # the pair 3-4 is not bonded to the body 0-1-2
    _B.pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    assert detached_particles(_D()) == []


def test_advise_regions_no_dem_needed_on_the_elastic_beam(tmp_path, monkeypatch):
    """The validation tension beam with silica's 50 MPa: the pre-run (~2 s) finds the criterion far under half of
    it, and the advisor says the continuum alone answers the scene, with the cost model's ratio."""
    from common.numerics.cost import estimate

    monkeypatch.setenv("BDCOUPLE_CACHE", str(tmp_path))
    adv = advise("validation-tension", ["material.tensile_strength=50MPa"], coupling=False)
    reg = adv.regions
    assert reg["model"] == "cnem"
    # 1000 N on the 314 mm^2 section is 3.2 MPa (6.4 % of 50 MPa); the step's dynamic overshoot (x2) and the
    # clamp's stress concentration keep it within a factor 5 of that, far under the threshold of 50 %
    peak = reg["choice"].peak
    assert 1000.0 / (math.pi * 0.01**2) / 50e6 < peak < 5 * 1000.0 / (math.pi * 0.01**2) / 50e6
    text = adv.text()
    assert f"peaks at {100 * peak:.3g} % of the strength: the continuum alone answers this scene" in text
    s_dem = load_scene("validation-tension", ["model=dem", "material.tensile_strength=50MPa"])
    s_cnem = load_scene("validation-tension", ["model=cnem", "material.tensile_strength=50MPa"])
    ratio = estimate(s_dem).wall_s / estimate(s_cnem).wall_s
    assert ratio > 1 and f"run `--set model=cnem`, {ratio:.3g} times cheaper than the full DEM" in text
    assert "coupling parameters" not in text                    # coupling = False: no engine built


def test_advise_regions_without_a_strength():
    # nothing can break (no strength, dem.failure = none): no pre-run, no DEM needed, the same cost line
    reg = advise("validation-tension", SMALL, coupling=False).regions
    assert reg["model"] == "cnem" and "choice" not in reg and "nothing in this scene can break" in reg["lines"][0]
    w, c = reg["wall_dem"], reg["wall_cnem"]    # R = 2 mm: the cost model finds this DEM the cheaper one
    assert (f"{w / c:.3g} times cheaper than the full DEM" if w >= c else f"{c / w:.3g} times dearer than the full DEM") \
        in reg["lines"][0]


def test_advise_regions_coupled_on_a_long_spall_bar(tmp_path, monkeypatch):
    """An 80 mm spall bar with a 1.5 us rise, recorded until the reflected tension is ~20 mm back in (pre-run
    ~4 s, 1 600 nodes): the DEM region from where that tension reaches half the strength, the zone below it,
    and the cost model's figures, coupled cheaper than the full DEM (R = 0.15 mm: 42 000 particles)."""
    from common.numerics.cost import estimate
    from common.numerics.spall import spall_theory

    monkeypatch.setenv("BDCOUPLE_CACHE", str(tmp_path))
    sets = ["geometry.length=80mm", "time.duration=17.9us", "load.rise_time=1.5us", "cnem.h=1mm",
            "dem.mean_radius=0.15mm"]
    adv = advise("spall-bar", sets, coupling=False)
    reg, s = adv.regions, adv.scene
    ch = reg["choice"]
    assert reg["model"] == "coupled" and len(ch.intervals) == 1
    # 1D: the reflected pulse's front, rising to sigma0 over t_r, passes half the strength (sigma_t / 2) a time
    # t_r sigma_t / (2 sigma0) after it starts; by the end T it is back c (T - L/c - that) from the free face
    th = spall_theory(s.geometry.length, s.material.E, s.material.rho, s.load.magnitude, s.material.tensile_strength,
                      s.load.pulse_duration, s.load.rise_time)
    reach = th["c"] * (s.time.duration - s.geometry.length / th["c"]
                       - s.load.rise_time * 0.5 * s.material.tensile_strength / s.load.magnitude)
    # the profile is read at the node layers (h_C = 1 mm) and the 3D front's P-wave precursor runs ahead of the
    # bar wave: two layer spacings (measured 1.2 mm deeper)
    assert abs(ch.intervals[0][0] - (s.geometry.length - reach)) < 2 * s.cnem.h
    assert ch.intervals[0][1] == pytest.approx(s.geometry.length)
    assert ch.regions[0][0] == pytest.approx(ch.intervals[0][0] - ch.margin)
    m = s.material
    c_p = math.sqrt(m.E / m.rho * (1 - m.nu) / ((1 + m.nu) * (1 - 2 * m.nu)))
    assert ch.margin == pytest.approx(c_p * s.load.rise_time, rel=1e-12)    # c_P t_r = 8.9 mm > 5 diameters (1.5 mm)
    assert reg["dem_start"] == pytest.approx(ch.regions[0][0] - s.coupling.L_B)
    w_auto = estimate(load_scene("spall-bar", ["model=coupled"] + sets + [f"regions.dem_start={reg['dem_start']!r}"]))
    w_dem = estimate(load_scene("spall-bar", ["model=dem"] + sets))
    assert w_auto.wall_s < w_dem.wall_s and reg["particles_auto"] == w_auto.particles < w_dem.particles
    text = adv.text()
    assert f"{w_auto.particles:,} particles" in text and f"{w_dem.wall_s / w_auto.wall_s:.3g} times cheaper than the full DEM" in text
