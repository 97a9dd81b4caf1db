"""Cond(A) from sparse extreme eigenvalues and the 3D Cond(A) studies on a small bridge.

Small synthetic bridge (SI, as tests/test_coupling3d.py): D = 2 mm, zone [1, 3] mm, CNEM cylinder
nodes h_C = 0.25 mm, 2000 packed spheres (R ~ 0.08 mm), cubic weights clipped at eps; coarse
mediator h_B = 0.3 mm. The paper's trends (Table 5: l_opt = 230 um for h_B = 320 um, 0.72 h_B;
Table 6: Cond(A(l_opt)) grows as eps shrinks) are checked on it.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

from cnem_solver.nodes import cylinder_nodes
from common.cli.study3d import (cond_curves, format_cond_eps, format_cond_l, l_grid, plot_cond_eps,
                                plot_cond_l)
from common.numerics.weights import continuum_weight
from dem_solver.geometry import Cylinder
from dem_solver.packing import pack
from interface_server.coupling import SideData
from interface_server.coupling3d import sparse_condition

R, B0, B1, H_C, H_B, RHO, DT = 1e-3, 1e-3, 3e-3, 0.25e-3, 0.3e-3, 2200.0, 1e-8


@pytest.fixture(scope="module")
def geometry():
    ns = cylinder_nodes(3e-3, 2 * R, H_C, seed=1)
    xc = ns.x[ns.x[:, 0] >= B0 - 1.5 * H_C]
    p = pack(Cylinder(length=2.4e-3, diameter=2 * R, origin=(B0, 0.0, 0.0)), n_particles=2000, seed=3,
             progress=False)
    return xc, RHO * math.pi * R**2 * 3e-3 / ns.n, p.positions, RHO * 4.0 / 3.0 * math.pi * p.radii**3 / 0.63


def sides(geometry, eps):
    xc, mc0, xd, md0 = geometry
    ac = continuum_weight(np.minimum((xc[:, 0] - B0) / (B1 - B0), 1.0), "cubic", eps)
    ad = 1.0 - continuum_weight(np.maximum((xd[:, 0] - B0) / (B1 - B0), 0.0), "cubic", eps)
    return (SideData(np.arange(len(xc)), xc, mc0 * ac, DT), SideData(np.arange(len(xd)), xd, md0 * ad, DT))


def test_sparse_condition_matches_dense_and_flags_singular():
    rng = np.random.default_rng(0)
    B = sp.random(300, 300, density=0.02, random_state=1) + sp.identity(300)
    A = (B @ B.T).tocsc() * 1e-20                       # tiny entries like the real A (s m^6 / kg)
    ev = np.linalg.eigvalsh(A.toarray())
    assert sparse_condition(A) == pytest.approx(ev[-1] / ev[0], rel=1e-7)
    d = rng.uniform(1, 2, 10)                          # below 64 rows: the dense path
    assert sparse_condition(sp.diags(d)) == pytest.approx(d.max() / d.min(), rel=1e-12)
    V = rng.standard_normal((300, 200))                # rank 200 < 300
    assert math.isinf(sparse_condition(sp.csc_matrix(V @ V.T)))


def test_cond_l_coarse_minimum_near_paper(geometry, tmp_path):
    cnem, dem = sides(geometry, 0.05)
    rows = cond_curves(cnem, dem, (B0, B1), R, {"coarse": H_B}, DT, n_l=15)
    r = rows[0]
    c = np.array(r["cond"])
    i = int(np.argmin(c))
    assert 0 < i < c.size - 1                                   # falls, then grows (paper Fig. 27)
    assert c[0] > 3 * r["cond_opt"] and c[-1] > 100 * r["cond_opt"]
    # paper Table 5: l_opt = 0.72 h_B (230 / 320 um); measured 0.67 on this bridge, 0.79 on the paper beam
    assert 0.5 < r["l_opt"] / H_B < 1.0, r["l_opt"] / H_B
    r.update(L_B=B1 - B0, radius=0.08e-3, h_C=H_C, particles=2000, paper_l_opt=230e-6)
    text = format_cond_l(rows)
    assert "| 2 | coarse | 300 |" in text
    assert plot_cond_l(rows, tmp_path / "cond_l.png").stat().st_size > 10_000
    assert l_grid(H_B, 5)[0] == 0 and l_grid(H_B, 5)[-1] == pytest.approx(10 * H_B)


def test_cond_grows_as_eps_shrinks(geometry, tmp_path):
    """Paper Table 6: Cond(A(l_opt)) 2.53e4, 8.93e4, 5.67e5 for eps = 0.05, 0.005, 0.0005 (monotone)."""
    rows = []
    for eps in (0.05, 0.005, 0.0005):
        cnem, dem = sides(geometry, eps)
        r = cond_curves(cnem, dem, (B0, B1), R, {"coarse": H_B}, DT, n_l=9)[0]
        r.update(eps=eps, L_B=B1 - B0, radius=0.08e-3, h_C=H_C, particles=2000, paper_cond=math.nan)
        rows.append(r)
    conds = [r["cond_opt"] for r in rows]
    assert conds[0] < conds[1] < conds[2], conds
    assert conds[2] > 2 * conds[0]
    assert "| 0.0005 | coarse |" in format_cond_eps(rows)
    assert plot_cond_eps(rows, tmp_path / "cond_eps.png").stat().st_size > 10_000
