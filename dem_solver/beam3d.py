"""The 3D DEM beam as a participant engine: packed spheres, beam bonds, loads and probes.

A cylinder along x in [0, L] is packed by the cooker, near-touching pairs are
bonded (the bonds of the lateral wall layer stiffened by
:func:`dem_solver.packing.surface_bond_factor`, as in the calibration), the particle density is chosen so that the total mass is
rho_macro * V (paper: the packing is ~63 % compact). A clamped end is a cut
through a support: the packing runs ``CLAMP_DEPTH`` mean radii past the face
(V includes it) and the particles centred behind the face are fixed; loads are spread over the
particles within one mean diameter of x = L (a pulse on ``load.face = "start"``: of x = 0, when the DEM
reaches it), ramped over ``load.rise_time``, each particle's force acting at its face point (L, y_i, z_i). The shares are equal ones corrected by the least
change that makes them statically equivalent to the traction (:mod:`common.numerics.loads`, as
in the CNEM): resultant and moment about the axis those of the load, although the slab's
centroid is off the axis in a random packing:

- ``step``: axial force F (x), no moment;
- ``transverse``: force F along y, no moment about the axis;
- ``torque``: torque T about x as in-plane forces of zero resultant (tangential about the
  loaded particles' centroid: f_i = T (e_x x r_i) / sum |r_i|^2, r_i the offset from it);
- ``velocity``: a uniform initial axial velocity, no load.

Probes: the paper's check points as the mean axial velocity/displacement of the
particles in a slab one mean diameter thick at x; the free end's mean
displacement along the load and its least-squares rotation about x (:func:`section_rotation`).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from common.errors import SceneError, SolverError
from common.io.scene import Scene
from common.numerics.beam_theory import energy_scale, scene_theory
from common.numerics.loads import end_load_shares, load_factor, share_kind
from common.numerics.model1d import default_checkpoints
from common.numerics.sampling import energy_sample, load_checkpoints, section_rotation
from common.numerics.spall import free_face
from common.numerics.weights import nearest_zone
from dem_solver import integrator as vv
from dem_solver.bonds import as_range, bonds_touching
from dem_solver.contacts import ContactField, ContactMaterial
from dem_solver.failure import BondFailure
from dem_solver.state import BondSet, ParticleState, quat_rotate

log = logging.getLogger(__name__)


def theory(scene: Scene) -> dict:
    """Static free-end response and first frequency of the scene's fixed-free beam (docs/physics.md section 4)."""
    return scene_theory(scene)


@dataclass
class Beam3D:
    """A 3D DEM beam participant; in a coupled scene the DEM subdomain [dem_start, L], weighted."""

    role: str
    scene: Scene
    state: ParticleState
    bonds: BondSet
    clamped: np.ndarray  # bool (n,)
    loaded: np.ndarray  # int indices of the loaded slab (centres within 2 R of the loaded face; may be empty)
    load_dir: np.ndarray  # (k, 3) unit load share per loaded particle (force per unit magnitude)
    checkpoints: list  # (name, slab mask, x)
    x0: np.ndarray  # reference positions (n, 3)
    # bridging domain (coupled scenes): weights alpha_D = 1 - alpha at the centres / bond midpoints
    w_particle: np.ndarray | None = None  # (n,), 1 when uncoupled
    w_bond: np.ndarray | None = None  # (m,)
    bridge: np.ndarray | None = None  # int, bridge particles (coupled) or empty
    in_zone: np.ndarray | None = None  # bool (n,), centre in the bridging zone
    bond_in_zone: np.ndarray | None = None  # bool (m,), bond midpoint in the zone
    free_end: bool = True
    failure: BondFailure | None = None  # breakable bonds (dem.failure), None: elastic
    rear: np.ndarray | None = None  # int, the particles within a diameter of the free face (spall)
    load_x: float | None = None  # m, the loaded face (x = L, or 0 for load.face = start); None: L
    contacts: ContactField | None = None  # unbonded particles repel (dem.contacts)
    dyn: vv.Dynamics | None = None
    dt: float = 0.0
    t: float = 0.0
    step: int = 0
    external_work: float = 0.0
    crack_in_zone: dict | None = None  # the first bonds broken in the zone: time s, x m, bonds so far

    # ------------------------------------------------------------------ engine protocol
    @property
    def n_dofs(self) -> int:
        return self.state.n

    def load_factor(self, t: float) -> float:
        """The end load's magnitude at time t (N, N m, or the pulse's force on the face; common.numerics.loads),
        for engines that step this beam's model themselves (the LAMMPS adapter)."""
        return self._load_factor(t)

    def _load_factor(self, t: float) -> float:
        ld, g = self.scene.load, self.scene.geometry
        return load_factor(ld.kind, ld.magnitude, ld.rise_time, t, duration=ld.pulse_duration, face_area=g.area)

    def __post_init__(self):
        n, m = self.state.n, self.bonds.m
        if self.w_particle is None:
            self.w_particle = np.ones(n)
        if self.w_bond is None:
            self.w_bond = np.ones(m)
        if self.bridge is None:
            self.bridge = np.zeros(0, dtype=np.int64)
        if self.in_zone is None:
            self.in_zone = np.zeros(n, bool)
        if self.bond_in_zone is None:
            self.bond_in_zone = np.zeros(m, bool)
        self._dt_crit = None
        self._split = None
        self._rest_pending = False  # predict ran its first part; predict_rest still to run
        self._rest_energy = None  # the energy buffer predict_rest fills too (a recorded step)
        self._bond_energy = np.zeros(m)
        self._energy_step = -1
        # The load acts on the end face x = L, not at the slab's centres ~R inside it: each loaded
        # particle carries its share f_i at the face point x_i + (L - x_i) e_x, i.e. f_i plus the couple
        # (L - x_i) e_x x f_i (a dead load: directions fixed). The free end is probed at the same points.
        if self.load_x is None:
            self.load_x = self.scene.geometry.length
        self._arm = np.zeros((self.loaded.size, 3))
        self._arm[:, 0] = self.load_x - self.x0[self.loaded, 0]
        self.load_couple = np.cross(self._arm, self.load_dir)  # (k, 3) N m per unit magnitude
        self._has_couple = bool(np.any(self.load_couple != 0.0))

    @property
    def coupled(self) -> bool:
        return self.scene.model == "coupled"

    @property
    def wmass(self) -> np.ndarray:
        """Weighted masses alpha_D m (n,), kg."""
        return self.state.mass * self.w_particle

    @property
    def winertia(self) -> np.ndarray:
        """Weighted moments of inertia alpha_D I (n,), kg m^2."""
        return self.state.inertia * self.w_particle

    def _f_ext(self, t: float) -> np.ndarray:
        f = np.zeros((self.state.n, 3))
        f[self.loaded] = self._load_rows(t)
        return f

    def _t_ext(self, t: float) -> np.ndarray | None:
        """The load's couples (n, 3) N m (face-equivalent load), None when it has none (tension)."""
        if not self._has_couple:
            return None
        c = np.zeros((self.state.n, 3))
        c[self.loaded] = self._couple_rows(t)
        return c

    @property
    def particle_form(self) -> bool:
        """The ``particle`` force weighting: unweighted bonds, each particle's weight on its total force."""
        return self.coupled and self.scene.coupling.force_weighting == "particle"

    def critical_dt(self) -> float:
        """2 / omega_max with rotations, of the unclamped (weighted) beam (clamping only raises it), s.

        In the particle form (w_i f_i) / (w_i m_i) = f_i / m_i: the weighted system's frequencies are the
        unweighted beam's."""
        if self._dt_crit is None:
            if self.coupled and not self.particle_form:
                self._dt_crit = float(vv.critical_time_step(self.state, self.bonds, method="lanczos",
                                                            bond_weight=self.w_bond, mass=self.wmass,
                                                            inertia=self.winertia))
            else:
                self._dt_crit = float(vv.critical_time_step(self.state, self.bonds, method="lanczos"))
        return self._dt_crit

    def energy_scale(self) -> float:
        """Initial kinetic energy plus twice the load's static work, J (blow-up detection)."""
        return energy_scale(self.scene, self.state.kinetic_energy())

    def bridge_description(self) -> dict:
        """ids, positions (nb, 3) m, weighted masses (nb,) kg, their weights (nb,), dt_crit s (weighted system),
        spacing m."""
        if not self.coupled:
            raise SceneError("model", self.scene.model, "coupled for a bridge description")
        d = self.bridge
        return {"ids": d.astype(np.int64), "positions": self.state.x[d].copy(), "masses": self.wmass[d].copy(),
                "weights": self.w_particle[d].copy(), "dt_crit": self.critical_dt(),
                "spacing": 2.0 * self.scene.dem.mean_radius}

    def start(self, dt: float) -> None:
        self.dt = float(dt)
        self.state.v[self.clamped] = 0.0
        self.state.w[self.clamped] = 0.0
        if self.particle_form:
            self.dyn = vv.init(self.state, self.bonds, mass=self.wmass, inertia=self.winertia,
                               f_ext=self._f_ext(0.0), t_ext=self._t_ext(0.0), fixed=self.clamped,
                               force_scale=self.w_particle, failure=self.failure,
                               contacts=self.contacts)
        elif self.coupled:
            self.dyn = vv.init(self.state, self.bonds, bond_weight=self.w_bond, mass=self.wmass,
                               inertia=self.winertia, f_ext=self._f_ext(0.0), t_ext=self._t_ext(0.0),
                               fixed=self.clamped, failure=self.failure, contacts=self.contacts)
        else:
            self.dyn = vv.init(self.state, self.bonds, f_ext=self._f_ext(0.0), t_ext=self._t_ext(0.0),
                               fixed=self.clamped, failure=self.failure, contacts=self.contacts)
        # Coupled: the step is split so that the bridge velocities leave before the rest of the bond
        # forces are computed (predict / predict_rest); the bonds of the bridge particles go first
        # (build_beam stores them so: two contiguous ranges, which the range kernel streams).
        self._split = None
        if self.coupled and self.bridge.size and not self.dyn.field.parallel:
            self._split = tuple(as_range(p) for p in bonds_touching(self.bonds.pairs, self.bridge, self.state.n))

    def _load_rows(self, t: float) -> np.ndarray:
        """The (weighted) load on the loaded particles at time t, (k, 3) N (zero elsewhere)."""
        return self._load_factor(t) * self.load_dir * self.w_particle[self.loaded, None]

    def _couple_rows(self, t: float) -> np.ndarray:
        """The (weighted) couples of the face-equivalent load on the loaded particles, (k, 3) N m."""
        return self._load_factor(t) * self.load_couple * self.w_particle[self.loaded, None]

    def predict(self, record: bool = False) -> np.ndarray:
        """Steps 1-3; coupled: only as far as the bridge velocities (returned), the rest in predict_rest.
        ``record``: the caller samples this step, so the bond energies come out of the force pass."""
        rows = self.loaded
        x_old = self.state.x[rows]
        f_old = self.dyn.f_ext[rows]  # the load is zero outside the loaded rows
        if self._has_couple:
            # the couples' work over the step: the drift turns each particle by dt w_{n+1/2} exactly
            c_old = self.dyn.t_ext[rows]
            turn = self.dt * (self.state.w[rows] + 0.5 * self.dt * self.dyn.t[rows] / self.dyn.inertia[rows, None])
        self.t += self.dt
        self.step += 1
        f_new = self._load_rows(self.t)
        self.dyn.f_ext[rows] = f_new
        if self._has_couple:
            c_new = self._couple_rows(self.t)
            self.dyn.t_ext[rows] = c_new
            self.external_work += float(0.5 * np.sum((c_old + c_new) * turn))
        energy = None
        if record:
            energy, self._energy_step = self._bond_energy, self.step
        if self._split is not None:
            v = vv.predict_begin(self.state, self.dyn, self.dt, self.bridge, self._split[0], energy)
            self._rest_pending, self._rest_energy = True, energy
        else:
            v = vv.predict(self.state, self.dyn, self.dt, energy)
            if self.coupled:
                v = v[self.bridge].copy()
        self.external_work += float(0.5 * np.sum((f_old + f_new) * (self.state.x[rows] - x_old)))
        return v

    def predict_rest(self) -> None:
        """The part of the step the bridge velocities do not depend on (the other bonds, the last
        half-kick): the participant runs it while the interface solves."""
        if self._rest_pending:
            vv.predict_end(self.state, self.dyn, self.dt, self._split[1], self._rest_energy)
            self._rest_pending, self._rest_energy = False, None

    def correct(self, g: np.ndarray | None) -> None:
        """Coupled: g (nb, 3) m/s^2 on the bridge particles (zero elsewhere); uncoupled: (n, 3) or None."""
        self.predict_rest()  # a no-op when the participant already ran it
        if self.failure is not None:
            # the bonds that broke at this step's configuration; their pairs may touch from now on
            new = self.failure.stamp(self.t)
            if new.size and self.contacts is not None:
                self.contacts.release(self.bonds.pairs[new])
            if new.size and self.coupled:
                self._check_zone(new)
        if g is not None and self.coupled:
            # the bridge holds no clamped particle (build_beam refuses it), so g is zero elsewhere
            vv.correct_rows(self.state, self.dyn, self.dt, self.bridge, g)
            return
        vv.correct(self.state, self.dyn, self.dt, g)

    def _check_zone(self, new: np.ndarray) -> None:
        """A bond broken with its midpoint in the bridging zone (weight < 1 there): the continuum's field holds
        the particles there, so the crack is held shut (the lead before the zone is left out: its particles are
        not constrained, and its open face reflects the continuum's waves as the DEM's own free end would). ``coupling.on_crack_in_zone``
        ``stop``: a SolverError naming when, where and how far to move the zone; ``warn``: logged once, the
        first one kept in ``crack_in_zone`` (the summary reads the bonds' failure times itself)."""
        hit = new[self.bond_in_zone[new]]
        if hit.size == 0:
            return
        p = self.bonds.pairs[hit]
        xm = 0.5 * (self.x0[p[:, 0], 0] + self.x0[p[:, 1], 0])
        zones = self.scene.zones
        z = zones[int(nearest_zone(np.array([xm.mean()]), zones)[0])]
        x_crack = float(xm.max() if z.dem_side > 0 else xm.min())  # the deepest towards the continuum
        first = self.crack_in_zone is None
        if first:
            self.crack_in_zone = {"time": self.t, "x": x_crack, "bonds": 0}
        self.crack_in_zone["bonds"] += int(hit.size)
        msg = crack_in_zone_message(self.scene, self.t, x_crack, int(hit.size), float(self.w_bond[hit].min()), z)
        if self.scene.coupling.on_crack_in_zone == "stop":
            raise SolverError(msg)
        if first:
            log.warning("%s; running on (coupling.on_crack_in_zone = \"warn\")", msg)

    # ------------------------------------------------------------------ restart
    def save_state(self) -> dict:
        """Everything the next steps depend on (checkpoint / restart), at the end of a step: positions,
        velocities, rotations and spins; the forces and torques at x_{n+1} and the coupling g of the next
        half-kick (recomputing the forces would sum the split step's two passes in another order); the
        loads; t (s), the step, the external work (J); the bonds' failure history and the contact list
        with its tangential springs, when the scene has them."""
        if self._rest_pending:
            raise SolverError("dem: a state is saved between steps, not inside one (predict_rest pending)")
        st, d = self.state, self.dyn
        out = {"x": st.x.copy(), "v": st.v.copy(), "q": st.q.copy(), "w": st.w.copy(),
               "f": d.f.copy(), "torque": d.t.copy(), "g": d.g.copy(),
               "f_ext": None if d.f_ext is None else d.f_ext.copy(),
               "t_ext": None if d.t_ext is None else d.t_ext.copy(),
               "t": float(self.t), "step": int(self.step), "external_work": float(self.external_work),
               "crack_in_zone": None if self.crack_in_zone is None else dict(self.crack_in_zone)}
        if self.failure is not None:
            out["failure"] = {**self.failure.save_state(), "removed": int(d.field._removed)}
        if self.contacts is not None:
            out["contacts"] = self.contacts.save_state()
        return out

    def load_state(self, state: dict) -> None:
        """Put back a :meth:`save_state` after ``start``, on a beam built from the same scene (in place:
        the force field and the kernels hold these arrays)."""
        st, d = self.state, self.dyn
        pairs = (("x", st.x), ("v", st.v), ("q", st.q), ("w", st.w), ("f", d.f), ("torque", d.t), ("g", d.g),
                 ("f_ext", d.f_ext), ("t_ext", d.t_ext))
        for k, a in pairs:
            b = state.get(k)
            if (a is None) != (b is None) or (a is not None and np.shape(b) != a.shape):
                raise ValueError(f"dem: state {k} has shape {np.shape(b) if b is not None else None}, "
                                 f"the beam {None if a is None else a.shape}")
            if a is not None:
                a[...] = b
        self.t, self.step, self.external_work = float(state["t"]), int(state["step"]), float(state["external_work"])
        self.crack_in_zone = None if state.get("crack_in_zone") is None else dict(state["crack_in_zone"])
        if (self.failure is None) != ("failure" not in state) or (self.contacts is None) != ("contacts" not in state):
            raise ValueError("dem: the state's bond failure / contacts are not the scene's")
        if self.failure is not None:
            self.failure.load_state(state["failure"])
            d.field._removed = int(state["failure"]["removed"])
        if self.contacts is not None:
            self.contacts.load_state(state["contacts"], x_last=st.x)
        self._energy_step = -1
        self._rest_pending, self._rest_energy = False, None

    # ------------------------------------------------------------------ diagnostics
    def free_end_response(self) -> dict:
        """Mean displacement (3,) m and rotation about x (rad) of the end face x = L: each loaded
        particle's face point x_i + (L - x_i) e_x carried by its translation and rotation."""
        idx = self.loaded
        u = self.state.x[idx] - self.x0[idx] + quat_rotate(self.state.q[idx], self._arm) - self._arm
        return {"free_end/displacement": u.mean(axis=0), "free_end/rotation": section_rotation(self.x0[idx], u)}

    def sample(self) -> dict:
        """Weighted energies (J; pure/overlap split by centre / bond midpoint in the zone), probes."""
        s = self.state
        ke_p = 0.5 * (self.wmass * np.sum(s.v**2, axis=1) + self.winertia * np.sum(s.w**2, axis=1))
        if self.dyn is not None:
            if self._energy_step == self.step and not self._rest_pending:
                ie_b = self._bond_energy  # from this step's force pass (predict)
            else:
                ie_b = self.dyn.field.energy(s.x, s.q)
            if self.particle_form:  # no energy of its own: report the bond-weighted one (not conserved)
                ie_b = ie_b * self.w_bond
            if self.failure is not None:  # a bond broken after the force pass (the particle criterion)
                ie_b = np.where(self.failure.alive == 1, ie_b, 0.0)
        else:
            ie_b = np.zeros(self.bonds.m)
        ke, ie = float(ke_p.sum()), float(ie_b.sum())
        u = s.x - self.x0
        vel = np.array([s.v[m, 0].mean() for _, m, _ in self.checkpoints])
        disp = np.array([u[m, 0].mean() for _, m, _ in self.checkpoints])
        overlap = float(ke_p[self.in_zone].sum() + ie_b[self.bond_in_zone].sum())
        out = energy_sample(self.t, self.step, ke, ie, self.external_work, overlap, vel, disp)
        out.update(load_checkpoints(self.scene.load.kind, self.x0, u, s.v, [m for _, m, _ in self.checkpoints]))
        if self.free_end:
            out.update(self.free_end_response())
        if self.rear is not None and self.scene.load.kind == "pulse":  # the free face's pull-back signal
            out["rear_face/velocity"] = float(s.v[self.rear, 0].mean())
            out["sections/momentum"] = self.section_momentum()
        if self.contacts is not None:
            out["energy/contact"] = self.contacts.energy()
            out["contacts/count"] = float(self.contacts.n_contacts)
        if self.failure is not None:
            out["energy/released"] = self.failure.released_energy
            out["fracture/broken_bonds"] = float(self.failure.count)
        return out

    def field_positions(self) -> np.ndarray:
        return self.x0

    def fields(self) -> dict:
        out = {"fields/time": self.t, "fields/u": (self.state.x - self.x0).copy(), "fields/v": self.state.v.copy()}
        if self.failure is not None:
            out["fields/damage"] = self.damage()
            out["fracture/bond_t_fail"] = self.failure.t_fail.copy()
        return out

    def damage(self) -> np.ndarray:
        """Each particle's fraction of its bonds broken (n,) (0 for a particle with no bond)."""
        dead = self.failure.alive == 0
        n = self.state.n
        total = np.bincount(self.bonds.pairs.ravel(), minlength=n)
        broken = np.bincount(self.bonds.pairs[dead].ravel(), minlength=n)
        return np.divide(broken, total, out=np.zeros(n), where=total > 0)

    def _section_cuts(self) -> tuple[np.ndarray, np.ndarray, int]:
        """Cuts x_k = x_f - n k 2 R (k = 1 .. L / 2 R) inwards from the free face x_f (its outward normal n:
        the packing's first centres at x = 0, its last at x = L), each particle's slab (the cut on its
        inner side), and how many cuts are kept: coupled, those in the pure DEM (beyond the zone), where
        the DEM carries the bar's whole momentum."""
        if getattr(self, "_cuts", None) is None:
            _, normal = free_face(self.scene.geometry.length, self.scene.load.face)
            xs, d = self.x0[:, 0], 2.0 * self.scene.dem.mean_radius
            x_f = float(xs.min() if normal < 0 else xs.max())
            nb = max(1, int(round((float(xs.max()) - float(xs.min())) / d)))
            cuts = x_f - normal * d * np.arange(1, nb + 1)
            slab = np.minimum(np.floor(normal * (x_f - xs) / d).astype(np.int64), nb - 1)
            keep = nb
            if self.coupled:  # the cuts between the free face and the zone nearest to it
                zs = self.scene.zones
                edge = max(z.b1 for z in zs) if normal > 0 else min(z.b0 for z in zs)
                keep = int(np.sum(normal * (cuts - edge) >= 0.0))
            self._cuts = (cuts, slab, keep)
        return self._cuts

    def section_momentum(self) -> np.ndarray:
        """(nb,) axial momentum, kg m/s, of the bar between its free face and each cut x_k, signed along the
        face's inward normal: its rate is the force the rest of the bar pulls across the cut with (tension
        > 0), the section's mean stress times its area (common.numerics.spall.section_stress)."""
        cuts, slab, keep = self._section_cuts()
        _, normal = free_face(self.scene.geometry.length, self.scene.load.face)
        p = np.cumsum(np.bincount(slab, self.wmass * self.state.v[:, 0], minlength=cuts.size))
        return -normal * p[:keep]

    def statics(self) -> dict:
        """Fixed datasets for the results file: the bonds' reference midpoints (m, 3) m, when they can break;
        the cuts of ``sections/momentum`` (m), for a pulse-loaded bar with a free face; the particles'
        radii (n,) m (the XDMF views show them)."""
        out = {"fields/radius": self.state.radius.copy()}
        if self.rear is not None and self.scene.load.kind == "pulse":
            cuts, _, keep = self._section_cuts()
            out["sections/x"] = cuts[:keep]
        if self.failure is not None:
            p = self.bonds.pairs
            out["fracture/bond_midpoint"] = 0.5 * (self.x0[p[:, 0]] + self.x0[p[:, 1]])
        return out


def largest_bonded_component(n: int, pairs: np.ndarray) -> np.ndarray:
    """Mask (n,) of the particles in the largest connected component of the bond graph."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if n == 0:
        return np.zeros(0, bool)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return label == np.argmax(np.bincount(label))


#: A clamped end face is a cut through a support of the same material: the packing continues this many
#: mean radii beyond the face (two layers of support) and every particle centred behind the face is
#: fixed, so that the displacement field extrapolates to zero at the face (docs/studies.md section 7).
CLAMP_DEPTH = 3.0

#: Breakable beams: the bonds whose midpoints lie within this many mean diameters of the loaded face
#: x = L keep their strength infinite (the load's platen), so that the load enters the body intact.
LOAD_GRIP = 3.0


def inertia_matched_density(x: np.ndarray, radius: np.ndarray, depth: np.ndarray, mass: float,
                            diameter: float, layer: float | None = None) -> np.ndarray:
    """(n,) particle densities, one for the bulk and one for the lateral wall layer (centres less
    than ``layer`` mean radii, default the bonds' SURFACE_LAYER, from the surface: ``depth``), such
    that the spheres carry the cylinder's ``mass`` and its polar moment of inertia about the axis,
    mass D^2 / 8 (orbit m (y^2 + z^2) plus spin 2/5 m a^2).

    Why: the packing's outer centres stop ~R inside the surface, so one uniform density carries the
    mass but not its distribution: the polar inertia of the validation beams came out 4.2 / 2.8 /
    1.9 % below the continuum's at R = 1 / 0.6 / 0.4 mm (D = 20 mm), which lifts the torsional f0 by
    +2.2 / +1.4 / +1.0 %. Mass per unit length, hence the axial and transverse modes, is unchanged;
    the wall layer comes out ~1.2 times denser than the bulk.
    """
    from dem_solver.packing import SURFACE_LAYER

    a = np.asarray(radius, float)
    vol = 4.0 / 3.0 * math.pi * a**3
    wall = np.asarray(depth, float) < (SURFACE_LAYER if layer is None else layer) * float(np.mean(a))
    arm = x[:, 1] ** 2 + x[:, 2] ** 2 + 0.4 * a**2
    if wall.all() or not wall.any():
        raise ValueError("inertia-matched mass needs both a bulk and a wall layer (is the beam too thin?)")
    lhs = np.array([[vol[~wall].sum(), vol[wall].sum()], [(vol * arm)[~wall].sum(), (vol * arm)[wall].sum()]])
    rho_bulk, rho_wall = np.linalg.solve(lhs, [mass, mass * diameter**2 / 8.0])
    if not (rho_bulk > 0 and rho_wall > 0):
        raise ValueError(f"no positive densities match the polar inertia (bulk {rho_bulk:.4g}, wall {rho_wall:.4g})")
    log.info("inertia-matched mass: wall layer (%.1f %% of the particles) %.4f times the bulk's density",
             100.0 * wall.mean(), rho_wall / rho_bulk)
    return np.where(wall, rho_wall, rho_bulk)


def build_beam(scene: Scene, progress: bool = False) -> Beam3D:
    """Pack, bond and load the scene's cylinder."""
    from dem_solver.calibration_curve import dem_parameters, describe
    from dem_solver.geometry import Cylinder
    from dem_solver.packing import pack, surface_bond_factor

    g, mat, dem = scene.geometry, scene.material, scene.dem
    L, D = g.length, g.diameter
    box = g.kind == "notched-box"
    parts = scene.dem_extents
    x_lo, x_hi = parts[0][0], parts[-1][1]
    tol = 1e-9 * L
    clamp_left = "left" in scene.bc.clamped and abs(x_lo) < tol
    clamp_right = "right" in scene.bc.clamped and abs(x_hi - L) < tol
    xs, rs, ps, volume = [], [], [], 0.0

    def solid(x0, x1):
        return (_box_domain(scene, x0, x1) if box else
                Cylinder(length=x1 - x0, diameter=D, origin=(x0, 0.0, 0.0)))

    def packed(domain, seed):
        pk = pack(domain, mean_radius=dem.mean_radius, dispersion=dem.dispersion, seed=seed,
                  bond_gap=dem.bond_gap, progress=progress)
        return np.asarray(pk.positions, float), np.asarray(pk.radii, float), np.asarray(pk.bond_pairs, np.int64)

    body = None
    if scene.model == "coupled" and dem.packing == "body":  # the full DEM's packing, cut to the regions
        b_lo, b_hi = (CLAMP_DEPTH * dem.mean_radius * ("left" in scene.bc.clamped),
                      CLAMP_DEPTH * dem.mean_radius * ("right" in scene.bc.clamped))
        body = packed(solid(-b_lo, L + b_hi), dem.seed)
    for k, (p_lo, p_hi) in enumerate(parts):  # one packing per DEM region (several regions: several bodies)
        c_lo, c_hi = clamp_left and k == 0, clamp_right and k == len(parts) - 1
        ext_lo, ext_hi = (CLAMP_DEPTH * dem.mean_radius * c for c in (c_lo, c_hi))
        domain = solid(p_lo - ext_lo, p_hi + ext_hi)
        if body is None:
            xp, rp, pp = packed(domain, dem.seed + k)
        else:
            bx, br, bp = body
            inside = (bx[:, 0] >= p_lo - ext_lo) & (bx[:, 0] <= p_hi + ext_hi)
            index = np.cumsum(inside) - 1
            pp = index[bp[inside[bp[:, 0]] & inside[bp[:, 1]]]]
            xp, rp = bx[inside], br[inside]
        # rattlers (no bond, ~0.4 % of a packing) and small bonded clusters detached from the body would
        # float free in a bonded DEM (a detached pair at a loaded end flies off): keep the largest component
        keep = largest_bonded_component(xp.shape[0], pp)
        if not keep.all():
            new_index = np.cumsum(keep) - 1
            n_free = int((np.bincount(pp.ravel(), minlength=xp.shape[0]) == 0).sum())
            pp = pp[keep[pp[:, 0]] & keep[pp[:, 1]]]
            xp, rp, pp = xp[keep], rp[keep], new_index[pp]
            log.info("dropped %d particles outside the bonded body (%d of them unbonded)", int((~keep).sum()), n_free)
        ps.append(pp + sum(len(a) for a in xs))
        xs.append(xp), rs.append(rp)
        volume += domain.volume
    x, radius, pairs = np.concatenate(xs), np.concatenate(rs), np.concatenate(ps)
    if scene.model == "coupled":
        # the bonds of the bridge particles first, as one block: the split step's two bond passes
        # (predict / predict_rest) then stream two contiguous ranges instead of interleaved subsets
        first, rest = bonds_touching(pairs, _bridge_particles(scene, x), x.shape[0])
        pairs = pairs[np.concatenate([first, rest])]
    # depth below the lateral surface (the box's: its four long faces; the notch's faces are left out)
    lateral = (np.minimum(0.5 * g.width - np.abs(x[:, 1]), 0.5 * g.height - np.abs(x[:, 2])) if box
               else 0.5 * D - np.hypot(x[:, 1], x[:, 2]))
    if dem.mass == "inertia" and not box:   # the matching is a cylinder's polar inertia
        density = inertia_matched_density(x, radius, lateral, mat.rho * volume, D)
    else:
        density = mat.rho * volume / float(np.sum(4.0 / 3.0 * math.pi * radius**3))
    state = ParticleState.from_spheres(x, radius, density)
    # the wall layer's bonds (lateral surface) stiffened as in the calibration boxes (packing.surface_bond_factor)
    bp = dem_parameters(scene, progress=progress)   # "auto": from material.E, nu by the calibration curve
    if bp.derived:
        log.info("%s", describe(bp))
    e_mu = bp.E_mu * surface_bond_factor(lateral, pairs, float(np.mean(radius)))
    bonds = BondSet.from_positions(x, radius, pairs, e_mu, bp.r_mu, dem.nu_mu)
    layer = 2.0 * dem.mean_radius
    clamped = np.zeros(state.n, bool)
    if clamp_left:
        clamped |= x[:, 0] < x_lo
    if clamp_right:
        clamped |= x[:, 0] > x_hi
    ld = scene.load
    # the loaded face: x = L, or x = 0 (a pulse on load.face = start), when the DEM reaches it; the other end
    # is the free face a pulse-loaded bar spalls from (rear)
    start = ld.face == "start"
    load_x = 0.0 if start else L
    holds_load = abs(x_lo) < tol if start else abs(x_hi - L) < tol
    near_load = (x[:, 0] < layer) if start else (x[:, 0] > L - layer)
    loaded = np.flatnonzero(near_load & ~clamped) if holds_load else np.zeros(0, np.int64)  # a support carries none
    if holds_load and loaded.size == 0:
        raise SceneError("dem.mean_radius", dem.mean_radius, "small enough that particles lie at the loaded end")
    # equal base shares (the centres lie at every depth of the slab: their projections on the face
    # overlap and have no tributary areas of their own; a random packing spreads them evenly), corrected
    # to the resultant and the moment about the axis of the traction they stand for, forces at the face
    # points (common.numerics.loads). Equal shares alone put the resultant at the slab's centroid, off
    # the axis: validation-tension at R = 1 mm 0.32 mm coupled (0.32 N m at 1 kN), 0.07 mm full DEM
    share = (end_load_shares(share_kind(ld.kind), x[loaded, 1:], np.ones(loaded.size), centroid=(0.0, 0.0))
             if loaded.size else np.zeros((0, 3)))
    if start:  # a traction on the face x = 0 acts along -x where the one on x = L acts along +x
        share = -share
    if ld.kind == "velocity":
        state.v[:, 0] = ld.magnitude
    weights = _bridge_weights(scene, x, pairs) if scene.model == "coupled" else {}
    if weights and np.any(clamped[weights["bridge"]]):
        raise SceneError("bc.clamped", list(scene.bc.clamped), "a clamped end cannot lie in the bridging zone")
    cps = []
    specified = [(c.name, c.model, c.x) for c in scene.outputs.checkpoints] or (
        default_checkpoints(scene) if scene.model == "coupled" else None) or [
        ("CnemCheckPoint", "cnem", 0.25 * L), ("OverlapCnemCheckPoint", "cnem", 0.5 * L),
        ("OverlapDemCheckPoint", "dem", 0.5 * L), ("DemCheckPoint", "dem", 0.75 * L)]
    for name, model, xc in specified:
        if scene.model == "coupled" and model != "dem":
            continue
        slab = np.abs(x[:, 0] - xc) < dem.mean_radius
        if slab.any():
            cps.append((name, slab, float(xc)))
    log.info("beam: %d particles, %d bonds (coordination %.2f), compactness %.3f, %d clamped, %d loaded",
             state.n, bonds.m, 2 * bonds.m / state.n, float(np.sum(4 / 3 * math.pi * radius**3)) / volume,
             int(clamped.sum()), loaded.size)
    if weights:
        log.info("bridging: %d bridge particles, %d particles and %d bonds in the zone, alpha_D in [%.3g, %.3g]",
                 weights["bridge"].size, int(weights["in_zone"].sum()), int(weights["bond_in_zone"].sum()),
                 float(weights["w_particle"].min()), float(weights["w_particle"].max()))
    failure = None
    if dem.failure != "none":
        sigma_mu = dem.strength if dem.strength is not None else _micro_strength(scene, bp)
        mode = "hydrostatic" if dem.failure == "hydrostatic" else dem.failure_stress
        # beam stress: the wall layer's bonds are as much stronger as they are stiffer (the calibration's rule,
        # dem_solver.strength.bond_strengths); hydrostatic: one strength, the particles' stress decides
        strength = float(sigma_mu) * (np.ones(bonds.m) if mode == "hydrostatic" else e_mu / bp.E_mu * np.ones(bonds.m))
        # the loaded face is a platen: the bonds within LOAD_GRIP diameters of it do not break (the point
        # forces on the end layer bend its bonds far beyond what the traction they stand for would)
        xm = 0.5 * (x[pairs[:, 0], 0] + x[pairs[:, 1], 0])
        if holds_load:
            strength[np.abs(xm - load_x) < LOAD_GRIP * 2.0 * dem.mean_radius] = np.inf
        if scene.model == "coupled":  # the lead beyond a zone (weight eps, unconstrained) is no material: it
            # keeps the zone's particles interior ones; its open face takes the continuum's waves as a free end
            # would and broke a few bonds when the spall bar's blow passed (docs/physics.md 3.6)
            inside = np.any([(xm >= a) & (xm <= b) for a, b in scene.dem_regions], axis=0)
            strength[~inside] = np.inf
        # the hydrostatic criterion's particle volumes: the spheres' over the packing's compactness
        vol = 4.0 / 3.0 * math.pi * radius**3
        failure = BondFailure(strength, mode, volume=vol * volume / float(vol.sum()))
        log.info("bond failure: %s (%s), micro strength %.4g MPa", dem.failure, mode, sigma_mu / 1e6)
    if start:
        rear = np.flatnonzero((x[:, 0] > x_hi - layer) & ~clamped) if not clamp_right else None
    else:
        rear = np.flatnonzero((x[:, 0] < x_lo + layer) & ~clamped) if not clamp_left else None
    contacts = None
    if dem.contacts != "none":
        material = ContactMaterial.from_material(mat, dem.friction if dem.contacts == "hertz-mindlin" else None)
        contacts = ContactField(radius, material, bonded=pairs)
    return Beam3D(role="dem", scene=scene, state=state, bonds=bonds, clamped=clamped, loaded=loaded,
                  load_dir=share, checkpoints=cps, x0=x.copy(), failure=failure, rear=rear, contacts=contacts,
                  load_x=load_x, free_end=bool(loaded.size), **weights)


#: A crack in a bridging zone: the zone moved this many mean diameters clear of it (the scatter of a crack's
#: bond midpoints about its plane is about one diameter; the other one keeps the zone's first particles bonded).
CRACK_ZONE_CLEARANCE = 2.0


def _box_domain(scene: Scene, x0: float, x1: float):
    """The notched box (``geometry.kind = "notched-box"``) over x in [x0, x1] as a solid: the box less its
    slot(s) where they meet the part (cnem_solver.nodes.NotchedBox's shape)."""
    from dem_solver.geometry import Box, Difference

    g = scene.geometry
    W, H = g.width, g.height
    body = Box(lo=(x0, -0.5 * W, -0.5 * H), hi=(x1, 0.5 * W, 0.5 * H))
    n0, n1 = g.notch_x - 0.5 * g.notch_width, g.notch_x + 0.5 * g.notch_width
    if n1 <= x0 or n0 >= x1:
        return body
    z_tip, pad = 0.5 * H - g.notch_depth, 0.1 * H   # the slots stick out of the box: no sliver faces
    cuts = [Box(lo=(n0, -0.5 * W - pad, z_tip), hi=(n1, 0.5 * W + pad, 0.5 * H + pad))]
    if g.notch_sides == "both":
        cuts.append(Box(lo=(n0, -0.5 * W - pad, -0.5 * H - pad), hi=(n1, 0.5 * W + pad, -z_tip)))
    return Difference(body, *cuts)


def crack_in_zone_message(scene: Scene, t: float, x_crack: float, n_bonds: int, weight: float, zone=None) -> str:
    """What a crack in a bridging zone tells the user: when, where, and the ``regions.dem_start`` (a zone at the
    DEM region's start, the region grown towards x = 0) or ``regions.dem_end`` (at its end, grown towards
    x = length) that puts the zone ``CRACK_ZONE_CLEARANCE`` diameters clear of it. ``zone``: the zone hit (a
    :class:`common.numerics.weights.Zone`; default the scene's first); ``x_crack`` the broken bonds' midpoint
    deepest towards the zone's continuum edge."""
    z = zone if zone is not None else scene.zones[0]
    b0, b1 = z.extent
    clear = CRACK_ZONE_CLEARANCE * 2.0 * scene.dem.mean_radius
    if z.dem_side > 0:
        move = b1 - x_crack + clear
        start = b0 - move
        fix = (f"move the zone at least {move * 1e3:.3g} mm towards x = 0 (regions.dem_start <= {start * 1e3:.4g} mm, "
               f"now {b0 * 1e3:.4g} mm)")
        short = start - scene.regions.dem_lead < 2.0 * scene.cnem.h
    else:
        move = x_crack - b0 + clear
        end = b1 + move
        fix = (f"move the zone at least {move * 1e3:.3g} mm towards x = length (regions.dem_end >= {end * 1e3:.4g} mm, "
               f"now {b1 * 1e3:.4g} mm)")
        short = scene.geometry.length - end - scene.regions.dem_lead < 2.0 * scene.cnem.h
    if short:
        fix += f"; that leaves less than 2 h_C = {2e3 * scene.cnem.h:.3g} mm of pure CNEM: run model = dem"
    return (f"a crack entered the bridging zone [{b0 * 1e3:.4g}, {b1 * 1e3:.4g}] mm at t = {t * 1e6:.4g} us: "
            f"{n_bonds} bond(s) broke with midpoints up to x = {x_crack * 1e3:.4g} mm (DEM weight down to "
            f"{weight:.3g}); the zone holds its particles to the continuum's field, so the crack is held shut: "
            f"{fix}")


def _micro_strength(scene: Scene, bp) -> float:
    """``dem.strength = "auto"``: the micro strength giving ``material.tensile_strength`` on this packing
    family (:mod:`dem_solver.strength`)."""
    from dem_solver.strength import micro_strength

    d = scene.dem
    return float(micro_strength(scene.material.tensile_strength, dispersion=d.dispersion, bond_gap=d.bond_gap,
                                nu_mu=d.nu_mu, r_mu=bp.r_mu,
                                mode="hydrostatic" if d.failure == "hydrostatic" else d.failure_stress))


def _bridge_particles(scene: Scene, x: np.ndarray) -> np.ndarray:
    """The bridge dofs (int64, increasing): centres in each zone and up to 2 R_mean beyond it on the DEM's side,
    [b0, b1 + 2 R] or [b0 - 2 R, b1] (their support meets the zone)."""
    d = 2.0 * scene.dem.mean_radius
    keep = np.zeros(len(x), bool)
    for z in scene.zones:
        lo, hi = (z.b0, z.b1 + d) if z.dem_side > 0 else (z.b0 - d, z.b1)
        keep |= (x[:, 0] >= lo) & (x[:, 0] <= hi)
    return np.flatnonzero(keep).astype(np.int64)


def _bridge_weights(scene: Scene, x: np.ndarray, pairs: np.ndarray) -> dict:
    """The DEM's bridging-domain weights alpha_D = 1 - alpha(s) over every zone, s from the zone's continuum
    edge (:func:`common.numerics.weights.zones_weight`).

    Particle masses, inertias and loads at the centre, bonds at the bond midpoint
    (action = reaction, energy conserving: docs/physics.md section 3). The DEM lies on the zone's
    DEM side, so s is clipped below at 0 (a centre can only sit beyond the continuum edge in the lead,
    or by round-off). Bridge dofs: :func:`_bridge_particles`.
    """
    from common.numerics.weights import zones_weight

    zones, cp = scene.zones, scene.coupling

    def alpha_d(pos):
        return zones_weight("dem", pos, zones, cp.weight, cp.eps, cp.alpha)

    def inside(pos):
        return np.any([z.contains(pos) for z in zones], axis=0)

    xm = 0.5 * (x[pairs[:, 0], 0] + x[pairs[:, 1], 0])
    return {"w_particle": alpha_d(x[:, 0]), "w_bond": alpha_d(xm), "bridge": _bridge_particles(scene, x),
            "in_zone": inside(x[:, 0]), "bond_in_zone": inside(xm)}
