"""The 1D particle chain of paper eq. (5): m d''_n = C (d_{n+1} + d_{n-1} - 2 d_n).

Particles of mass m = rho A r at spacing r = 2 * dem.mean_radius, springs
C = E A / r, so that the chain and the bar are equivalent through paper
eq. (11) (E = C r / A, rho = m / (r A)). Every particle carries a full mass
(the chain is discrete: no half masses at its ends).
"""
from __future__ import annotations

from common.io.scene import Scene
from common.numerics.model1d import Model1D, build_model1d


def build_chain(scene: Scene) -> Model1D:
    """The DEM chain over the scene's DEM extent (every part of several DEM regions, no spring between them)."""
    parts = scene.dem_extents
    n_cells = [max(1, round((x1 - x0) / (2.0 * scene.dem.mean_radius))) for x0, x1 in parts]
    return build_model1d(scene, "dem", parts, n_cells, lumped_end_masses=False,
                         force_weighting=scene.coupling.force_weighting)
