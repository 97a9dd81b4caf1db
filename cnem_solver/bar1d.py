"""The 1D continuum bar of paper eq. (13), discretised by 1D natural-neighbour interpolation.

In 1D the natural-neighbour shape functions are the piecewise-linear hats,
and integrating the stiffness over the sub-cells of each node (the
stabilised nodal integration that the 3D solver uses) gives the element
springs E A / h; the mass is lumped (rho A h, half at the ends). Nodes are
spaced h = cnem.h (adjusted to fit the extent exactly).
"""
from __future__ import annotations

from common.io.scene import Scene
from common.numerics.model1d import Model1D, build_model1d


def build_bar(scene: Scene) -> Model1D:
    """The CNEM bar over the scene's CNEM extent (both parts of CNEM | DEM | CNEM, no spring between them)."""
    parts = scene.cnem_extents
    n_cells = [max(1, round((x1 - x0) / scene.cnem.h)) for x0, x1 in parts]
    return build_model1d(scene, "cnem", parts, n_cells, lumped_end_masses=True,
                         force_weighting=scene.coupling.force_weighting)
