"""Non-convex CNEM domains: a notched box (and a thin slot, a "crack"), carved from Delaunay.

Box 1 x 0.5 x 0.5 m, notch x in [0.4, 0.6] m, 0.2 m deep from the top (z = 0.25 m), grid
spacing h = 0.1 m, seeded jitter. Checks: the carved tetrahedralisation conforms to the
domain; the shape functions reproduce linear fields to round-off inside it, stay >= 0,
match the plain-Python reference (also at the re-entrant edges, where the cell folds and
the tetrahedron's barycentric coordinates take over) and do not see across the notch,
where the unconstrained Delaunay interpolant does; the SCNI cells sum to the domain's
volume and pass the patch test. Run with ``pytest -s`` to see the numbers.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.linalg import spsolve

from cnem_solver.nodes import NotchedBox, box_nodes, notched_box_nodes
from common.errors import SolverError
from common.numerics.nn3d import (KIND_CORNER, KIND_INTERIOR, Triangulation, carve, laplace_reference,
                                  laplace_shape_functions)
from common.numerics.scni import scni, smoothed_gradient, stiffness

H = 0.1


def report(msg: str) -> None:
    print(f"[notch] {msg}")  # visible with pytest -s


def domain(width=0.2, sides="top") -> NotchedBox:
    return NotchedBox(1.0, 0.5, 0.5, notch_x=0.5, notch_width=width, notch_depth=0.2, sides=sides)


@pytest.fixture(scope="module")
def notched():
    d = domain()
    ns = notched_box_nodes(d, H, seed=1)
    tri, info = carve(ns.x, d)
    return d, ns, tri, info


def interior_points(d: NotchedBox, m: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.uniform([0.0, -0.25, -0.25], [1.0, 0.25, 0.25], (m, 3))
    return p[d.contains_interior(p, 1e-3)]


def near_reentrant_edges(d: NotchedBox, m: int, r: float, seed: int = 0) -> np.ndarray:
    """Points inside the domain within r of the two re-entrant edges (x = x1, x2; z = z_tip)."""
    rng = np.random.default_rng(seed)
    x1, x2 = d.x_range
    xe = np.where(rng.random(m) < 0.5, x1, x2)
    ang = rng.uniform(0, 2 * np.pi, m)
    rad = rng.uniform(1e-4, r, m)
    p = np.column_stack([xe + rad * np.cos(ang), rng.uniform(-0.2, 0.2, m), d.z_tip + rad * np.sin(ang)])
    return p[d.contains_interior(p, 1e-5)]


def test_node_set_and_conformity(notched):
    d, ns, tri, info = notched
    report(f"{ns.n} nodes, kept {info.n_kept} of {info.n_delaunay} Delaunay tets, {info.n_cut_faces} cut faces, "
           f"volume error {info.volume_error:.1e}, area error {info.area_error:.1e}")
    assert d.contains(ns.x, 1e-12).all()
    assert abs(d.volume - (1.0 * 0.5 * 0.5 - 0.2 * 0.5 * 0.2)) < 1e-15
    # boundary nodes on every face, the notch faces included (grid planes)
    x1, x2 = d.x_range
    for sel in (np.abs(ns.x[:, 0] - x1) < 1e-12, np.abs(ns.x[:, 0] - x2) < 1e-12,
                (np.abs(ns.x[:, 2] - d.z_tip) < 1e-12) & (ns.x[:, 0] > x1 - 1e-12) & (ns.x[:, 0] < x2 + 1e-12)):
        assert sel.sum() >= 9 and np.all(ns.lateral[sel])
    # volume and surface: exact faces (planar, jitter kept in-plane) -> round-off
    assert info.volume_error < 1e-13 and info.area_error < 1e-13
    # faces between kept and dropped tetrahedra (the notch's sides and bottom) are boundary faces now
    assert info.n_cut_faces > 0
    assert abs(tri.volume - d.volume) < 1e-14


def test_nonconforming_boundary_is_refused():
    # a grid whose planes miss the notch faces: no nodes on them, Delaunay cannot conform
    d = domain(width=0.14)
    x = box_nodes((1.0, 0.5, 0.5), H, origin=(0.0, -0.25, -0.25), seed=1).x
    with pytest.raises(SolverError, match="boundary node spacing finer"):
        carve(x[d.contains(x)], d)


@pytest.mark.parametrize("sides", ["top", "both"])
def test_partition_of_unity_linear_reproduction(sides):
    d = domain(sides=sides)
    tri, _ = carve(notched_box_nodes(d, H, seed=1).x, d)
    p_in = interior_points(d, 6000)
    p = np.vstack([p_in, near_reentrant_edges(d, 1500, 0.3 * H)])
    sf = laplace_shape_functions(tri, p)
    Phi = sf.matrix()
    pu = np.max(np.abs(Phi.sum(axis=1).A1 - 1.0))
    lin = np.max(np.abs(Phi @ tri.x - p))
    corner = sf.kind == KIND_CORNER
    frac_in = corner[:len(p_in)].mean()
    report(f"{sides}: {len(p)} points, max |sum phi - 1| = {pu:.1e}, max linear error {lin:.1e} m, "
           f"min phi {sf.values.min():.1e}; folded cells (barycentric): {frac_in:.2%} of uniform points, "
           f"{corner[len(p_in):].mean():.1%} of those within 0.3 h of a re-entrant edge")
    # sums of ~15 terms of O(1): round-off
    assert pu < 1e-12 and lin < 1e-12
    assert sf.values.min() >= 0.0
    # the folded cells are rare and only at the re-entrant edges
    assert frac_in < 0.01
    x1, x2 = d.x_range
    de = np.minimum(np.hypot(p[:, 0] - x1, np.abs(p[:, 2]) - d.z_tip), np.hypot(p[:, 0] - x2, np.abs(p[:, 2]) - d.z_tip))
    assert np.all(de[corner] < 0.3 * H)
    assert np.all(np.isin(sf.kind, (KIND_INTERIOR, KIND_CORNER)))


def test_kernel_matches_reference_at_the_notch(notched):
    d, _, tri, _ = notched
    p = near_reentrant_edges(d, 400, 0.3 * H, seed=5)
    sf = laplace_shape_functions(tri, p)
    kinds = []
    for i in range(len(p)):
        nodes, phi, kind = laplace_reference(tri, p[i])
        sl = slice(sf.indptr[i], sf.indptr[i + 1])
        order = np.argsort(sf.indices[sl])
        assert kind == sf.kind[i]
        assert np.array_equal(sf.indices[sl][order], nodes)
        # same algorithm, different arithmetic (solve vs closed form): round-off
        assert np.max(np.abs(sf.values[sl][order] - phi)) < 1e-11
        kinds.append(kind)
    report(f"reference agrees at {len(p)} points near the re-entrant edges ({kinds.count(KIND_CORNER)} folded)")
    assert KIND_CORNER in kinds and KIND_INTERIOR in kinds


@pytest.mark.parametrize("width", [0.2, 0.02])
def test_no_leak_across_the_notch(width):
    """A field carried by the nodes right of the notch (above its bottom) is zero left of it."""
    d = domain(width=width)
    ns = notched_box_nodes(d, H, seed=1)
    tri, _ = carve(ns.x, d)
    x1, x2 = d.x_range
    f = ((ns.x[:, 0] > x2 - 1e-9) & (ns.x[:, 2] > d.z_tip + 1e-9)).astype(float)
    rng = np.random.default_rng(3)
    m = 800
    p = np.column_stack([x1 - rng.uniform(1e-3, H, m), rng.uniform(-0.2, 0.2, m),
                         d.z_tip + rng.uniform(1e-3, 1.5 * H, m)])
    a = laplace_shape_functions(tri, p).matrix() @ f
    b = laplace_shape_functions(Triangulation(ns.x), p).matrix() @ f     # unconstrained Delaunay
    report(f"slot width {width} m: constrained max {np.abs(a).max():.1e}, unconstrained max {b.max():.3f} "
           f"({int((b > 1e-3).sum())} of {m} points leak)")
    assert np.abs(a).max() == 0.0          # the right-side nodes are not neighbours at all
    assert b.max() > 1e-2                  # while the plain Delaunay interpolant sees across


def test_scni_volume_and_patch_test(notched):
    d, ns, tri, _ = notched
    ni = scni(tri)
    report(f"SCNI: sum V_L = {ni.volumes.sum():.15g} m^3 (domain {d.volume:.15g})")
    assert abs(ni.volumes.sum() - d.volume) < 1e-14 and np.all(ni.volumes > 0)
    rng = np.random.default_rng(0)
    A, c = rng.normal(size=(3, 3)), rng.normal(size=3)
    exact = tri.x @ A.T + c
    assert np.max(np.abs(smoothed_gradient(ni, exact) - A)) < 1e-11
    bnd = np.repeat(ns.boundary, 3)
    for a in (0.0, 0.5):
        K = stiffness(ni, 1.0, 0.3, a=a)
        u = exact.ravel().copy()
        u[~bnd] = spsolve(K[~bnd][:, ~bnd].tocsc(), -(K[~bnd][:, bnd] @ u[bnd]))
        err = np.max(np.abs(u - exact.ravel()))
        report(f"patch test a = {a}: max error {err:.1e} m")
        assert err < 1e-10                 # round-off times cond(K_ii)


def test_notched_beam_scene():
    """The built-in notched-beam scene builds a carved CNEM beam; static tension against the 1D estimate."""
    from cnem_solver.beam3d import build_beam, notched_box, notched_box_theory
    from common.errors import SceneError
    from common.io.scene import load_scene

    scene = load_scene("notched-beam", ["cnem.h=5mm"])
    beam = build_beam(scene)
    box = notched_box(scene)
    assert abs(beam.ni.volumes.sum() / box.volume - 1) < 1e-12
    u = beam.response(beam.static_displacement())
    u1d = notched_box_theory(scene)["u_mean"]
    report(f"notched-beam at h = 5 mm: {beam.n_nodes} nodes, static u = {u:.4e} m, 1D estimate {u1d:.4e} m "
           f"({u / u1d - 1:+.1%})")
    # the 1D (uniform stress per section) value misses the notch's stress concentration: the 3D
    # answer is larger; measured +9.4 % (h = 2.5 mm), +9.3 % (1.67 mm); P1 FE on the same
    # tetrahedra +6.3 %, +7.3 % (stiff, converging from below)
    assert 1.03 < u / u1d < 1.15
    # coupled, the notch must lie in a DEM region's pure part (the CNEM's parts are plain boxes)
    for override, field in ((["model=coupled", "regions.dem_start=60mm"], "geometry.notch_x"),
                            (["geometry.notch_depth=9mm"], "geometry.notch_depth"),
                            (["geometry.notch_x=1mm"], "geometry.notch_x")):
        with pytest.raises(SceneError, match=field):
            load_scene("notched-beam", override)


@pytest.mark.integration
def test_notched_run_reports_an_estimate_not_a_beam_theory(tmp_path):
    """A notched box has no closed-form theory: the summary carries the labelled 1D estimate instead."""
    from common.cli.launcher import launch
    from common.io.report import make_plots, summarize
    from common.io.scene import load_scene

    scene = load_scene("notched-beam", ["cnem.h=5mm", "time.duration=30us"])
    code, run = launch(scene, tmp_path, progress=False, run_dir=tmp_path / "run")
    assert code == 0
    s = summarize(run)
    assert s["theory_u_mean"] is None and s["theory_f0"] is None  # not the cylinder formula
    assert s["estimate_u_mean"] > 0 and "notched box" in s["estimate_note"]
    assert any(p.name == "free_end.png" for p in make_plots(run))
