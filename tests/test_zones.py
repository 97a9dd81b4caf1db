"""Several bridging zones: a DEM region inside the body (CNEM | DEM | CNEM), its weights, its coupler,
the protocol's version 3, and the 1D chain crossing both zones (in process and over the real processes)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.errors import ProtocolError, SceneError, SceneErrors
from common.io.scene import load_scene
from common.numerics.weights import Zone, side_weight, zones_weight
from common.transport import protocol as P
from interface_server.coupling import Coupler, SideData
from interface_server.local import build_engines, run_local
from interface_server.zones import ZonedCoupler

# a 160 mm chain: CNEM [0, 44] | DEM [40, 120] | CNEM [116, 160] mm, the packet in the DEM's middle (80 mm),
# 36 mm from either zone: the layout is the mirror image of itself about x = 80 mm
BASE = ["geometry.length=160mm", "outputs.checkpoints=[]", "time.duration=14us", "load.center=80mm"]
TWO = BASE + ["regions.dem_end=120mm"]


def test_zone_weights_are_the_one_zone_law_oriented():
    x = np.linspace(0.0, 0.16, 321)
    one = Zone(0.04, 0.044, 1)
    left, right = Zone(0.04, 0.044, 1), Zone(0.116, 0.120, -1)
    for role in ("cnem", "dem"):
        w2 = zones_weight(role, x, (left, right), "cubic", 0.05)
        # left of the middle: the one-zone law exactly; right of it: the same law mirrored about x = 80 mm
        m = x <= 0.08
        np.testing.assert_array_equal(w2[m], side_weight(role, x[m], one.extent, "cubic", 0.05))
        np.testing.assert_allclose(w2[~m], zones_weight(role, 0.16 - x[~m], (one,), "cubic", 0.05), rtol=0,
                                   atol=1e-12)  # 1e-12: the mirrored coordinate's round-off through the cubic
    a = zones_weight("cnem", x, (left, right), "linear", 0.05)
    d = zones_weight("dem", x, (left, right), "linear", 0.05)
    inside = left.contains(x) | right.contains(x)
    np.testing.assert_allclose(a[inside] + d[inside], 1.0, rtol=0, atol=1e-15)  # a partition of unity (1 - a)
    # beyond its own side each model keeps the zone's clipped value eps (no dof of it lies there but by round-off)
    assert np.all(a[(x > 0.044) & (x < 0.116)] == 0.05) and np.allclose(d[(x < 0.04) | (x > 0.12)], 0.05,
                                                                         rtol=1e-14)


def test_scene_layout_and_its_refusals():
    s = load_scene("chain1d-reflection", TWO)
    assert [(z.b0, z.b1, z.dem_side) for z in s.zones] == [(0.04, pytest.approx(0.044), 1),
                                                           (pytest.approx(0.116), 0.12, -1)]
    assert s.dem_extent == (0.04, 0.12) and len(s.cnem_extents) == 2
    with pytest.raises(ValueError, match="2 zone"):
        s.bridge  # the single-zone accessor refuses rather than answer for one zone of two
    # a DEM at the body's start: one zone, the DEM before it
    start = load_scene("chain1d-reflection", BASE + ["regions.dem_start=0", "regions.dem_end=120mm",
                                                     "load.center=60mm"])
    assert [(z.b0, z.b1, z.dem_side) for z in start.zones] == [(pytest.approx(0.116), 0.12, -1)]
    assert start.dem_extent == (0.0, 0.12) and start.cnem_extents == ((pytest.approx(0.116), 0.16),)
    bad = {"regions.dem_end=30mm": "regions.dem_end",                  # before the start
           "regions.dem_end=159.5mm": "regions.dem_end",               # less than 2 h_C of pure CNEM after it
           "regions.dem_end=48mm": "coupling.L_B"}                     # two zones leave no pure DEM
    for item, field in bad.items():
        with pytest.raises((SceneError, SceneErrors)) as exc:
            load_scene("chain1d-reflection", BASE + [item])
        assert field in str(exc.value), (item, str(exc.value))


def _chain_run(sets):
    scene = load_scene("chain1d-reflection", sets)
    run = run_local(scene, build_engines(scene), record_every=100)
    e0 = sum(run.series(r, "energy/kinetic")[0] + run.series(r, "energy/internal")[0] for r in run.samples)
    return scene, run, run.series("dem", "energy/pure")[-1] / e0


def test_chain_crossing_either_zone_reflects_as_one_zone():
    """The packet leaving the DEM through the second zone (toward +x) reflects what it reflects through a
    single zone (toward -x, the classic layout), and the mirrored runs of the two-zone layout agree."""
    _, one, r_one = _chain_run(BASE + ["load.direction=-1"])
    _, left, r_left = _chain_run(TWO + ["load.direction=-1"])
    _, right, r_right = _chain_run(TWO + ["load.direction=1"])
    assert 0 < r_one < 1e-3  # the cubic weight's reflection here: 5.9e-5 of the packet's energy
    # the layout is its own mirror image: only the round-off of the mirrored positions differs (measured 5e-11)
    assert r_right == pytest.approx(r_left, rel=1e-8)
    # against one zone: the DEM ends at 120 mm instead of 160 (the packet's envelope is e^-49 there); measured
    # 4e-6 relative, 1e-4 leaves room for the chain's dispersion tail reaching the far zone
    assert r_right == pytest.approx(r_one, rel=1e-4)
    assert max(right.residual) < 1e-12 and max(one.residual) < 1e-12  # the constraint holds (m/s; v ~ 1e-1)
    # energy: the two zones' balance is the one zone's (both +1.1e-3 of the packet's energy over the crossing, the
    # one-zone scene's known drift; 1e-3 relative between the layouts, the same order as the reflections' above)
    drift = [(r.total_energy()[-1] - r.total_energy()[0]) / r.total_energy()[0] for r in (one, right)]
    assert drift[1] == pytest.approx(drift[0], rel=1e-3) and abs(drift[1]) < 2e-3


def _side(x, rng):
    n = x.size
    return SideData(np.arange(n), x.reshape(-1, 1), rng.uniform(0.5, 1.5, n) * 1e-6, 1e-8)


def test_zoned_coupler_is_the_block_diagonal_solve():
    """Two zones solved block by block equal the whole system solved at once: the zones share no dof, so the
    assembled A is block diagonal and its solution the blocks' (rtol 1e-9: a sparse LU per block against one
    dense solve, A's condition ~1e2 times the round-off of the products)."""
    rng = np.random.default_rng(7)
    zones = (Zone(0.04, 0.044, 1), Zone(0.116, 0.12, -1))
    xc = np.concatenate([np.arange(0.0396, 0.0445, 4e-4), np.arange(0.1156, 0.1205, 4e-4)])
    xd = np.concatenate([np.arange(0.0400, 0.0442, 1e-4), np.arange(0.1158, 0.1201, 1e-4)])
    cnem, dem = _side(xc, rng), _side(xd, rng)
    dt = 1e-8

    def make(c, d, zone):
        return Coupler(c, d, zone, 2e-4, 2e-4, dt)

    zc = ZonedCoupler(cnem, dem, zones, make, dt)
    assert zc.n_mediator == sum(c.n_mediator for c in zc.couplers) == 2 * 21
    v_c, v_d = rng.normal(size=xc.size), rng.normal(size=xd.size)
    res = zc.solve(v_c, v_d)
    # the whole system at once: the operators of both zones stacked over all dofs
    import scipy.sparse as sp

    ic, idd = zc._idx["cnem"], zc._idx["dem"]
    rows_c, rows_d = [], []
    for k, c in enumerate(zc.couplers):
        Cc = sp.lil_matrix((c.n_mediator, xc.size))
        Cc[:, ic[k]] = c.C_C.toarray()
        Cd = sp.lil_matrix((c.n_mediator, xd.size))
        Cd[:, idd[k]] = c.c_D.toarray()
        rows_c.append(Cc.tocsr()), rows_d.append(Cd.tocsr())
    C_C, c_D = sp.vstack(rows_c).tocsr(), sp.vstack(rows_d).tocsr()
    # the coupler's own stacked operators (the linear analysis uses them) are these
    assert abs(zc.C_C - C_C).max() == 0 and abs(zc.c_D - c_D).max() == 0
    A = 0.5 * dt * (C_C @ sp.diags(1 / cnem.masses) @ C_C.T + c_D @ sp.diags(1 / dem.masses) @ c_D.T)
    lam = np.linalg.solve(A.toarray(), C_C @ v_c - c_D @ v_d)
    np.testing.assert_allclose(res["lambda"], lam, rtol=1e-9, atol=1e-12 * np.abs(lam).max())
    np.testing.assert_allclose(res["g_cnem"], -(C_C.T @ lam) / cnem.masses, rtol=1e-9,
                               atol=1e-12 * np.abs(res["g_cnem"]).max())
    assert res["residual"] < 1e-10 * np.abs(v_c).max()  # both constraints met after the correction
    # the condition number of the whole A is its blocks' extreme eigenvalues' ratio
    ev = np.linalg.eigvalsh(A.toarray())
    assert zc.cond_A == pytest.approx(ev[-1] / ev[0], rel=1e-6)  # two eigensolvers' round-off on cond ~1e2


def test_protocol_version_3_carries_the_zones():
    zones = load_scene("chain1d-reflection", TWO).zones
    msg = P.setup_for(1e-8, 10, zones, {}, 3, "dem")
    P.validate(msg, "interface")
    assert msg["zones"] == [[0.04, pytest.approx(0.044), 1], [pytest.approx(0.116), 0.12, -1]]
    assert msg["zone"] == [0.04, pytest.approx(0.044)]  # the first, for a reader of version 2
    for v in (1, 2):  # an adapter of version 1 or 2 knows one zone with the DEM beyond it: refused, named
        with pytest.raises(ProtocolError, match=f"dem speaks protocol version {v}, which knows one bridging zone"):
            P.setup_for(1e-8, 10, zones, {}, v, "dem")
    one = load_scene("chain1d-reflection").zones
    assert "zones" not in P.setup_for(1e-8, 10, one, {}, 2, "dem")  # the classic layout still speaks 2
    bad = dict(msg, zones=[[0.05, 0.04, 1]])
    with pytest.raises(ProtocolError, match="'zones' must be"):
        P.validate(bad, "interface")


@pytest.mark.integration
def test_two_zones_over_the_real_processes(tmp_path):
    """`bdcouple run` of CNEM | DEM | CNEM (three processes over Zenoh on loopback) reproduces the in-process
    run to round-off (same engines, same arithmetic)."""
    from common.io.results import read_run

    exe = Path(sys.executable).parent / "bdcouple"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "common.cli.main"]
    sets = TWO + ["load.direction=1"]
    out = subprocess.run(cmd + ["run", "chain1d-reflection", "--run-dir", str(tmp_path / "run"), "--no-progress"]
                         + [a for s in sets for a in ("--set", s)], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-3000:]
    data = read_run(tmp_path / "run")
    scene, local, _ = _chain_run(sets)
    np.testing.assert_allclose(data["dem"]["energy/pure"][-1], local.samples["dem"][-1]["energy/pure"], rtol=1e-9)
    np.testing.assert_allclose(data["cnem"]["energy/pure"][-1], local.samples["cnem"][-1]["energy/pure"], rtol=1e-9)
    assert data["interface"]["multipliers/lambda"].shape[1] == 2 * 21  # both zones' mediators


# the coarse 3D beam of tests/test_coupled3d.py with its DEM in the middle: CNEM [0, 40] | DEM [30, 70] | CNEM [60, 100] mm
BEAM3D = ["model=coupled", "geometry.diameter=20mm", "geometry.length=100mm", "dem.mean_radius=2mm", "cnem.h=5mm",
          "regions.dem_start=30mm", "regions.dem_end=70mm", "coupling.L_B=10mm", "coupling.h_B=5mm",
          "coupling.weight=cubic", "coupling.eps=0.05", "coupling.l=auto", "regions.dem_lead=0"]


def _beam(sets):
    scene = load_scene("validation-tension", BEAM3D + sets)
    return scene, build_engines(scene)


def test_two_part_cnem_is_two_bodies():
    """The CNEM of CNEM | DEM | CNEM: its two cylinders' volume, no natural neighbour across the gap (no
    stiffness couples a node of one part to one of the other), and the bridge nodes of both zones."""
    scene, e = _beam([])
    c = e["cnem"]
    x = c.x0[:, 0]
    part = (x > 0.05).astype(int)
    K = c.K.tocoo()
    assert not np.any(part[K.row // 3] != part[K.col // 3])  # block diagonal: the parts do not touch
    # the volume: two cylinders of 40 mm (the node sets' hulls are scaled to pi R^2 L; 1e-9: the carving's check)
    assert float(c.ni.volumes.sum()) == pytest.approx(np.pi * 0.01**2 * 0.08, rel=1e-9)
    xb = x[c.bridge]
    assert xb.min() >= 0.03 - 1.5 * 0.005 - 1e-9 and xb.max() <= 0.07 + 1.5 * 0.005 + 1e-9
    assert np.any(xb < 0.05) and np.any(xb > 0.05)
    d = e["dem"]
    assert d.bridge.size and not d.clamped.any() and d.loaded.size == 0  # the DEM holds no end of the beam


def test_two_zones_3d_uniform_velocity_is_consistent():
    """Both models at 1 m/s along x with two zones: the constraint residual is round-off and the velocity stays
    uniform (each zone's operators reproduce a uniform field on both sides exactly)."""
    scene, e = _beam(["load.kind=velocity", "load.magnitude=1 m/s", "bc.clamped=[]"])
    run = run_local(scene, e, n_steps=50)
    assert len(run.coupler.couplers) == 2
    d, c = e["dem"], e["cnem"]
    assert max(run.residual) < 1e-12  # m/s, against 1 m/s
    assert max(np.ptp(d.state.v[:, 0]), np.ptp(c.v[:, 0])) < 1e-10
    E = run.total_energy()
    assert np.max(np.abs(E - E[0])) < 1e-10 * E[0]


def test_two_zones_3d_tension_energy_and_constraint():
    """A 1000 N step at the CNEM's free end, the other CNEM part clamped, the wave through both zones: the
    constraint holds every step and the energy balance closes within 1 % of the external work (the one-zone
    test's bound in tests/test_coupled3d.py)."""
    scene, e = _beam([])
    run = run_local(scene, e, n_steps=800)
    E = run.total_energy()
    W = run.series("cnem", "energy/external_work")
    assert np.all(np.array(run.residual) < 1e-8)
    assert float(np.max(np.abs(E - E[0]))) < 0.01 * np.max(np.abs(W))
    assert np.max(np.abs(W)) > 0 and np.all(np.isfinite(run.series("cnem", "free_end/displacement")))


# several DEM regions: CNEM [0, 44] | DEM [40, 84] | CNEM [80, 124] | DEM [120, 160] | CNEM [156, 200] mm
SEVERAL = ["geometry.length=200mm", "outputs.checkpoints=[]", "load.width=3mm", "load.center=62mm",
           'regions.dem_regions=[["40mm", "84mm"], ["120mm", "160mm"]]', "time.duration=14us"]


def test_several_regions_layout_and_refusals():
    s = load_scene("chain1d-reflection", SEVERAL)
    assert [(round(z.b0 * 1e3, 6), round(z.b1 * 1e3, 6), z.dem_side) for z in s.zones] == [
        (40, 44, 1), (80, 84, -1), (120, 124, 1), (156, 160, -1)]
    assert s.dem_extents == ((0.04, 0.084), (0.12, 0.16))
    assert [tuple(round(v * 1e3, 6) for v in p) for p in s.cnem_extents] == [(0, 44), (80, 124), (156, 200)]
    for regions, field in ((
            '[["40mm", "84mm"], ["84.5mm", "160mm"]]', "regions.dem_regions"),   # CNEM gap below 2 h_C
            ('[["40mm", "84mm"], ["60mm", "160mm"]]', "regions.dem_regions"),  # overlapping
            ('[["40mm", "84mm"], ["120mm", "210mm"]]', "regions.dem_regions"),  # beyond the body
            ('[["40mm"]]', "regions.dem_regions[0]")):
        with pytest.raises((SceneError, SceneErrors)) as exc:
            load_scene("chain1d-reflection", SEVERAL[:-2] + [f"regions.dem_regions={regions}"])
        assert field in str(exc.value), (regions, str(exc.value))


def test_several_regions_1d_packet_and_counts():
    """A packet from the first DEM region through the CNEM between the regions into the second: every zone's
    constraint holds, the energy balance is the one-zone layout's, and the cost model counts the particles,
    nodes and mediator nodes the engines build."""
    from common.numerics import cost

    scene = load_scene("chain1d-reflection", SEVERAL + ["load.direction=1"])
    eng = build_engines(scene)
    assert eng["dem"].n_dofs == cost.particle_count(scene) and eng["cnem"].n_dofs == cost.cnem_node_count(scene)
    run = run_local(scene, eng, record_every=100)
    assert len(run.coupler.couplers) == 4 and run.coupler.n_mediator == cost.mediator_node_count(scene)
    assert max(run.residual) < 1e-12   # m/s, against packet velocities ~0.1 m/s
    E = run.total_energy()
    # four crossings' worth of the chain's and bar's mismatch: within the single zone's 1.1e-3 per crossing
    assert abs(E[-1] - E[0]) < 4 * 1.2e-3 * E[0]
    # at 14 us the packet (62 mm + c t = 142 mm) is in the second region's pure part [124, 156] mm: its kinetic
    # energy, half of the packet's, is there (0.3: room for the share still in flight through the zones)
    x = eng["dem"].sys.x
    ke = eng["dem"].sys.kinetic_per_node()
    assert ke[(x > 0.124) & (x < 0.156)].sum() > 0.3 * E[0]


def test_several_regions_3d_uniform_velocity():
    """Two DEM regions in a 150 mm beam (four zones, three CNEM parts): a uniform velocity stays uniform and
    every zone's residual is round-off."""
    scene = load_scene("validation-tension", BEAM3D[:5] + [
        "geometry.length=150mm", 'regions.dem_regions=[["30mm", "70mm"], ["100mm", "130mm"]]', "coupling.L_B=10mm",
        "coupling.h_B=5mm", "regions.dem_lead=0", "load.kind=velocity", "load.magnitude=1 m/s", "bc.clamped=[]"])
    e = build_engines(scene)
    run = run_local(scene, e, n_steps=50)
    assert len(run.coupler.couplers) == 4 and len(scene.cnem_extents) == 3
    assert max(run.residual) < 1e-12
    # 1e-9: 50 steps' round-off over 385 particles and 540 nodes (measured 3.8e-10)
    assert max(np.ptp(e["dem"].state.v[:, 0]), np.ptp(e["cnem"].v[:, 0])) < 1e-9


def test_automatic_layout_gives_valid_scene_lines():
    """regions.dem = auto's layout of two regions far apart: two DEM regions, whose --set lines build a scene
    with four zones and the DEM where the layout put it."""
    import common.numerics.auto_region as ar
    from interface_server.auto_region import placement_overrides

    sets = ["model=coupled", "cnem.h=2.5mm", "coupling.L_B=5mm", "coupling.h_B=2.5mm"]
    base = load_scene("validation-tension", sets)
    lay = ar.layout([(25e-3, 35e-3), (60e-3, 70e-3)], 0.1, 5e-3, 2 * base.cnem.h, base.regions.dem_lead)
    assert len(lay.dem_regions) == 2
    scene = load_scene("validation-tension", sets + placement_overrides(lay.dem_start, lay.dem_end, lay.dem_regions))
    assert len(scene.zones) == 4
    np.testing.assert_allclose(scene.dem_regions, lay.dem_regions, rtol=0, atol=1e-15)
    one = ar.layout([(25e-3, 75e-3)], 0.1, 5e-3, 2 * base.cnem.h, base.regions.dem_lead)
    scene1 = load_scene("validation-tension", sets + placement_overrides(one.dem_start, one.dem_end, one.dem_regions))
    assert scene1.dem_regions == (pytest.approx((20e-3, 80e-3)),) and len(scene1.zones) == 2


def test_zone_clearance_from_the_expected_cracks():
    """bdcouple advise: each zone's distance from the intervals over the threshold (0 inside one)."""
    from interface_server.studies.advise import zone_clearances

    zones = (Zone(0.03, 0.04, 1), Zone(0.06, 0.07, -1))
    assert zone_clearances(zones, [(0.045, 0.055)]) == [pytest.approx(0.005), pytest.approx(0.005)]
    assert zone_clearances(zones, [(0.035, 0.05)]) == [0.0, pytest.approx(0.01)]
    assert zone_clearances(zones, [(0.045, 0.05), (0.08, 0.09)]) == [pytest.approx(0.005), pytest.approx(0.01)]
    assert zone_clearances(zones, []) == [float("inf")] * 2


def _lammps_reason():
    from dem_solver.lammps import unavailable_reason

    return unavailable_reason()


@pytest.mark.skipif(_lammps_reason() is not None, reason=f"LAMMPS engine unavailable: {_lammps_reason()}")
def test_two_zones_with_the_lammps_engine():
    """The LAMMPS engine takes the built-in model's weights and bridge over both zones: its coupled tension
    step matches the built-in engine's (free end 7.3089 um; measured 1.8e-6 apart: the bpm bond's nonlinear
    terms and acos round-off, docs/validation.md 10)."""
    out = {}
    for engine in ("builtin", "lammps"):
        scene, e = _beam([f"dem.engine={engine}"])
        run = run_local(scene, e, n_steps=300)
        assert max(run.residual) < 1e-12
        out[engine] = run.samples["cnem"][-1]["free_end/displacement"][0]
    assert out["lammps"] == pytest.approx(out["builtin"], rel=1e-4)
