"""3D mediator space, coupling operators and the per-step Lagrange solve (paper eqs. 69-77).

The bridging zone is a slab of the beam along x,

    Omega_B = {x0 <= x <= x1} x S,     S a cross-section (a disk for the beam, or a rectangle),

and the multiplier is a 3-vector field lambda(x) = sum_k psi_k(x) lambda_k on its own node
set of spacing h_B (layers of rings like a CNEM cylinder, or a grid for a box; jittered by
~1e-6 h_B, seeded; the paper's configuration 22d: no coincidence with particles or nodes),
with Laplace natural-neighbour functions psi_k (:mod:`common.numerics.nn3d`). The two
sides are interpolated the same way: the CNEM side on its bridge nodes, the DEM side on the
bridge particles' centres (paper eq. 70). With the H1 junction of paper eq. (45)
(eta1 = eta2 = 1, junction length l; l = 0 is L2 coupling), per velocity component,

    C_C[k, I] = int_B psi_k phi_I + l^2 grad psi_k . grad phi_I          ("gradient", default)
    c_D[k, i] = the same with the particle-centre interpolant

so the 3-vector operators are block diagonal, kron(C, I_3), dofs node-major
(v.ravel() of an (n, 3) array: index 3 J + alpha). Paper eq. (69) writes the H1 term with
strains, l^2 eps(lambda) : eps(Pi v); ``h1="strain"`` assembles that form,
C[3k+a, 3J+b] = int psi_k phi_J delta_ab + l^2/2 (delta_ab grad psi_k . grad phi_J
+ d_b psi_k d_a phi_J), which couples the components.

Quadrature: the *same* points and weights for both sides (docs/physics.md section 3), so that
identical linear fields leave no residual (both interpolants reproduce linear fields and
their gradients exactly, so any shared rule gives C_C v_C = c_D v_D to round-off):

* ``"gauss"`` (default): a 4-point degree-2 Gauss rule on every tetrahedron of the mediator
  (optionally on its ``refine``-times midpoint-subdivided sub-tetrahedra, 8^refine per
  tetrahedron), values and analytic Laplace gradients at the points;
* ``"scni"``: the mediator's median-dual nodal cells (:mod:`common.numerics.scni`): L2 term
  V_k phi_J(x_k), H1 term sum_L V_L b_L(psi_k) . b_L(phi_J) with every gradient smoothed
  over the mediator cell L. Exact for linear fields too, but a one-point rule for the
  products of non-matching piecewise-smooth functions.

Hull coverage. The interpolants exist only inside their node hulls. The CNEM sends every
node whose support meets Omega_B, so its hull covers it; the particle centres do not reach
the boundary (they stop ~R_particle inside the lateral surface and the DEM subdomain's end
face at x0). The coupler therefore shrinks Omega_B to the largest slab
[x0 + d0, x1 - d1] x (S inset by dr) that lies inside *every* side's convex hull (a
3-variable linear programme on the hulls' facet planes, minimising the lost volume; exact
containment, see :func:`covered_slab`) and builds the mediator and its quadrature there.
Every quadrature point then lies inside all three hulls, the rule stays shared and exact for
linear fields, and no extrapolation is made. Particles and nodes outside the shrunk slab stay
coupled through their natural-neighbour support inside it. The shrink is logged and kept in
:attr:`Coupler3D.slab`.

Per step, with the predicted velocities v* (n, 3):

    A lambda = C_C v*_C - c_D v*_D,   A = dt/2 (C_C M^-1 C_C^T + c_D m^-1 c_D^T)   (eq. 76)
    g_C = -M^-1 C_C^T lambda,   g_D = +m^-1 c_D^T lambda,

and v = v* + dt/2 g satisfies C_C v_C = c_D v_D. A is symmetric positive definite and
constant (small strain): factorised once (SuperLU; in the block-diagonal form only the
scalar n_B x n_B matrix). Cond(A) = ||A|| ||A^-1|| (paper eq. 77): :func:`cond_vs_l` gives the
curve over l and its minimum l_opt (paper Fig. 27, Table 5).

The mediator's node sets are :mod:`cnem_solver.nodes`' (pure geometry). What the shrink, the
shared rule and l do on a small beam is measured in docs/studies.md section 7.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.optimize import linprog, minimize_scalar
from scipy.spatial import ConvexHull, QhullError

from cnem_solver.nodes import box_nodes, cylinder_nodes
from common.errors import ProtocolError, SolverError
from common.numerics.nn3d import KIND_INTERIOR, Triangulation, laplace_shape_functions
from common.numerics.scni import integration_points
from common.numerics.spmv import Csr3
from interface_server.coupling import Coupler, SideData

log = logging.getLogger(__name__)

QUADRATURES = ("gauss", "scni")
H1_FORMS = ("gradient", "strain")

# Gauss points of the 4-point degree-2 rule on a tetrahedron (barycentric), weights 1/4 each
_GA = (5.0 + 3.0 * math.sqrt(5.0)) / 20.0
_GB = (5.0 - math.sqrt(5.0)) / 20.0


# ---------------------------------------------------------------------- geometry
class CrossSection(Protocol):
    """A convex cross-section of the slab in the (y, z) plane (lengths in m)."""

    def contains(self, yz: np.ndarray) -> np.ndarray: ...                 # (m, 2) -> (m,) bool
    def support(self, n: np.ndarray) -> np.ndarray: ...                   # max_{y in S} n . y, n (m, 2)
    def inset_rate(self, n: np.ndarray) -> np.ndarray: ...                # -d support / d inset
    def inset(self, d: float) -> "CrossSection": ...                      # S shrunk by d
    def node_set(self, x0: float, x1: float, h: float, seed: int, jitter: float) -> np.ndarray: ...

    @property
    def area(self) -> float: ...

    @property
    def perimeter(self) -> float: ...

    @property
    def inradius(self) -> float: ...


@dataclass(frozen=True)
class Circle:
    """Disk of ``radius`` (m) centred at ``centre`` = (y, z) (m): the beam's cross-section."""

    radius: float
    centre: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise SolverError(f"a circular section needs radius > 0, got {self.radius!r}")

    def contains(self, yz):
        yz = np.atleast_2d(yz)
        return np.hypot(yz[:, 0] - self.centre[0], yz[:, 1] - self.centre[1]) <= self.radius

    def support(self, n):
        return n @ np.asarray(self.centre) + self.radius * np.linalg.norm(n, axis=1)

    def inset_rate(self, n):
        return np.linalg.norm(n, axis=1)

    def inset(self, d):
        return Circle(self.radius - d, self.centre)

    def node_set(self, x0, x1, h, seed, jitter):
        """Layers of concentric rings (:func:`cnem_solver.nodes.cylinder_nodes`, the outer ring on
        the circle: the mediator's hull is inscribed in the slab; layers nearest h_B apart, the
        coupling's own spacing)."""
        ns = cylinder_nodes(x1 - x0, 2.0 * self.radius, h, x0=x0, seed=seed, jitter=jitter, surface="inscribed",
                            layers="round")
        return ns.x + np.array([0.0, self.centre[0], self.centre[1]])

    @property
    def area(self):
        return math.pi * self.radius**2

    @property
    def perimeter(self):
        return 2.0 * math.pi * self.radius

    @property
    def inradius(self):
        return self.radius


@dataclass(frozen=True)
class Rectangle:
    """Rectangle lo <= (y, z) <= hi (m)."""

    lo: tuple[float, float]
    hi: tuple[float, float]

    def __post_init__(self):
        if not (self.hi[0] > self.lo[0] and self.hi[1] > self.lo[1]):
            raise SolverError(f"a rectangular section needs hi > lo, got lo={self.lo!r}, hi={self.hi!r}")

    def contains(self, yz):
        yz = np.atleast_2d(yz)
        return np.all((yz >= np.asarray(self.lo)) & (yz <= np.asarray(self.hi)), axis=1)

    def support(self, n):
        return np.maximum(n * np.asarray(self.lo), n * np.asarray(self.hi)).sum(axis=1)

    def inset_rate(self, n):
        return np.abs(n).sum(axis=1)

    def inset(self, d):
        return Rectangle((self.lo[0] + d, self.lo[1] + d), (self.hi[0] - d, self.hi[1] - d))

    def node_set(self, x0, x1, h, seed, jitter):
        """A jittered grid (:func:`cnem_solver.nodes.box_nodes`, faces kept planar)."""
        lengths = (x1 - x0, self.hi[0] - self.lo[0], self.hi[1] - self.lo[1])
        return box_nodes(lengths, h, origin=(x0, self.lo[0], self.lo[1]), seed=seed, jitter=jitter).x

    @property
    def area(self):
        return (self.hi[0] - self.lo[0]) * (self.hi[1] - self.lo[1])

    @property
    def perimeter(self):
        return 2.0 * ((self.hi[0] - self.lo[0]) + (self.hi[1] - self.lo[1]))

    @property
    def inradius(self):
        return 0.5 * min(self.hi[0] - self.lo[0], self.hi[1] - self.lo[1])


@dataclass(frozen=True)
class Slab:
    """The bridging zone {x0 <= x <= x1} x section (m)."""

    x0: float
    x1: float
    section: Circle | Rectangle

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(m, 3) m -> (m,) bool (closed set)."""
        p = np.atleast_2d(points)
        return (p[:, 0] >= self.x0) & (p[:, 0] <= self.x1) & self.section.contains(p[:, 1:])

    @property
    def length(self) -> float:
        return self.x1 - self.x0

    @property
    def volume(self) -> float:
        return self.length * self.section.area


def covered_slab(slab: Slab, clouds: dict[str, np.ndarray], margin: float = 0.0) -> Slab:
    """The largest sub-slab [x0 + d0, x1 - d1] x (section inset by dr) inside every cloud's convex hull.

    The slab lies in the half-space n . x + c <= 0 of a hull facet iff
    max(n_x x0', n_x x1') + support_S'(n_yz) + c <= 0, which is linear in (d0, d1, dr)
    (support_S'(n) = support_S(n) - dr * inset_rate(n)). The programme minimises the lost
    volume to first order, A_S (d0 + d1) + P_S L dr (A_S, P_S the section's area and
    perimeter), subject to every facet of every hull with ``margin`` (m) to spare, 0 <= d0, d1,
    d0 + d1 <= 0.9 L, 0 <= dr <= 0.9 * inradius, in units of the slab size (HiGHS, feasibility
    tolerance 1e-10), and the result is checked against every facet. Exact (no sampling);
    d = margin when the clouds just cover the slab, 0 when they cover it with room to spare.

    Raises :class:`~common.errors.ProtocolError` naming the cloud that cannot cover any
    such sub-slab (e.g. particles that fill only part of the zone).
    """
    S, L = slab.section, slab.length
    scale = max(L, S.inradius)               # the programme is solved in units of the slab size
    rows, rhs = [], []
    for name, pts in clouds.items():
        pts = np.asarray(pts, dtype=float)
        try:
            eq = ConvexHull(pts).equations                              # n . x + c <= 0 inside
        except QhullError as e:
            raise ProtocolError(f"{name}: the bridge positions span no volume ({str(e).splitlines()[0]})") from None
        n, c = eq[:, :3], eq[:, 3]
        nx, nyz = n[:, 0], n[:, 1:]
        right = nx >= 0
        a = np.zeros((len(eq), 3))
        a[right, 1] = -nx[right]                 # x1' = x1 - d1
        a[~right, 0] = nx[~right]                # x0' = x0 + d0
        a[:, 2] = -S.inset_rate(nyz)
        b = -(S.support(nyz) + c + margin + np.where(right, nx * slab.x1, nx * slab.x0))
        rows.append(a)
        rhs.append(b)
        if _solve_cover(a, b, L, S, scale) is None:
            raise ProtocolError(f"{name}: the bridge positions (x in [{pts[:, 0].min():g}, {pts[:, 0].max():g}] m) "
                                f"cannot cover any sub-slab of the bridging zone x in [{slab.x0:g}, {slab.x1:g}] m "
                                f"with at least 10 % of its length and radius; send every dof whose support meets it")
    a, b = np.vstack(rows), np.concatenate(rhs)
    d = _solve_cover(a, b, L, S, scale)
    if d is None:
        raise ProtocolError(f"the bridge positions of {sorted(clouds)} cannot cover a common sub-slab of the "
                            f"bridging zone x in [{slab.x0:g}, {slab.x1:g}] m")
    violation = float(np.max(a @ d - b))
    if violation > 0.5 * margin + 1e-12 * scale:
        raise SolverError(f"the covering slab misses a hull facet by {violation:.3g} m (linear programme tolerance)")
    d0, d1, dr = (float(v) for v in d)
    return Slab(slab.x0 + d0, slab.x1 - d1, S.inset(dr) if dr > 0 else S)


def _solve_cover(a: np.ndarray, b: np.ndarray, L: float, S, scale: float) -> np.ndarray | None:
    """min A_S (d0 + d1) + P_S L dr subject to a d <= b, bounds of :func:`covered_slab`; None if infeasible."""
    cost = np.array([S.area, S.area, S.perimeter * L]) / (S.area + S.perimeter * L)
    res = linprog(cost, A_ub=np.vstack([a, [[1.0, 1.0, 0.0]]]), b_ub=np.append(b, 0.9 * L) / scale,
                  bounds=[(0, None), (0, None), (0, 0.9 * S.inradius / scale)], method="highs",
                  options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10})
    if res.status != 0:
        return None
    return np.maximum(res.x, 0.0) * scale


def mediator_nodes_3d(slab: Slab, h_B: float, *, seed: int = 0, jitter: float = 1e-6) -> np.ndarray:
    """Mediator node positions (n_B, 3), m: the section's structured node set of spacing ~h_B on
    [x0, x1] (layers of rings for a circle, a grid for a rectangle), jittered by ``jitter * h_B``
    (seeded) against the cospherical degeneracy, boundary faces kept planar."""
    if not (np.isfinite(h_B) and h_B > 0):
        raise SolverError(f"the mediator spacing h_B must be > 0, got {h_B!r}")
    return slab.section.node_set(slab.x0, slab.x1, h_B, seed, jitter)


# ---------------------------------------------------------------------- quadrature
def tet_rule(refine: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Composite 4-point degree-2 Gauss rule on the reference tetrahedron.

    The tetrahedron is midpoint-subdivided ``refine`` times (8 sub-tetrahedra per level: four
    corners and the central octahedron cut along one diagonal), and each piece gets the
    4-point rule. Returns barycentric points (nq, 4) and weights (nq,) as fractions of the
    volume (sum 1); exact for quadratic polynomials on every piece.
    """
    if refine < 0:
        raise SolverError(f"refine must be >= 0, got {refine!r}")
    pts = np.full((4, 4), _GB) + (_GA - _GB) * np.eye(4)     # rows: points, cols: barycentric
    tets = [np.eye(4)]                                          # rows: vertices (barycentric)
    for _ in range(refine):
        new = []
        for T in tets:
            m = {(i, j): 0.5 * (T[i] + T[j]) for i in range(4) for j in range(i + 1, 4)}
            new += [np.array([T[0], m[0, 1], m[0, 2], m[0, 3]]), np.array([m[0, 1], T[1], m[1, 2], m[1, 3]]),
                    np.array([m[0, 2], m[1, 2], T[2], m[2, 3]]), np.array([m[0, 3], m[1, 3], m[2, 3], T[3]])]
            ring = (m[0, 1], m[1, 2], m[2, 3], m[0, 3])          # around the diagonal m02-m13
            new += [np.array([m[0, 2], m[1, 3], ring[i], ring[(i + 1) % 4]]) for i in range(4)]
        tets = new
    bary = np.concatenate([pts @ T for T in tets])
    w = np.concatenate([np.full(4, abs(np.linalg.det(T)) / 4.0) for T in tets])
    return bary, w


@dataclass
class _Rule:
    """A quadrature shared by the three interpolants.

    Values are integrated on ``value_points`` with weights ``wv`` (nv,), gradients on the
    ``nv_g`` gradient rows with weights ``wg``: for ``gauss`` the same points (analytic
    gradients); for ``scni`` the mediator nodes (values) and the mediator cells (gradients
    smoothed by the facet operators ``Sg`` (3 x (n_B, n_facet_points)) applied to the values at
    ``facet_points``).
    """

    kind: str
    value_points: np.ndarray
    wv: np.ndarray
    wg: np.ndarray
    facet_points: np.ndarray | None = None
    Sg: tuple | None = None

    def evaluate(self, tri: Triangulation, name: str, start_tets=None) -> tuple[sp.csr_matrix, tuple]:
        """Values (nv, n) and gradients (3 x (ng, n)) of ``tri``'s Laplace functions on the rule."""
        try:
            if self.kind == "gauss":
                sf = laplace_shape_functions(tri, self.value_points, gradient=True, start_tets=start_tets)
                bad = sf.kind != KIND_INTERIOR
                if bad.any():
                    i = int(np.nonzero(bad)[0][0])
                    raise SolverError(f"{int(bad.sum())} quadrature points fall on a node or on the hull of the "
                                      f"{name} interpolant (no analytic gradient there), e.g. "
                                      f"{self.value_points[i].tolist()} m")
                return sf.matrix(), sf.gradient_matrices()
            V = laplace_shape_functions(tri, self.value_points).matrix()
            F = laplace_shape_functions(tri, self.facet_points, start_tets=start_tets).matrix()
            return V, tuple((S @ F).tocsr() for S in self.Sg)
        except SolverError as e:
            raise SolverError(f"{name} interpolant on the coupling quadrature: {e}") from None


def _gauss_rule(tri_B: Triangulation, refine: int) -> tuple[_Rule, np.ndarray]:
    bary, w = tet_rule(refine)
    nt, nq = len(tri_B.tets), len(w)
    P = tri_B.x[tri_B.tets]                                              # (nt, 4, 3)
    q = np.einsum("qk,tkj->tqj", bary, P).reshape(-1, 3)
    wq = (tri_B.volumes[:, None] * w[None, :]).ravel()
    return _Rule("gauss", q, wq, wq), np.repeat(np.arange(nt), nq)


def _scni_rule(tri_B: Triangulation) -> tuple[_Rule, np.ndarray]:
    bary, tet, area, s_plus, s_minus = integration_points(tri_B)
    pts = np.einsum("pk,pkj->pj", bary, tri_B.x[tri_B.tets[tet]])
    node = tri_B.tets.ravel()
    n = tri_B.n_nodes
    V = np.bincount(node, weights=np.repeat(tri_B.volumes / 4.0, 4), minlength=n)
    inner = s_minus >= 0
    rows = np.concatenate([node[s_plus], node[s_minus[inner]]])
    cols = np.concatenate([np.arange(len(tet)), np.nonzero(inner)[0]])
    Sg = tuple(sp.csr_matrix((np.concatenate([area[:, a], -area[inner, a]]) / V[rows], (rows, cols)),
                             shape=(n, len(tet))) for a in range(3))
    return _Rule("scni", tri_B.x, V, V, facet_points=pts, Sg=Sg), tet


def _products(P: sp.csr_matrix, dP: tuple, F: sp.csr_matrix, dF: tuple, wv: np.ndarray, wg: np.ndarray):
    """L2 part S0 = P^T Wv F and gradient products G[a][b] = dP_a^T Wg dF_b, each (n_B, n_J)."""
    S0 = (P.T @ sp.diags(wv) @ F).tocsr()
    Wg = sp.diags(wg)
    G = [[(dP[a].T @ Wg @ dF[b]).tocsr() for b in range(3)] for a in range(3)]
    return S0, G


# ---------------------------------------------------------------------- the coupler
@dataclass(frozen=True)
class CondCurve:
    """Cond(A) over the junction length l (paper Fig. 27): ``l`` (m,), ``cond`` (m,),
    the minimiser ``l_opt`` (m, refined between samples) and ``cond_opt``; ``h_B`` (m)."""

    l: np.ndarray
    cond: np.ndarray
    l_opt: float
    cond_opt: float
    h_B: float


class Coupler3D:
    """The interface's per-step solver for one 3D bridging zone (same interface as :class:`Coupler`).

    Parameters
    ----------
    cnem, dem : the two sides' bridge descriptions; positions (nb, 3) m, weighted masses (nb,) kg.
    zone : (b0, b1), the bridging zone's extent along x, m.
    h_B : mediator spacing, m.
    l : junction length, m (0: L2 coupling).
    dt : the common time step, s.
    section : the zone's cross-section: a :class:`Circle` / :class:`Rectangle`, a float (radius
        of a disk about the x axis), or None (a disk about the x axis through the CNEM bridge
        nodes' largest distance from it). The zone is shrunk to what all sides cover
        (:func:`covered_slab`); :attr:`slab` is the zone actually used.
    quadrature : "gauss" (default, with ``refine`` subdivision levels) or "scni" (module doc).
    h1 : "gradient" (default, block diagonal) or "strain" (paper eq. 69's eps : eps).
    seed, jitter : of the mediator nodes' jitter (``jitter * h_B``).
    margin : containment margin of the shrunk slab in the side hulls, relative to h_B.

    Attributes (SI)
    ---------------
    x_B (n_B, 3) mediator nodes; tri_B their triangulation; slab; C_C (3 n_B, 3 n_C), c_D
    (3 n_B, 3 n_D) csr, m^3; A (3 n_B, 3 n_B) csc, s m^6 / kg; cond_A; volumes (n_B,) the
    integrals of psi_k over the quadrature, m^3; n_quadrature; setup_time (s) and timings.
    """

    def __init__(self, cnem: SideData, dem: SideData, zone: tuple[float, float], h_B: float, l: float, dt: float,
                 *, section: Circle | Rectangle | float | None = None, quadrature: str = "gauss", refine: int = 0,
                 h1: str = "gradient", seed: int = 0, jitter: float = 1e-6, margin: float = 1e-6):
        t_start = time.perf_counter()
        if cnem.positions.shape[1] != 3 or dem.positions.shape[1] != 3:
            raise ProtocolError(f"the 3D coupler needs (nb, 3) positions, got cnem {cnem.positions.shape}, "
                                f"dem {dem.positions.shape}")
        if quadrature not in QUADRATURES:
            raise SolverError(f"quadrature must be one of {QUADRATURES}, got {quadrature!r}")
        if h1 not in H1_FORMS:
            raise SolverError(f"h1 must be one of {H1_FORMS}, got {h1!r}")
        if not (l >= 0 and dt > 0 and h_B > 0):
            raise SolverError(f"need l >= 0, dt > 0, h_B > 0, got l={l!r}, dt={dt!r}, h_B={h_B!r}")
        b0, b1 = (float(v) for v in zone)
        if not b1 > b0:
            raise SolverError(f"the bridging zone needs b1 > b0, got ({b0!r}, {b1!r})")
        if section is None:
            section = Circle(float(np.max(np.hypot(cnem.positions[:, 1], cnem.positions[:, 2]))))
        elif not isinstance(section, (Circle, Rectangle)):
            section = Circle(float(section))
        self.zone = (b0, b1)
        self.section = section
        self.l, self.dt, self.h_B, self.h1, self.quadrature = float(l), float(dt), float(h_B), h1, quadrature
        self.timings: dict[str, float] = {}

        tic = time.perf_counter()
        self.slab = covered_slab(Slab(b0, b1, section), {"cnem": cnem.positions, "dem": dem.positions},
                                 margin=margin * h_B)
        lost = 1.0 - self.slab.volume / Slab(b0, b1, section).volume
        if lost > 0:
            sec = self.slab.section
            size = f"radius {sec.radius:.4g} m" if isinstance(sec, Circle) else f"{sec.lo}..{sec.hi} m"
            say = log.warning if lost > 0.3 else log.info
            say("bridging zone shrunk to what both sides' hulls cover: x in [%.6g, %.6g] m (asked [%.6g, %.6g]), "
                "section %s; %.2f %% of its volume dropped", self.slab.x0, self.slab.x1, b0, b1, size, 100 * lost)
        self.volume_lost = lost
        self.x_B = mediator_nodes_3d(self.slab, h_B, seed=seed, jitter=jitter)
        self.tri_B = Triangulation(self.x_B)
        tris = {}
        for name, side in (("cnem", cnem), ("dem", dem)):
            try:
                tris[name] = Triangulation(side.positions)
            except SolverError as e:
                raise ProtocolError(f"{name}: bridge positions cannot be tetrahedralised ({e})") from None
        self.timings["geometry"] = time.perf_counter() - tic

        tic = time.perf_counter()
        rule, start = _gauss_rule(self.tri_B, refine) if quadrature == "gauss" else _scni_rule(self.tri_B)
        if quadrature == "gauss":
            Psi, dPsi = rule.evaluate(self.tri_B, "mediator", start_tets=start)
        else:
            Psi = sp.identity(self.tri_B.n_nodes, format="csr")       # psi_k(x_l) = delta_kl
            _, dPsi = rule.evaluate(self.tri_B, "mediator", start_tets=start)
        self.n_quadrature = len(rule.value_points) if quadrature == "gauss" else len(rule.facet_points)
        self.volumes = np.asarray(Psi.T @ rule.wv).ravel()
        self._pieces, self._H = {}, {}
        for name in ("cnem", "dem"):
            F, dF = rule.evaluate(tris[name], name)
            self._pieces[name] = _products(Psi, dPsi, F, dF, rule.wv, rule.wg)
        self.timings["operators"] = time.perf_counter() - tic

        self.Minv_C = 1.0 / cnem.masses
        self.minv_D = 1.0 / dem.masses
        self._n = {"cnem": cnem.ids.size, "dem": dem.ids.size}
        tic = time.perf_counter()
        self._assemble(self.l)
        self.timings["factorise"] = time.perf_counter() - tic
        tic = time.perf_counter()
        self.cond_A = self.condition(self.l)
        self.timings["cond"] = time.perf_counter() - tic
        self.setup_time = time.perf_counter() - t_start
        log.info("3D mediator: %d nodes, h_B = %.4g m, l = %.4g m, %s quadrature (%d points), h1 = %s, "
                 "Cond(A) = %.4g, set-up %.2f s", self.n_mediator, h_B, l, quadrature, self.n_quadrature, h1,
                 self.cond_A, self.setup_time)

    # -- operators
    @property
    def block_diagonal(self) -> bool:
        """True when C and A are kron(scalar, I_3) (``h1 == "gradient"``)."""
        return self.h1 == "gradient"

    def _h1(self, name: str) -> sp.csr_matrix:
        """The scalar H1 part sum_a G[a][a] (n_B, n_J), m (cached)."""
        if name not in self._H:
            G = self._pieces[name][1]
            self._H[name] = (G[0][0] + G[1][1] + G[2][2]).tocsr()
        return self._H[name]

    def _scalar_operator(self, name: str, l: float) -> sp.csr_matrix:
        return (self._pieces[name][0] + (l * l) * self._h1(name)).tocsr()

    def _full_operator(self, name: str, l: float) -> sp.csr_matrix:
        if self.block_diagonal:
            return sp.kron(self._scalar_operator(name, l), sp.identity(3), format="csr")
        S0, G = self._pieces[name]
        C = sp.kron(S0 + (0.5 * l * l) * self._h1(name), sp.identity(3))
        for a in range(3):
            for b in range(3):
                E = sp.csr_matrix(([1.0], ([a], [b])), shape=(3, 3))
                C = C + (0.5 * l * l) * sp.kron(G[b][a], E)       # C[3k+a, 3J+b] += l^2/2 d_b psi_k d_a phi_J
        return C.tocsr()

    def _A(self, l: float, block: bool) -> sp.csc_matrix:
        op = self._scalar_operator if block else self._full_operator
        Cc, Cd = op("cnem", l), op("dem", l)
        rep = 1 if block else 3
        A = 0.5 * self.dt * (Cc @ sp.diags(np.repeat(self.Minv_C, rep)) @ Cc.T
                             + Cd @ sp.diags(np.repeat(self.minv_D, rep)) @ Cd.T)
        return sp.csc_matrix(A)

    def _assemble(self, l: float) -> None:
        self.C_C = self._full_operator("cnem", l)
        self.c_D = self._full_operator("dem", l)
        if self.block_diagonal:
            S_C, S_D = self._scalar_operator("cnem", l), self._scalar_operator("dem", l)
            # the per-step products, transposes formed once: r = S_C v_C - S_D v_D, g_C = G_C lambda,
            # g_D = G_D lambda, as serial (n, 3) kernels (common.numerics.spmv: ~1.5x scipy's products)
            self._k = {"S_C": Csr3(S_C), "S_D": Csr3(S_D),
                       "G_C": Csr3(sp.diags(-self.Minv_C) @ S_C.T), "G_D": Csr3(sp.diags(self.minv_D) @ S_D.T)}
            self._A_solve = self._A(l, True)
            self.A = sp.kron(self._A_solve, sp.identity(3), format="csc")
        else:
            self.A = self._A(l, False)
            self._A_solve = self.A
        self._lu = factorize(self._A_solve)

    def condition(self, l: float) -> float:
        """Cond(A) (paper eq. 77) for junction length ``l`` (m) on this mediator and quadrature
        (:func:`sparse_condition`; inf when A is singular)."""
        return sparse_condition(self._A(l, self.block_diagonal))

    @property
    def n_mediator(self) -> int:
        return self.x_B.shape[0]

    # -- per step
    def _check(self, name: str, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        n = self._n[name]
        if v.shape == (3 * n,):
            v = v.reshape(n, 3)
        if v.shape != (n, 3):
            raise ProtocolError(f"{name}: expected velocities of shape ({n}, 3), got {v.shape}")
        return v

    def _project(self, v_c: np.ndarray, v_d: np.ndarray) -> np.ndarray:
        """C_C v_C - c_D v_D as (n_B, 3), m^4/s."""
        if self.block_diagonal:
            r = self._k["S_C"].matvec(v_c)
            r -= self._k["S_D"].matvec(v_d)
            return r
        return (self.C_C @ v_c.ravel() - self.c_D @ v_d.ravel()).reshape(-1, 3)

    def residual(self, v_c: np.ndarray, v_d: np.ndarray) -> np.ndarray:
        """Constraint residual per mediator node and component, as a velocity (m/s), (n_B, 3):
        (C_C v_C - c_D v_D)_k / int psi_k."""
        return self._project(self._check("cnem", v_c), self._check("dem", v_d)) / self.volumes[:, None]

    def solve(self, v_c: np.ndarray, v_d: np.ndarray, residual: bool = True) -> dict:
        """One step's correction from predicted velocities (n_C, 3), (n_D, 3) m/s.

        Returns g_cnem (n_C, 3), g_dem (n_D, 3) in m/s^2, lambda (n_B, 3) in N/m^3, and the
        largest velocity residual (m/s) before and after the correction v + dt/2 g (after:
        None unless ``residual``; its product with A costs as much as the solve itself).
        """
        v_c, v_d = self._check("cnem", v_c), self._check("dem", v_d)
        r = self._project(v_c, v_d)
        if self.block_diagonal:
            lam = self._lu.solve(r)
            g_c = self._k["G_C"].matvec(lam)
            g_d = self._k["G_D"].matvec(lam)
            # C_C (v_C + dt/2 g_C) - c_D (v_D + dt/2 g_D) = r - A lambda: one n_B x n_B product
            after = (float(np.max(np.abs((r - self._A_solve @ lam) / self.volumes[:, None])))
                     if residual else None)
            return {"g_cnem": g_c, "g_dem": g_d, "lambda": lam,
                    "residual_before": float(np.max(np.abs(r / self.volumes[:, None]))), "residual": after}
        else:
            lam = self._lu.solve(r.ravel()).reshape(-1, 3)
            g_c = -self.Minv_C[:, None] * (self.C_C.T @ lam.ravel()).reshape(-1, 3)
            g_d = self.minv_D[:, None] * (self.c_D.T @ lam.ravel()).reshape(-1, 3)
        after = None
        if residual:
            after = float(np.max(np.abs(self._project(v_c + 0.5 * self.dt * g_c, v_d + 0.5 * self.dt * g_d)
                                        / self.volumes[:, None])))
        return {"g_cnem": g_c, "g_dem": g_d, "lambda": lam,
                "residual_before": float(np.max(np.abs(r / self.volumes[:, None]))), "residual": after}


# Density of A above which the per-step solve uses a dense Cholesky factor: on a mediator of a few
# hundred nodes A fills up and the sparse LU's factors then hold more numbers than the dense
# triangle (the default scene's figures: docs/studies.md section 5.3).
DENSE_FILL = 0.25


class _DenseCholesky:
    """A dense Cholesky factor with the ``solve`` of scipy's SuperLU (1 or 2-D right-hand sides)."""

    def __init__(self, A: np.ndarray):
        self._c = sla.cho_factor(A, lower=True, check_finite=False)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        return sla.cho_solve(self._c, rhs, check_finite=False)


def factorize(A: sp.spmatrix):
    """The factorisation of the symmetric positive semi-definite coupling matrix A used every step:
    dense Cholesky when A is denser than DENSE_FILL, else (or when round-off makes the Cholesky of
    a numerically singular A break down: Cond(A) then says why, server.check_conditioning) a sparse
    LU. Raises SolverError when the LU finds A exactly singular."""
    n = A.shape[0]
    if n and A.nnz > DENSE_FILL * n * n:
        try:
            return _DenseCholesky(A.toarray())
        except (sla.LinAlgError, ValueError):  # not positive definite to working precision
            log.debug("dense Cholesky of A broke down; sparse LU instead")
    try:
        return spla.splu(sp.csc_matrix(A))
    except RuntimeError as exc:  # singular
        raise SolverError(f"the coupling matrix A is singular ({exc}); check h_B against the dof spacings") \
            from None


def sparse_condition(A: sp.spmatrix, *, rtol: float = 1e-10) -> float:
    """Cond(A) = lambda_max / lambda_min of a symmetric positive semi-definite sparse A (paper eq. 77)
    from its two extreme eigenvalues: Lanczos for the largest, shift-invert at 0 (a sparse LU) for
    the smallest. Returns inf when A is singular to working precision (LU breakdown, or lambda_min
    <= 1e-14 lambda_max: e.g. more mediator nodes than the two sides' bridge dofs can constrain).
    Matrices below 64 rows use the dense eigenvalues (Lanczos needs k < n)."""
    A = sp.csc_matrix(A)
    scale = abs(A).max()
    if not scale > 0:
        return math.inf
    A = A / scale                             # ARPACK's tolerances are for O(1) entries
    n = A.shape[0]
    if n < 64:
        ev = np.linalg.eigvalsh(A.toarray())
        lmax, lmin = float(ev[-1]), float(ev[0])
    else:
        lmax = float(spla.eigsh(A, k=1, which="LA", tol=rtol, return_eigenvectors=False)[0])
        try:
            lmin = float(spla.eigsh(A, k=1, sigma=0.0, which="LM", tol=rtol, return_eigenvectors=False)[0])
        except (RuntimeError, spla.ArpackError, ValueError):   # exactly singular: the LU breaks down
            return math.inf
    if not lmax > 0 or lmin <= 1e-14 * lmax:
        return math.inf
    return lmax / lmin


def cond_vs_l(coupler: Coupler3D, ls: np.ndarray | None = None, *, refine: bool = True) -> CondCurve:
    """Cond(A) over junction lengths ``ls`` (m; default 0 and h_B * geomspace(0.01, 10, 31)).

    l_opt is the sampled minimiser, refined (``refine``) by a bounded 1D minimisation in log l
    between its neighbours (paper Fig. 27 / Table 5: Cond falls to a minimum at l_opt ~ h_B for
    a coarse mediator, then grows ~ l^4).
    """
    h = coupler.h_B
    ls = np.concatenate([[0.0], h * np.geomspace(1e-2, 10.0, 31)]) if ls is None else np.asarray(ls, dtype=float)
    if ls.ndim != 1 or ls.size < 1 or np.any(ls < 0):
        raise SolverError("ls must be a non-empty 1D array of junction lengths >= 0")
    conds = np.array([coupler.condition(float(l)) for l in ls])
    i = int(np.argmin(conds))
    l_opt, c_opt = float(ls[i]), float(conds[i])
    if refine and 0 < i < ls.size - 1 and ls[i - 1] > 0:
        res = minimize_scalar(lambda t: coupler.condition(10.0 ** t), method="bounded",
                              bounds=(math.log10(ls[i - 1]), math.log10(ls[i + 1])), options={"xatol": 1e-3})
        if res.fun < c_opt:
            l_opt, c_opt = float(10.0 ** res.x), float(res.fun)
    return CondCurve(l=ls, cond=conds, l_opt=l_opt, cond_opt=c_opt, h_B=h)


def make_coupler(cnem: SideData, dem: SideData, zone: tuple[float, float], h_B: float, l: float, dt: float,
                 **options) -> Coupler | Coupler3D:
    """The 1D :class:`~interface_server.coupling.Coupler` or the :class:`Coupler3D`, by the sides' dimension
    (``options`` go to :class:`Coupler3D`)."""
    dims = {cnem.positions.shape[1], dem.positions.shape[1]}
    if len(dims) != 1:
        raise ProtocolError(f"the two sides' bridge positions differ in dimension: cnem {cnem.positions.shape}, "
                            f"dem {dem.positions.shape}")
    dim = dims.pop()
    if dim == 1:
        if options:
            raise SolverError(f"options {sorted(options)} apply to the 3D coupler only")
        return Coupler(cnem, dem, zone, h_B, l, dt)
    if dim == 3:
        return Coupler3D(cnem, dem, zone, h_B, l, dt, **options)
    raise ProtocolError(f"bridge positions must be 1D or 3D, got dimension {dim}")
