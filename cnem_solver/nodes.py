"""CNEM node sets: a cylinder along x (rings of nodes per cross-section layer) and a box (a grid).

Cylinder of length L and diameter D = 2 R along x in [x0, x0 + L], spacing h:

- layers at x_k = x0 + k L / n_x, n_x = max(1, ceil(L / h)) (the end faces are layers 0 and n_x):
  the layers are at most h apart, so a subdomain's layers are never coarser than the full body's at
  the same h (``layers="round"``, n_x = round(L / h), is kept for the mediator, whose spacing h_B
  is the coupling's own parameter; docs/bending.md shows why round() was a defect for the CNEM);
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
LAYER_RULES = ("ceil", "round")


def layer_count(length: float, h: float, rule: str = "ceil") -> int:
    """Layer intervals of a length at spacing h: ceil (at most h apart; a relative 1e-9 slack so that
    an exact multiple is not pushed up by round-off) or round (nearest to h)."""
    q = length / h
    return int(math.ceil(q - 1e-9)) if rule == "ceil" else int(round(q))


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
                   jitter: float = 1e-6, surface: str = "volume", layers: str = "ceil") -> NodeSet:
    """Nodes for the cylinder x in [x0, x0 + length], radius diameter / 2 about the x axis (see module doc).

    Parameters
    ----------
    length, diameter, h : m, all > 0; h at most the diameter (one ring at least).
    seed : int, seeds the jitter (same seed, same nodes).
    jitter : float, jitter amplitude relative to h (>= 0).
    surface : {"volume", "inscribed"}, radial scaling of the node set (module doc).
    layers : {"ceil", "round"}, the number of layer intervals from L / h (module doc).
    """
    if not (length > 0 and diameter > 0 and h > 0):
        raise SolverError(f"a cylinder needs length, diameter, h > 0, got {length!r}, {diameter!r}, {h!r}")
    if h > diameter:
        raise SolverError(f"the node spacing h = {h:g} m exceeds the diameter {diameter:g} m")
    if surface not in SURFACES:
        raise SolverError(f"surface must be one of {SURFACES}, got {surface!r}")
    if layers not in LAYER_RULES:
        raise SolverError(f"layers must be one of {LAYER_RULES}, got {layers!r}")
    R = 0.5 * diameter
    n_x = max(1, layer_count(length, h, layers))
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


# ---------------------------------------------------------------------- notched box
NOTCH_SIDES = ("top", "both")


@dataclass(frozen=True)
class NotchedBox:
    """The box [0, L] x [-W/2, W/2] x [-H/2, H/2] (m) less one or two through-slots (notches).

    A slot spans the whole width (y) over x in [x_c - w/2, x_c + w/2] and goes ``depth`` into
    the box from its top face z = H/2 (``sides = "top"``) or from both z = +-H/2
    (``"both"``: a symmetric double-edge notch, no eccentricity in tension). A non-convex
    domain: the Delaunay tetrahedralisation of its nodes also fills the slots, and
    :func:`common.numerics.nn3d.carve` removes them again (the domain protocol: ``contains``,
    ``on_boundary``, ``volume``, ``area``).
    """

    length: float
    width: float
    height: float
    notch_x: float
    notch_width: float
    notch_depth: float
    sides: str = "top"

    def __post_init__(self):
        L, W, H = self.length, self.width, self.height
        if not (L > 0 and W > 0 and H > 0):
            raise SolverError(f"a notched box needs length, width, height > 0, got {L!r}, {W!r}, {H!r}")
        if self.sides not in NOTCH_SIDES:
            raise SolverError(f"notch sides must be one of {NOTCH_SIDES}, got {self.sides!r}")
        if not (self.notch_width > 0 and 0 < self.notch_x - 0.5 * self.notch_width
                and self.notch_x + 0.5 * self.notch_width < L):
            raise SolverError(f"the notch x in [{self.notch_x - 0.5 * self.notch_width:g}, "
                              f"{self.notch_x + 0.5 * self.notch_width:g}] m must lie inside (0, {L:g}) m")
        deep = H / 2 if self.sides == "both" else H
        if not 0 < self.notch_depth < deep:
            raise SolverError(f"the notch depth {self.notch_depth:g} m must lie in (0, {deep:g}) m "
                              f"(a ligament must remain)")

    @property
    def x_range(self) -> tuple[float, float]:
        return self.notch_x - 0.5 * self.notch_width, self.notch_x + 0.5 * self.notch_width

    @property
    def z_tip(self) -> float:
        """z of the top notch's bottom face (the bottom notch's is -z_tip), m."""
        return 0.5 * self.height - self.notch_depth

    @property
    def ligament(self) -> float:
        """Height of the section under the notch(es), m."""
        return self.height - self.notch_depth * (2 if self.sides == "both" else 1)

    @property
    def volume(self) -> float:
        n = 2 if self.sides == "both" else 1
        return self.length * self.width * self.height - n * self.notch_width * self.width * self.notch_depth

    @property
    def area(self) -> float:
        L, W, H = self.length, self.width, self.height
        n = 2 if self.sides == "both" else 1
        # the slot removes w W of the top (bottom) face and adds 2 d W (side faces) and 2 d w (on y = +-W/2)
        return 2 * (L * W + L * H + W * H) + n * (2 * self.notch_depth * W - 2 * self.notch_width * self.notch_depth)

    def _in_notch(self, p: np.ndarray, tol: float) -> np.ndarray:
        """Strictly inside a slot (farther than ``tol`` from its faces)."""
        x1, x2 = self.x_range
        zt = self.z_tip
        inx = (p[:, 0] > x1 + tol) & (p[:, 0] < x2 - tol)
        out = inx & (p[:, 2] > zt + tol)
        if self.sides == "both":
            out |= inx & (p[:, 2] < -zt - tol)
        return out

    def contains(self, p: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """(m,) bool: in the closed domain, with ``tol`` (m) of slack."""
        p = np.atleast_2d(p)
        inbox = ((p[:, 0] >= -tol) & (p[:, 0] <= self.length + tol) & (np.abs(p[:, 1]) <= 0.5 * self.width + tol)
                 & (np.abs(p[:, 2]) <= 0.5 * self.height + tol))
        return inbox & ~self._in_notch(p, tol)

    def on_boundary(self, p: np.ndarray, tol: float) -> np.ndarray:
        """(m,) bool: within ``tol`` (m) of the domain's surface (and inside it)."""
        p = np.atleast_2d(p)
        return self.contains(p, tol) & ~self.contains_interior(p, tol)

    def contains_interior(self, p: np.ndarray, tol: float) -> np.ndarray:
        """(m,) bool: inside and farther than ``tol`` (m) from the surface."""
        p = np.atleast_2d(p)
        x1, x2 = self.x_range
        zt = self.z_tip
        inbox = ((p[:, 0] > tol) & (p[:, 0] < self.length - tol) & (np.abs(p[:, 1]) < 0.5 * self.width - tol)
                 & (np.abs(p[:, 2]) < 0.5 * self.height - tol))
        inx = (p[:, 0] > x1 - tol) & (p[:, 0] < x2 + tol)
        near = inx & (p[:, 2] > zt - tol)
        if self.sides == "both":
            near |= inx & (p[:, 2] < -zt + tol)
        return inbox & ~near

    def pinned(self, p: np.ndarray, tol: float) -> np.ndarray:
        """(m, 3) bool: coordinate i of point p lies on a domain face normal to axis i (keep it there)."""
        x1, x2 = self.x_range
        zt = self.z_tip
        L, W, H = self.length, self.width, self.height
        pin = np.zeros(p.shape, bool)
        up = p[:, 2] >= zt - tol
        if self.sides == "both":
            up |= p[:, 2] <= -zt + tol
        inx = (p[:, 0] >= x1 - tol) & (p[:, 0] <= x2 + tol)
        pin[:, 0] = (np.abs(p[:, 0]) <= tol) | (np.abs(p[:, 0] - L) <= tol) | (
            ((np.abs(p[:, 0] - x1) <= tol) | (np.abs(p[:, 0] - x2) <= tol)) & up)
        pin[:, 1] = np.abs(np.abs(p[:, 1]) - 0.5 * W) <= tol
        tipz = np.abs(p[:, 2] - zt) <= tol
        if self.sides == "both":
            tipz |= np.abs(p[:, 2] + zt) <= tol
        pin[:, 2] = (np.abs(np.abs(p[:, 2]) - 0.5 * H) <= tol) | (tipz & inx)
        return pin


def _axis(breaks, h: float) -> np.ndarray:
    """Grid coordinates through every break point, each interval cut into round(len / h) cells."""
    out = [breaks[0]]
    for a, b in zip(breaks[:-1], breaks[1:]):
        n = max(1, int(round((b - a) / h)))
        out.extend((a + (b - a) * np.arange(1, n + 1) / n).tolist())
    return np.array(out)


def notched_box_nodes(domain: NotchedBox, h: float, *, seed: int = 0, jitter: float = 1e-6,
                      boundary_h: float | None = None) -> NodeSet:
    """Grid nodes of a :class:`NotchedBox` at spacing about ``h`` (m), the notch faces grid planes.

    The grid planes pass through the notch faces (x = x_c -+ w/2, z = +-z_tip), so every
    face of the domain carries nodes at spacing ~h (``boundary_h``, default h, refines the
    grid in the notch's x range and above/below the tip: a finer boundary spacing is what
    makes the Delaunay tetrahedralisation conform at the notch). Nodes strictly inside a
    slot are removed. Jitter (seeded) moves each node by at most ``jitter * h`` per
    coordinate, except along the normals of the domain faces it lies on (all faces stay
    exactly planar; :meth:`NotchedBox.pinned`). ``lateral`` flags every boundary node
    that is not on an end face (including the notch faces).
    """
    if not h > 0:
        raise SolverError(f"node spacing h must be > 0, got {h!r}")
    d = domain
    hb = h if boundary_h is None else float(boundary_h)
    if not 0 < hb <= h:
        raise SolverError(f"boundary_h must be in (0, h = {h:g}] m, got {boundary_h!r}")
    x1, x2 = d.x_range
    zt = d.z_tip
    xa = np.concatenate([_axis([0.0, x1], h)[:-1], _axis([x1, x2], hb)[:-1], _axis([x2, d.length], h)])
    ya = _axis([-0.5 * d.width, 0.5 * d.width], h)
    if d.sides == "both":
        za = np.concatenate([_axis([-0.5 * d.height, -zt], hb)[:-1], _axis([-zt, zt], h)[:-1],
                             _axis([zt, 0.5 * d.height], hb)])
    else:
        za = np.concatenate([_axis([-0.5 * d.height, zt], h)[:-1], _axis([zt, 0.5 * d.height], hb)])
    g = np.array(np.meshgrid(xa, ya, za, indexing="ij")).reshape(3, -1).T.copy()
    tol = 1e-9 * h
    g = g[d.contains(g, tol) & ~d._in_notch(g, tol)]
    pin = d.pinned(g, tol)
    on_any = pin.any(axis=1)
    left = np.abs(g[:, 0]) <= tol
    right = np.abs(g[:, 0] - d.length) <= tol
    if jitter > 0:
        rng = np.random.default_rng(seed)
        dx = rng.uniform(-1.0, 1.0, size=g.shape) * (jitter * hb)
        dx[pin] = 0.0
        g = g + dx
    log.debug("notched box nodes: %d (grid %d x %d x %d less the slot)", len(g), len(xa), len(ya), len(za))
    return NodeSet(x=g, lateral=on_any & ~left & ~right, left=left, right=right, h=float(h),
                   spacing_x=float(d.length / max(1, round(d.length / h))))


class HullUnion:
    """The union of disjoint convex parts, each the convex hull of its own node set (the CNEM parts of
    CNEM | DEM | CNEM): the domain protocol of :func:`common.numerics.nn3d.carve`, so that the Delaunay
    tetrahedralisation of all the nodes, which also fills the gap between the parts, is carved back to
    the parts and no natural neighbour reaches across the gap (the visibility criterion)."""

    def __init__(self, clouds):
        hulls = [ConvexHull(np.asarray(c, dtype=float)) for c in clouds]
        self._eq = [h.equations for h in hulls]  # rows (n, offset): n . p + offset <= 0 inside
        self.volume = float(sum(h.volume for h in hulls))
        self.area = float(sum(h.area for h in hulls))

    def _dist(self, p: np.ndarray) -> np.ndarray:
        """(parts, m) the largest facet distance of each point from each part (<= 0 inside), m."""
        p = np.asarray(p, dtype=float)
        return np.stack([(p @ eq[:, :3].T + eq[:, 3]).max(axis=1) for eq in self._eq])

    def contains(self, p: np.ndarray, tol: float = 0.0) -> np.ndarray:
        return (self._dist(p) <= tol).any(axis=0)

    def on_boundary(self, p: np.ndarray, tol: float) -> np.ndarray:
        return (np.abs(self._dist(p)) <= tol).any(axis=0)


def join_node_sets(sets) -> NodeSet:
    """Several cylinders' node sets along x as one: ``left`` the first one's start face, ``right`` the last
    one's end face (the faces at the gaps are neither), the layer spacing the finest of them."""
    x = np.concatenate([s.x for s in sets])
    inner = [np.zeros(s.n, bool) for s in sets]
    left = np.concatenate([sets[0].left] + inner[1:])
    right = np.concatenate(inner[:-1] + [sets[-1].right])
    lateral = np.concatenate([s.lateral for s in sets])
    return NodeSet(x=x, lateral=lateral, left=left, right=right, h=sets[0].h,
                   spacing_x=min(s.spacing_x for s in sets), radial_scale=sets[0].radial_scale)
