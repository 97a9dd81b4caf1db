"""CNEM node sets: a cylinder along x (rings of nodes per cross-section layer) and a box (a grid).

Cylinder of length L and diameter D = 2 R along x in [x0, x0 + L], spacing h:

- layers at x_k = x0 + k L / n_x, n_x = max(1, round(L / h)) (the end faces are layers 0 and n_x);
- in every layer a node on the axis and n_r = max(1, round(R / h)) concentric rings of radii
  r_j = j R / n_r, ring j holding m_j = max(3, round(2 pi r_j / h)) equally spaced nodes;
  odd layers are turned by half a ring spacing (pi / m_j);
- the outer ring (j = n_r) is the lateral surface, layers 0 and n_x the end faces.

Hull. Surface nodes of every other layer share their angle, so they lie on 2 m rulings
(m = m_{n_r}) and the hull is a prism on the regular 2m-gon inscribed in the circle
(its 2m lateral faces exactly planar, the rulings its edges), except in the first and
last layer interval, where it narrows to the end faces' m-gon. Its volume V_hull lies
between L A_m and L A_2m, A_k = (k/2) R^2 sin(2 pi / k) (the inscribed k-gon), short of
pi R^2 L by at most 1 - A_m / (pi R^2) ~ (2 pi / m)^2 / 6 (2.5 % for m = 16) and in practice
by ~ (pi / m)^2 / 6 (0.6 %). With ``surface="volume"`` (the default) every node's (y, z) is
scaled by s = sqrt(pi R^2 L / V_hull) (1.003-1.005 for m = 13-16) so that the hull's volume,
and so the mass and the mean cross-section area, equal the cylinder's; the surface nodes
then lie at radius s R. ``surface="inscribed"`` keeps them on the cylinder.

Jitter (seeded, ``jitter * h`` per coordinate, :func:`common.numerics.nn3d.jitter_nodes`)
against the cospherical degeneracy of rings and layers: interior nodes move in 3D,
end-face nodes only within their plane (each end face stays one exactly planar boundary
patch with 2D Sibson coordinates), surface nodes only along x (they stay on their ruling,
so the lateral faces stay planar; jittering them off the rulings folds the hull into
flat slivers that the triangulation refuses).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from common.errors import SolverError
from common.numerics.nn3d import jitter_nodes

log = logging.getLogger(__name__)

SURFACES = ("volume", "inscribed")


@dataclass(frozen=True)
class NodeSet:
    """A node cloud and its boundary flags.

    Attributes
    ----------
    x : (n, 3) float, node positions, m.
    lateral : (n,) bool, on the lateral surface (cylinder) / on a face normal to y or z (box).
    left, right : (n,) bool, on the end face x = x_min / x = x_max (exactly planar).
    h : float, the nominal spacing asked for, m.
    spacing_x : float, the spacing of the layers (cylinder) / grid planes (box) along x, m.
    radial_scale : float, the factor s applied to (y, z) (1 for ``inscribed`` and boxes).
    """

    x: np.ndarray
    lateral: np.ndarray
    left: np.ndarray
    right: np.ndarray
    h: float
    spacing_x: float
    radial_scale: float = 1.0

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def boundary(self) -> np.ndarray:
        """(n,) bool, on the boundary of the domain."""
        return self.lateral | self.left | self.right


def _ring_counts(R: float, h: float) -> tuple[int, np.ndarray, np.ndarray]:
    n_r = max(1, int(round(R / h)))
    radii = R * np.arange(1, n_r + 1) / n_r
    counts = np.maximum(3, np.rint(2.0 * math.pi * radii / h)).astype(int)
    return n_r, radii, counts


def cylinder_nodes(length: float, diameter: float, h: float, *, x0: float = 0.0, seed: int = 0,
                   jitter: float = 1e-6, surface: str = "volume") -> NodeSet:
    """Nodes for the cylinder x in [x0, x0 + length], radius diameter / 2 about the x axis (see module doc).

    Parameters
    ----------
    length, diameter, h : m, all > 0; h at most the diameter (one ring at least).
    seed : int, seeds the jitter (same seed, same nodes).
    jitter : float, jitter amplitude relative to h (>= 0).
    surface : {"volume", "inscribed"}, radial scaling of the node set (module doc).
    """
    if not (length > 0 and diameter > 0 and h > 0):
        raise SolverError(f"a cylinder needs length, diameter, h > 0, got {length!r}, {diameter!r}, {h!r}")
    if h > diameter:
        raise SolverError(f"the node spacing h = {h:g} m exceeds the diameter {diameter:g} m")
    if surface not in SURFACES:
        raise SolverError(f"surface must be one of {SURFACES}, got {surface!r}")
    R = 0.5 * diameter
    n_x = max(1, int(round(length / h)))
    xs = x0 + length * np.arange(n_x + 1) / n_x
    n_r, radii, counts = _ring_counts(R, h)
    per_layer = 1 + int(counts.sum())
    pts, lat, lay = [], [], []
    for k, xk in enumerate(xs):
        pts.append([xk, 0.0, 0.0])
        lat.append(False)
        lay.append(k)
        for j, (r, m) in enumerate(zip(radii, counts)):
            th = 2.0 * math.pi * np.arange(m) / m + (math.pi / m) * (k % 2)
            pts.extend(np.column_stack([np.full(m, xk), r * np.cos(th), r * np.sin(th)]).tolist())
            lat.extend([j == n_r - 1] * m)
            lay.extend([k] * m)
    x = np.array(pts, dtype=float)
    lat = np.array(lat, dtype=bool)
    lay = np.array(lay)
    scale = 1.0
    if surface == "volume":
        v_hull = ConvexHull(x).volume
        scale = math.sqrt(math.pi * R**2 * length / v_hull)
        x[:, 1:] *= scale
    left, right = lay == 0, lay == n_x
    if jitter > 0:
        d = jitter_nodes(x, h, np.random.default_rng(seed), scale=jitter, keep_box_faces=False) - x
        d[left | right, 0] = 0.0                     # end faces stay exactly planar
        d[lat, 1:] = 0.0                             # surface nodes stay on their ruling (prism edge)
        x = x + d
    log.debug("cylinder nodes: %d (%d layers of %d: axis + rings %s), radial scale %.5f",
              len(x), n_x + 1, per_layer, counts.tolist(), scale)
    return NodeSet(x=x, lateral=lat, left=left, right=right, h=float(h), spacing_x=float(length / n_x),
                   radial_scale=scale)


def box_nodes(lengths, h: float, *, origin=(0.0, 0.0, 0.0), seed: int = 0, jitter: float = 1e-6) -> NodeSet:
    """A grid of nodes on the box origin + [0, lengths] (m), spacing about h per direction, jittered
    (seeded) with the box faces kept exactly planar."""
    lengths = np.asarray(lengths, dtype=float)
    if lengths.shape != (3,) or not np.all(lengths > 0) or not h > 0:
        raise SolverError(f"a box needs three lengths > 0 and h > 0, got {lengths!r}, {h!r}")
    o = np.asarray(origin, dtype=float)
    cells = [max(1, int(round(lengths[i] / h))) for i in range(3)]
    axes = [o[i] + lengths[i] * np.arange(cells[i] + 1) / cells[i] for i in range(3)]
    g = np.array(np.meshgrid(*axes, indexing="ij")).reshape(3, -1).T.copy()
    lo, hi = g.min(axis=0), g.max(axis=0)
    on = (g == lo) | (g == hi)
    if jitter > 0:
        g = jitter_nodes(g, h, np.random.default_rng(seed), scale=jitter, keep_box_faces=True)
    left, right = on[:, 0] & (g[:, 0] == lo[0]), on[:, 0] & (g[:, 0] == hi[0])
    lateral = on[:, 1] | on[:, 2]
    return NodeSet(x=g, lateral=lateral, left=left, right=right, h=float(h), spacing_x=float(lengths[0] / cells[0]))
