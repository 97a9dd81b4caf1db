"""The 3D CNEM beam as a participant engine: nodes, stabilised nodal integration, loads and probes.

A cylinder along x in [0, L] (:func:`cnem_solver.nodes.cylinder_nodes`, spacing
h_C = ``cnem.h``) is tetrahedralised (:class:`common.numerics.nn3d.Triangulation`)
and integrated by SCNI with Laplace shape functions (:func:`common.numerics.scni.scni`):

    K = (1 - a) K_nodal + a K_sub       (N/m, node-major dofs u[3 J + alpha]),
    M = diagonal, rho V_L per dof (kg), by default re-weighted across the section to the
        exact polar moment of inertia (:func:`inertia_matched_mass`),

``a`` the sub-cell stabilisation (:data:`DEFAULT_STABILISATION`; docs/physics.md section 2).
A ``notched-box`` scene (full CNEM only) takes the nodes of :func:`cnem_solver.nodes.notched_box_nodes`
and the tetrahedralisation carved out of their Delaunay one (:func:`common.numerics.nn3d.carve`,
checked for conformity), with the plain lumped mass; its blow-up scale uses
:func:`common.numerics.beam_theory.notched_box_theory`.
The ``left`` clamp fixes every dof of the nodes within h/2 of x = 0 (the end-face
layer: this also restrains the lateral contraction there), ``right`` those within h/2
of x = L. The equations of motion M a = -K u + f_ext(t) are stepped by the same split
velocity Verlet as the DEM (docs/physics.md section 3)::

    v_half = v_n + dt/2 (a_n + g_n);  u_{n+1} = u_n + dt v_half
    a_{n+1} = M^-1 (-K u_{n+1} + f_ext(t_{n+1}))      (0 on clamped dofs)
    v*      = v_half + dt/2 a_{n+1}                     -> predict()
    v_{n+1} = v* + dt/2 g_{n+1}, g kept for the next step -> correct(g)

Loads act on the free-end face x = L (a pulse on ``load.face = "start"``: on x = 0), ramped linearly over
``load.rise_time`` then held,
with the DEM's conventions (dem_solver/beam3d.py) except that each face node takes the
share of its tributary face area w_i (a third of each end-face hull triangle it
belongs to, so that a uniform traction is represented exactly by the linear boundary
interpolation), where the DEM gives equal shares to its (uniformly spread) particles; in
both, the shares are then corrected by the least change that gives them the resultant and the
moment about the axis of the traction (:mod:`common.numerics.loads`):

- ``step``: axial force F, f_i ~ F w_i / sum w, no moment;
- ``transverse``: force F along y, the same shares, no moment about the axis;
- ``torque``: torque T about x, f_i ~ T w_i (e_x x r_i) / sum w_i |r_i|^2 (r_i the offset
  from the axis), zero resultant and sum r_i x f_i = T e_x (a traction linear in r, as in
  Saint-Venant torsion);
- ``velocity``: a uniform initial axial velocity, no load.

External work by the trapezoid rule, sum 1/2 (f_n + f_{n+1}) . (u_{n+1} - u_n).
Free-end response: the w-weighted mean displacement of the face nodes, and the
w-weighted mean rotation about x, (r x u)_x / |r|^2 (the axis node excluded).
Check points: the mass-weighted mean axial velocity/displacement of the nodes in a slab
one layer spacing (~h) thick centred at x.

Critical time step: dt_crit = 2 / omega_max, omega_max^2 the largest eigenvalue of
M^-1 K on the free dofs (Lanczos on M^-1/2 K M^-1/2): the P-wave speed governs, not
the bar speed.
"""
from __future__ import annotations

import logging
import math
import time as _time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from common.errors import SceneError, SolverError
from common.io.scene import Scene
from common.numerics.beam_theory import energy_scale, notched_box_theory, scene_theory
from common.numerics.loads import end_load_shares, load_factor, share_kind
from common.numerics.nn3d import Triangulation, carve
from common.numerics.model1d import default_checkpoints
from common.numerics.sampling import energy_sample, load_checkpoints
from common.numerics.scni import NodalIntegration, cell_stiffness, lame, lumped_mass, scni, stiffness
from common.numerics.spmv import SymmetricBlockMatrix
from common.numerics.weights import zones_weight
from cnem_solver.nodes import (HullUnion, NodeSet, NotchedBox, box_nodes, cylinder_nodes, join_node_sets,
                               notched_box_nodes)

log = logging.getLogger(__name__)

#: Sub-cell stabilisation a of K = (1 - a) K_nodal + a K_sub (docs/physics.md section 2): free of
#: spurious modes without the bending locking of sub-cell integration (a = 1) on coarse sections
#: (docs/studies.md section 7).
DEFAULT_STABILISATION = 0.5

#: Default lumping: ``"inertia"`` (:func:`inertia_matched_mass`); ``"lumped"`` is rho V_L.
DEFAULT_MASS = "inertia"



def theory(scene: Scene) -> dict:
    """Static free-end response and first frequency of the scene's fixed-free beam (docs/physics.md section 4)."""
    return scene_theory(scene)


def notched_box(scene: Scene) -> NotchedBox:
    """The scene's notched-box domain (geometry kind ``notched-box``), m."""
    g = scene.geometry
    return NotchedBox(g.length, g.width, g.height, g.notch_x, g.notch_width, g.notch_depth, sides=g.notch_sides)


def face_areas(tri: Triangulation, on_face: np.ndarray) -> np.ndarray:
    """Tributary area (n,) m^2 of the nodes of a plane boundary face: a third of each hull
    triangle whose three vertices are flagged ``on_face``; 0 elsewhere."""
    f = tri.hull_faces
    take = np.all(on_face[f], axis=1)
    X = tri.x[f[take]]
    area = 0.5 * np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1)
    return np.bincount(f[take].ravel(), weights=np.repeat(area / 3.0, 3), minlength=tri.n_nodes)


def load_shares(kind: str, x_face: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Force per unit load magnitude (k, 3) on the face nodes at ``x_face`` (k, 3) m with tributary
    areas ``w`` (k,) m^2: N/N for ``step`` (x) and ``transverse`` (y), N/(N m) for ``torque``; the
    area-weighted shares corrected to the resultant and the moment about the axis of the traction
    (:func:`common.numerics.loads.end_load_shares`, the DEM's too); zeros for other kinds."""
    x_face = np.asarray(x_face, dtype=float)
    return end_load_shares(kind, x_face[:, 1:], w, centroid=(0.0, 0.0))  # the cylinder's (or box's) axis


@dataclass
class CnemBeam3D:
    """A 3D CNEM beam participant; in a coupled scene the CNEM subdomain [0, b1], weighted.

    Operators (SI): ``K`` (3n, 3n) csr N/m and ``mass`` (3n,) kg, node-major dofs;
    ``fixed`` (3n,) bool clamped dofs. State: ``u``, ``v``, ``acc`` (n, 3) in m, m/s,
    m/s^2 (displacement from ``x0``, velocity, acceleration without coupling), ``g``
    (n, 3) m/s^2 the coupling correction kept for the next half-kick.
    """

    role: str
    scene: Scene
    nodes: NodeSet
    tri: Triangulation
    ni: NodalIntegration
    K: sp.csr_matrix
    mass: np.ndarray
    fixed: np.ndarray
    loaded: np.ndarray          # int (k,) free-end face nodes
    face_weight: np.ndarray     # (k,) tributary areas of the loaded nodes, m^2
    load_dir: np.ndarray        # (k, 3) load per unit magnitude (N/N, or N/(N m) for torque)
    checkpoints: list           # (name, slab mask (n,), x)
    stabilisation: float
    x0: np.ndarray              # (n, 3) reference positions, m
    alpha: np.ndarray = field(default=None)     # (n,) continuum weight at the nodes (1 uncoupled)
    bridge: np.ndarray = field(default=None)    # int, bridge nodes (coupled), else empty
    in_zone: np.ndarray = field(default=None)   # bool (n,), node in the bridging zone
    free_end: bool = True                       # the loaded face (x = L; load.face = start: x = 0) is this model's
    K_energy: sp.csr_matrix | None = None       # particle form: the weighted K for the energies (K is W K0)
    K_op: SymmetricBlockMatrix | None = None    # the step's K product (default: from K when it is symmetric)
    u: np.ndarray = field(default=None)
    v: np.ndarray = field(default=None)
    acc: np.ndarray = field(default=None)
    g: np.ndarray = field(default=None)
    dt: float = 0.0
    t: float = 0.0
    step: int = 0
    external_work: float = 0.0

    def __post_init__(self):
        n = self.x0.shape[0]
        self._free = np.flatnonzero(~self.fixed)
        self.K_ff = self.K[self._free][:, self._free].tocsr()
        self._K_energy_ff = (self.K_ff if self.K_energy is None
                             else self.K_energy[self._free][:, self._free].tocsr())
        self._fixed_nodes = self.fixed.reshape(n, 3)
        if self.K_op is None and np.all(self._fixed_nodes == self._fixed_nodes[:, :1]):
            try:   # symmetric blocks: a third of the CSR product's memory traffic (common.numerics.spmv)
                self.K_op = SymmetricBlockMatrix.from_csr(self.K, self._fixed_nodes[:, 0])
            except ValueError:   # not symmetric: the CSR product of the free block
                self.K_op = None
        self._inv_m = (1.0 / self.mass).reshape(n, 3)
        for name in ("u", "v", "acc", "g"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros((n, 3)))
        self._f_old = np.zeros((n, 3))
        if self.alpha is None:
            self.alpha = np.ones(n)
        if self.bridge is None:
            self.bridge = np.zeros(0, dtype=np.int64)
        if self.in_zone is None:
            self.in_zone = np.zeros(n, bool)

    @property
    def coupled(self) -> bool:
        return self.scene.model == "coupled"

    # ------------------------------------------------------------------ engine protocol
    @property
    def n_dofs(self) -> int:
        return self.x0.shape[0]

    @property
    def n_nodes(self) -> int:
        return self.x0.shape[0]

    def _load_factor(self, t: float) -> float:
        ld, g = self.scene.load, self.scene.geometry
        return load_factor(ld.kind, ld.magnitude, ld.rise_time, t, duration=ld.pulse_duration, face_area=g.area)

    def _f_ext(self, t: float) -> np.ndarray:
        f = np.zeros_like(self.x0)
        f[self.loaded] = self._load_factor(t) * self.load_dir
        f[self._fixed_nodes] = 0.0
        return f

    def internal_force(self, u: np.ndarray) -> np.ndarray:
        """-K u (n, 3) N on the free dofs (0 on clamped dofs) for displacements u (n, 3) m."""
        if self.K_op is not None:
            f = self.K_op.matvec(u)
            np.negative(f, out=f)
            return f
        f = np.zeros(u.size)
        f[self._free] = -(self.K_ff @ u.reshape(-1)[self._free])
        return f.reshape(u.shape)

    def _acceleration(self, f_ext: np.ndarray) -> np.ndarray:
        f_int = self.internal_force(self.u)
        self._f_int_at = (self.step, f_int)  # reused by the energies of this step's sample
        a = (f_int + f_ext) * self._inv_m
        a[self._fixed_nodes] = 0.0
        return a

    def omega_max(self, tol: float = 1e-8) -> float:
        """Largest circular frequency (rad/s) of the clamped beam: sqrt of the top eigenvalue of M^-1 K."""
        K, m = self.K_ff, self.mass[self._free]
        if self.K_energy is not None:  # particle form: (W M)^-1 (W K0) = M^-1 K0, the unweighted frequencies
            w = np.repeat(self.alpha, 3)[self._free]
            K, m = (sp.diags(1.0 / w) @ K).tocsr(), m / w
        s = 1.0 / np.sqrt(m)
        A = (sp.diags(s) @ K @ sp.diags(s)).tocsr()
        v0 = np.random.default_rng(12345).standard_normal(A.shape[0])
        lam = spla.eigsh(A, k=1, which="LA", tol=tol, v0=v0, return_eigenvectors=False)
        return float(math.sqrt(max(float(lam[0]), 0.0)))

    def critical_dt(self) -> float:
        """2 / omega_max of the clamped beam, s."""
        return 2.0 / self.omega_max()

    def energy_scale(self) -> float:
        """Initial kinetic energy plus twice the load's static work, J (blow-up detection)."""
        th = getattr(self, "_theory", None)
        if th is not None:                                    # notched box: its own estimate
            u = th["u_mean"]
            return float(self.kinetic_energy() + (2.0 * abs(self.scene.load.magnitude * u) if u else 0.0))
        return energy_scale(self.scene, self.kinetic_energy())

    def bridge_description(self) -> dict:
        """ids, positions (nb, 3) m, weighted nodal masses (nb,) kg, their weights (nb,), dt_crit s (weighted
        system), spacing m."""
        if not self.coupled:
            raise SceneError("model", self.scene.model, "coupled for a bridge description")
        d = self.bridge
        return {"ids": d.astype(np.int64), "positions": self.x0[d].copy(), "masses": self.mass[0::3][d].copy(),
                "weights": self.alpha[d].copy(), "dt_crit": self.critical_dt(), "spacing": float(self.nodes.h)}

    def start(self, dt: float) -> None:
        if not dt > 0:
            raise SolverError(f"the time step must be > 0, got {dt!r}")
        self.dt = float(dt)
        self.v[self._fixed_nodes] = 0.0
        self._f_old = self._f_ext(self.t)
        self.acc = self._acceleration(self._f_old)

    def predict(self, record: bool = False) -> np.ndarray:
        """Steps 1-3: v* of the bridge nodes (nb, 3) m/s (uncoupled: all (n, 3)); ``record`` changes nothing
        (the energies are computed when sampled)."""
        h = 0.5 * self.dt
        self.v += h * (self.acc + self.g)
        du = self.dt * self.v
        self.u += du
        self.t += self.dt
        self.step += 1
        f_new = self._f_ext(self.t)
        self.acc = self._acceleration(f_new)
        self.external_work += float(0.5 * np.sum((self._f_old + f_new) * du))
        self._f_old = f_new
        self.v += h * self.acc
        if self.coupled:
            return self.v[self.bridge].copy()
        return self.v

    def correct(self, g: np.ndarray | None) -> None:
        """Coupled: g (nb, 3) m/s^2 on the bridge nodes (zero elsewhere); uncoupled: (n, 3) or None."""
        if g is None:
            self.g[:] = 0.0
            return
        if self.coupled:
            self.g[:] = 0.0
            self.g[self.bridge] = np.asarray(g, dtype=float).reshape(-1, 3)
        else:
            self.g[:] = g
        self.g[self._fixed_nodes] = 0.0
        self.v += 0.5 * self.dt * self.g

    # ------------------------------------------------------------------ restart
    def save_state(self) -> dict:
        """Everything the next steps depend on (checkpoint / restart): u, v, acc, the coupling g of the
        next half-kick, the load at t, t (s), the step and the external work (J)."""
        return {"u": self.u.copy(), "v": self.v.copy(), "acc": self.acc.copy(), "g": self.g.copy(),
                "f_old": self._f_old.copy(), "t": float(self.t), "step": int(self.step),
                "external_work": float(self.external_work)}

    def load_state(self, state: dict) -> None:
        """Put back a :meth:`save_state` (after ``start``, on a beam built from the same scene)."""
        n = self.x0.shape
        for k, name in (("u", "u"), ("v", "v"), ("acc", "acc"), ("g", "g"), ("f_old", "_f_old")):
            a = np.array(state[k], dtype=float)
            if a.shape != n:
                raise ValueError(f"cnem: state {k} has shape {a.shape}, the beam {n}")
            setattr(self, name, a)
        self.t, self.step, self.external_work = float(state["t"]), int(state["step"]), float(state["external_work"])
        self._f_int_at = None  # the energies' cached -K u is of the initial state

    # ------------------------------------------------------------------ diagnostics
    def kinetic_energy(self) -> float:
        """1/2 v . M v, J."""
        return float(0.5 * np.dot(self.mass, (self.v * self.v).reshape(-1)))

    def _energy_force(self) -> np.ndarray:
        """-K u (n, 3) N at the current u with the energy's K: the step's internal force when it is that
        (bond form, u unchanged since the force was computed), else one product."""
        cached = getattr(self, "_f_int_at", None)
        if self.K_energy is None and cached is not None and cached[0] == self.step:
            return cached[1]
        if self.K_energy is None:
            return self.internal_force(self.u)
        f = np.zeros(self.u.size)
        f[self._free] = -(self._K_energy_ff @ self.u.reshape(-1)[self._free])
        return f.reshape(self.u.shape)

    def nodal_energies(self) -> np.ndarray:
        """Elastic energy attributed to the nodes, 1/2 u_i . (K u)_i (n,), J:
        sums to 1/2 u . K u exactly and costs nothing beyond the step's force (a nodal split; the
        cell split of :meth:`cell_energies` is the positive one, ~7x the cost of a step)."""
        return -0.5 * np.sum(self.u * self._energy_force(), axis=1)

    def internal_energy(self) -> float:
        """1/2 u . K u, J (particle form: with the weighted K of the bond form; not conserved)."""
        return float(np.sum(self.nodal_energies()))

    def cell_energies(self, u: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Weighted elastic energy per nodal cell (n,) and per stabilisation sub-cell (ns,), J:
        (1 - a) alpha_L V_L w(B_L u) and a alpha_L(s) V_s w(B_s u), w the strain energy density;
        their sum is 1/2 u . K u (the weighted K of :func:`weighted_stiffness`)."""
        u = self.u if u is None else u
        lam, mu = lame(self.scene.material.E, self.scene.material.nu)
        a = self.stabilisation

        def density(G):
            F = np.stack([g @ u for g in G], axis=2)          # [c, alpha, i] = du_alpha/dx_i
            eps = 0.5 * (F + np.transpose(F, (0, 2, 1)))
            tr = np.trace(eps, axis1=1, axis2=2)
            return 0.5 * lam * tr**2 + mu * np.sum(eps * eps, axis=(1, 2))

        ni = self.ni
        e_nodal = (1.0 - a) * self.alpha * ni.volumes * density(ni.G)
        e_sub = a * self.alpha[ni.sub_node] * ni.sub_volumes * density(ni.Gs) if a else np.zeros(ni.sub_volumes.size)
        return e_nodal, e_sub

    def free_end_response(self, u: np.ndarray | None = None) -> dict:
        """Area-weighted mean displacement (3,) m and rotation about x (rad) of the free-end face."""
        u = self.u if u is None else u
        uf = u[self.loaded]
        w = self.face_weight
        r = self.x0[self.loaded].copy()
        r[:, 0] = 0.0
        r2 = np.sum(r * r, axis=1)
        off = r2 > (1e-3 * self.nodes.h) ** 2           # the axis node (jittered by ~1e-6 h) has no rotation
        rot = np.cross(r[off], uf[off])[:, 0] / r2[off]
        return {"free_end/displacement": (w[:, None] * uf).sum(axis=0) / w.sum(),
                "free_end/rotation": float(np.dot(w[off], rot) / w[off].sum())}

    def response(self, u: np.ndarray | None = None) -> float:
        """The scalar free-end response along the load (x, y or the rotation about x)."""
        r = self.free_end_response(u)
        kind = self.scene.load.kind
        if kind == "torque":
            return r["free_end/rotation"]
        return float(r["free_end/displacement"][1 if kind == "transverse" else 0])

    def sample(self) -> dict:
        e_nodes = self.nodal_energies()
        ke, ie = self.kinetic_energy(), float(e_nodes.sum())
        m = self.mass[0::3]
        vel = np.array([np.dot(m[s], self.v[s, 0]) / m[s].sum() for _, s, _ in self.checkpoints])
        disp = np.array([np.dot(m[s], self.u[s, 0]) / m[s].sum() for _, s, _ in self.checkpoints])
        overlap = 0.0
        if self.coupled:
            ke_n = 0.5 * np.sum(self.mass.reshape(-1, 3) * self.v * self.v, axis=1)
            z = self.in_zone
            overlap = float(ke_n[z].sum() + e_nodes[z].sum())
        out = energy_sample(self.t, self.step, ke, ie, self.external_work, overlap, vel, disp)
        out.update(load_checkpoints(self.scene.load.kind, self.x0, self.u, self.v, [s for _, s, _ in self.checkpoints], m))
        if self.free_end:
            out.update(self.free_end_response())
        return out

    def field_positions(self) -> np.ndarray:
        return self.x0

    def fields(self) -> dict:
        return {"fields/time": self.t, "fields/u": self.u.copy(), "fields/v": self.v.copy()}

    # ------------------------------------------------------------------ verification helpers
    def static_displacement(self, magnitude: float | None = None) -> np.ndarray:
        """Displacements (n, 3) m solving K u = f_ext with the full (held) load, by sparse LU."""
        mag = self.scene.load.magnitude if magnitude is None else magnitude
        f = np.zeros_like(self.x0)
        f[self.loaded] = mag * self.load_dir
        u = np.zeros(self.x0.size)
        u[self._free] = spla.splu(self.K_ff.tocsc()).solve(f.reshape(-1)[self._free])
        return u.reshape(self.x0.shape)

    def frequencies(self, k: int = 6) -> np.ndarray:
        """The k lowest eigenfrequencies (Hz) of the clamped beam, K phi = omega^2 M phi (shift-invert)."""
        Mf = sp.diags(self.mass[self._free]).tocsc()
        lam = spla.eigsh(self.K_ff.tocsc(), k=k, M=Mf, sigma=0.0, which="LM", return_eigenvectors=False,
                         v0=np.random.default_rng(7).standard_normal(self._free.size))
        return np.sort(np.sqrt(np.maximum(lam, 0.0))) / (2.0 * math.pi)


def inertia_matched_mass(m0: np.ndarray, x: np.ndarray, polar_moment: float) -> np.ndarray:
    """Nodal masses m_i = m0_i (alpha + beta r_i^2) (n,) kg with the total mass of ``m0`` and the
    polar moment of inertia sum m_i r_i^2 = ``polar_moment`` (kg m^2), r_i the distance of node i
    from the x axis.

    The nodal (lumped) quadrature of rho r^2 over a coarse cross-section puts the surface
    nodes' whole cells at r = R: the lumped polar inertia of the validation beam is 13 %
    (h_C = 5 mm), 11 % (4 mm) and 5 % (3 mm) too large, which lowers the torsional
    frequency by 6 %, 5 % and 2.6 %. This moment-matched lumping removes that first-order
    error and keeps the total mass (so every rigid translation; the layers being alike,
    the mass per layer too, so axial and bending frequencies move by < 0.1 %); it
    refuses a non-positive mass.
    """
    r2 = x[:, 1] ** 2 + x[:, 2] ** 2
    A = np.array([[m0.sum(), m0 @ r2], [m0 @ r2, m0 @ (r2 * r2)]])
    alpha, beta = np.linalg.solve(A, [m0.sum(), polar_moment])
    m = m0 * (alpha + beta * r2)
    if not np.all(m > 0):
        raise SolverError("the inertia-matched lumped mass is not positive (node set too coarse)")
    return m


MASSES = ("lumped", "inertia")


def build_beam(scene: Scene, *, stabilisation: float = DEFAULT_STABILISATION, mass: str = DEFAULT_MASS,
               seed: int = 0, surface: str = "volume", merge_ratio: float = 0.1) -> CnemBeam3D:
    """Nodes, SCNI operators, clamp, loads and probes of the scene's cylinder (module doc).

    ``stabilisation`` is ``a`` of :func:`common.numerics.scni.stiffness`; ``mass``: ``"lumped"``
    (rho V_L, :func:`~common.numerics.scni.lumped_mass`) or ``"inertia"``
    (:func:`inertia_matched_mass` to the cylinder's rho pi R^4 L / 2); ``seed`` seeds the node
    jitter; ``surface`` the radial scaling of the node set (:mod:`cnem_solver.nodes`);
    ``merge_ratio`` is passed to :func:`~common.numerics.scni.scni`.
    """
    if scene.dim != 3 or scene.geometry.kind not in ("cylinder", "notched-box"):
        raise SceneError("geometry.kind", scene.geometry.kind, "cylinder or notched-box (dim = 3) for the 3D CNEM beam")
    if not stabilisation >= 0:
        raise SolverError(f"the CNEM stabilisation a must be >= 0, got {stabilisation!r}")
    if mass not in MASSES:
        raise SolverError(f"mass must be one of {MASSES}, got {mass!r}")
    t0 = _time.perf_counter()
    g, mat, h = scene.geometry, scene.material, scene.cnem.h
    parts = scene.cnem_extents
    x_lo, x_hi = parts[0][0], parts[-1][1]
    L = sum(p1 - p0 for p0, p1 in parts)  # the CNEM's length (both parts of CNEM | DEM | CNEM)
    notched = g.kind == "notched-box"
    if notched and scene.model == "cnem":
        box = notched_box(scene)
        nodes = notched_box_nodes(box, h, seed=seed)
        tri, _ = carve(nodes.x, box)
    elif notched:  # coupled: the notch lies in a DEM region, the CNEM's parts are plain boxes
        sets = [box_nodes((p1 - p0, g.width, g.height), h, origin=(p0, -0.5 * g.width, -0.5 * g.height), seed=seed + k)
                for k, (p0, p1) in enumerate(parts)]
        nodes = join_node_sets(sets)
        tri, _ = carve(nodes.x, HullUnion([s_.x for s_ in sets]))
    elif len(parts) > 1:  # CNEM | DEM | CNEM: each part its cylinder, the gap carved out of their Delaunay
        sets = [cylinder_nodes(p1 - p0, g.diameter, h, x0=p0, seed=seed + k, surface=surface)
                for k, (p0, p1) in enumerate(parts)]
        nodes = join_node_sets(sets)
        tri, _ = carve(nodes.x, HullUnion([s_.x for s_ in sets]))
    else:
        nodes = cylinder_nodes(L, g.diameter, h, x0=x_lo, seed=seed, surface=surface)
        tri = Triangulation(nodes.x)
    ni = scni(tri, merge_ratio=merge_ratio)
    m_dof = lumped_mass(ni, mat.rho)
    x = nodes.x
    if mass == "inertia" and notched:
        log.info("notched-box: lumped mass rho V_L (the inertia matching is for cylinders)")
        mass = "lumped"
    if mass == "inertia":
        polar = mat.rho * math.pi * g.diameter**4 / 32 * L
        m_dof = np.repeat(inertia_matched_mass(m_dof[0::3], x, polar), 3)
    n = nodes.n
    coupled = scene.model == "coupled"
    K_energy = K_op = K0 = None
    if coupled:
        alpha, bridge, in_zone = _bridge_weights(scene, x, h)
        K = weighted_stiffness(ni, mat.E, mat.nu, alpha, a=stabilisation)
        if scene.coupling.force_weighting == "particle":  # each node's own weight on its total force
            K_energy = K
            K0 = stiffness(ni, mat.E, mat.nu, a=stabilisation)
            K = (sp.diags(np.repeat(alpha, 3)) @ K0).tocsr()
        m_dof = m_dof * np.repeat(alpha, 3)
    else:
        alpha, bridge, in_zone = np.ones(n), np.zeros(0, dtype=np.int64), np.zeros(n, bool)
        K = stiffness(ni, mat.E, mat.nu, a=stabilisation)
    h_layer = nodes.spacing_x
    clamped = np.zeros(n, bool)
    if "left" in scene.bc.clamped:
        clamped |= x[:, 0] < x_lo + 0.5 * h_layer
    if "right" in scene.bc.clamped:
        clamped |= x[:, 0] > x_hi - 0.5 * h_layer
    fixed = np.repeat(clamped, 3)
    if K0 is not None:   # particle form: K = diag(alpha) K0, the symmetric K0 stored, its rows scaled
        K_op = SymmetricBlockMatrix.from_csr(K0, clamped, row_scale=alpha)
    if np.any(clamped[bridge]):
        raise SceneError("bc.clamped", list(scene.bc.clamped), "a clamped end cannot lie in the bridging zone")
    ld = scene.load
    # the loaded face: x = L, or x = 0 for a pulse on load.face = start (the coupled spall bar: the CNEM takes
    # the blow, the DEM holds the free face at x = L)
    start = ld.face == "start"
    free_end = abs(x_lo) < 1e-9 * g.length if start else abs(x_hi - g.length) < 1e-9 * g.length
    face = nodes.left if start else nodes.right
    w_all = face_areas(tri, face)
    loaded = np.flatnonzero(face) if free_end else np.zeros(0, dtype=np.int64)
    w = w_all[loaded]
    if not np.all(w > 0):
        raise SolverError("a loaded face node has no tributary area (the end face is not one plane patch)")
    share = load_shares(share_kind(ld.kind), x[loaded], w) if free_end else np.zeros((0, 3))
    if start:  # a traction on the face x = 0 acts along -x where the one on x = L acts along +x
        share = -share
    cps = []
    specified = [(c.name, c.model, c.x) for c in scene.outputs.checkpoints] or (
        default_checkpoints(scene) if coupled else None) or [
        ("CnemCheckPoint", "cnem", 0.25 * g.length), ("OverlapCnemCheckPoint", "cnem", 0.5 * g.length),
        ("OverlapDemCheckPoint", "dem", 0.5 * g.length), ("DemCheckPoint", "dem", 0.75 * g.length)]
    for name, model, xc in specified:
        if coupled and model != "cnem":
            continue
        slab = np.abs(x[:, 0] - xc) <= 0.5 * h_layer * (1.0 + 1e-6)
        if slab.any():
            cps.append((name, slab, float(xc)))
    beam = CnemBeam3D(role="cnem", scene=scene, nodes=nodes, tri=tri, ni=ni, K=K, mass=m_dof, fixed=fixed,
                      loaded=loaded, face_weight=w, load_dir=share, checkpoints=cps,
                      stabilisation=float(stabilisation), x0=x.copy(), alpha=alpha, bridge=bridge,
                      in_zone=in_zone, free_end=free_end, K_energy=K_energy, K_op=K_op)
    if notched:
        beam._theory = notched_box_theory(scene)
    if coupled:
        log.info("cnem bridging: %d bridge nodes, %d in the zone, alpha in [%.3g, %.3g]", bridge.size,
                 int(in_zone.sum()), float(alpha.min()), float(alpha.max()))
    if ld.kind == "velocity":
        beam.v[~clamped, 0] = ld.magnitude
    log.info("cnem beam: %d nodes, %d tetrahedra, %d integration points, a = %g, %s mass, %d clamped, "
             "%d loaded, volume %.6g m^3 (cylinder %.6g), built in %.2f s", n, len(tri.tets), ni.n_points,
             stabilisation, mass,
             int(clamped.sum()), loaded.size, float(ni.volumes.sum()),
             (notched_box(scene).volume if scene.model == "cnem" else g.width * g.height * L) if notched
             else math.pi * g.diameter**2 / 4 * L,
             _time.perf_counter() - t0)
    return beam


def _bridge_weights(scene: Scene, x: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuum weight alpha(s) at the nodes (n,) over every zone (s from the zone's continuum edge,
    clipped above at 1: the CNEM part ends at the zone's DEM edge), the bridge nodes (within 1.5 h of
    a zone on its continuum side: the natural neighbours of the zone, whose support meets it) and the
    in-zone flags."""
    cp, tol = scene.coupling, 1e-9 * scene.geometry.length
    alpha = zones_weight("cnem", x[:, 0], scene.zones, cp.weight, cp.eps, cp.alpha)
    bridge = np.zeros(len(x), bool)
    in_zone = np.zeros(len(x), bool)
    for z in scene.zones:  # the support reaches 1.5 h beyond the zone's continuum edge
        lo, hi = (z.b0 - 1.5 * h, z.b1 + tol) if z.dem_side > 0 else (z.b0 - tol, z.b1 + 1.5 * h)
        bridge |= (x[:, 0] >= lo) & (x[:, 0] <= hi)
        in_zone |= (x[:, 0] >= z.b0 - (tol if z.dem_side < 0 else 0.0)) & (x[:, 0] <= z.b1 + (tol if z.dem_side > 0 else 0.0))
    return alpha, np.flatnonzero(bridge).astype(np.int64), in_zone


def weighted_stiffness(ni: NodalIntegration, E: float, nu: float, alpha: np.ndarray, *,
                       a: float = DEFAULT_STABILISATION) -> sp.csr_matrix:
    """The bridging-domain stiffness (3n, 3n), N/m: every nodal cell's stress contribution weighted
    by its node's alpha (docs/physics.md section 3), the stabilisation sub-cells by their node's alpha:

        K_alpha = (1 - a) sum_L alpha_L V_L B_L^T D B_L + a sum_s alpha_L(s) V_s B_s^T D B_s.

    Exact per cell (the energy is sum_L alpha_L times cell L's energy: energy consistent), equal to
    :func:`~common.numerics.scni.stiffness` for alpha = 1 and symmetric positive semi-definite
    with the same rigid modes (each cell's term annihilates them)."""
    lam, mu = lame(E, nu)
    K = cell_stiffness(ni.G, ni.volumes * alpha, lam, mu)
    if a:
        K = (1.0 - a) * K + a * cell_stiffness(ni.Gs, ni.sub_volumes * alpha[ni.sub_node], lam, mu)
    K = 0.5 * (K + K.T)
    return K.tocsr()
