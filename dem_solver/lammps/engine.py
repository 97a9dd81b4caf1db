"""The LAMMPS engine: a built-in :class:`~dem_solver.beam3d.Beam3D` mirrored into LAMMPS and stepped there.

The step is the built-in's (docs/physics.md section 3.4), one ``run 1 pre no post no`` per
coupled step (~9 us of LAMMPS overhead):

* ``predict``: LAMMPS's velocity Verlet (half-kick with the forces left in ``f``, drift, the
  bonds at x_{n+1}, the ``fix external`` callback adding the end loads at t_{n+1} to ``f`` and
  their couples to ``torque``, the last half-kick); returns v* of the bridge particles.
* ``correct(g)``: v += dt/2 g on the bridge particles and f += m g, so that the next step's first
  half-kick carries the kept coupling acceleration, as the protocol's step 6 requires.

The model itself (packing, bonds, clamps, loads, weights, check points) is the built-in
engine's, built by :func:`dem_solver.beam3d.build_beam`; the critical time step, the energy
scale and the bridge description are its, and so are the results: on a recorded step the
state is copied back by atom id into the Beam3D, whose ``sample``/``fields`` write the same
results layout (LAMMPS's bpm/rotational has no energy; the bond energy is the built-in's
formula at LAMMPS's state). The ``particle`` force weighting needs unweighted bonds, masses
and loads in LAMMPS (w f / (w m) = f / m), the ``bond`` one weighted bonds, masses and loads.

Fracture: ``dem.failure = "beam_stress"`` is bpm/rotational's own breakage (``break yes``), its
critical forces and torques set from each bond's micro strength (:func:`~dem_solver.lammps.model.break_coefficients`,
weighted as the stiffnesses are) times the factor kappa that gives the built-in engine's macroscopic
strength (:mod:`dem_solver.lammps.strength`); the bonds it breaks are found after every run and booked in the
Beam3D's failure record (:mod:`dem_solver.lammps.fracture`), the contacts' exclusions released and a
crack in a bridging zone checked as the built-in engine does. ``dem.contacts = "hertz"`` is
``pair_style granular`` (hertz/material, no damping, no friction) with the built-in contacts' skin; the
contact energy and count of the samples are the built-in law's at LAMMPS's state. Not mapped (refused):
the ``hydrostatic`` criterion (a particle's stress, not a bond's) and Mindlin friction.

Checkpoint / restart (:class:`common.engine.Restartable`): LAMMPS's per-atom state by atom id, the forces
and torques of the next half-kick included, and with bond failure the atoms' bond lists in LAMMPS's order
with bpm/rotational's per-slot reference (its fix bond/history array); the reference itself is stored once
by LAMMPS at the set-up run from the data file's positions, which the resumed engine writes identically.
A resumed elastic run is the uninterrupted one bit for bit; with breaks (or contacts) LAMMPS's lists are
rebuilt at the restored state and the forces summed in another order, a round-off (:meth:`LammpsBeam.load_state`,
docs/validation.md).
"""
from __future__ import annotations

import logging
import shutil
import tempfile
import time

import numpy as np

from common.errors import SceneError, SolverError
from dem_solver.beam3d import Beam3D, build_beam
from dem_solver.lammps import load_lammps
from dem_solver.lammps.fracture import EnergyOfBonds, LammpsBreaks, book
from dem_solver.lammps.model import CLAMPED, FREE, LocalRows, bond_coefficients, break_coefficients, \
    check_bond_frames, script, write_data

log = logging.getLogger(__name__)

#: the per-atom arrays a checkpoint holds (by atom id), and with bond failure the bond lists and their history
_STATE = ("x", "v", "quat", "omega", "f", "torque")
_HISTORY = "d2_HISTORY_BPM_ROTATIONAL"  # bpm/rotational's fix bond/history: r0, the reference chord (4 per slot)
_TOPOLOGY = ("num_bond", "bond_type", "bond_atom", _HISTORY)


class LammpsBeam:
    """A :class:`common.engine.Engine` stepping a built-in beam model in LAMMPS.

    ``comm`` (an mpi4py communicator) runs it on that communicator's ranks: rank 0 is the engine the
    participant loop calls, the others follow it (:mod:`dem_solver.lammps.ranks`)."""

    role = "dem"

    def __init__(self, beam: Beam3D, *, comm=None, keep_files: bool = False):
        sc = beam.scene
        if beam.failure is not None and beam.failure.mode == "hydrostatic":
            raise SceneError("dem.failure", sc.dem.failure, "none or beam_stress with dem.engine = lammps "
                             "(bpm/rotational breaks a bond by its own forces and torques; the hydrostatic "
                             "criterion is a particle's stress)")
        if sc.dem.contacts not in ("none", "hertz"):
            raise SceneError("dem.contacts", sc.dem.contacts, "none or hertz with dem.engine = lammps (Mindlin "
                             "friction is not mapped to the granular pair style)")
        self.beam = beam
        self.scene = sc
        self.comm = comm
        self.keep_files = keep_files
        self.lmp = None
        self.dt = 0.0
        self.t = 0.0
        self.step = 0
        self.external_work = 0.0
        self._pulled = -1  # the step whose state the beam holds
        self._tmp = None
        check_bond_frames(beam.x0, beam.bonds.pairs)
        self._particle_form = beam.particle_form
        # what LAMMPS integrates: weighted masses and bonds (bond form), the particles' own (particle form)
        self._w_lmp = np.ones(beam.state.n) if self._particle_form else beam.w_particle.copy()
        self._mass_lmp = beam.state.mass * self._w_lmp
        self._w_bond_lmp = None if self._particle_form else beam.w_bond
        # the loads per unit magnitude as LAMMPS applies them, and (weighted) as the work counts them
        ld = beam.loaded
        self._dir_lmp = beam.load_dir * self._w_lmp[ld, None]
        self._couple_lmp = beam.load_couple * self._w_lmp[ld, None]
        self._dir_w = beam.load_dir * beam.w_particle[ld, None]
        self._couple_w = beam.load_couple * beam.w_particle[ld, None]
        self._has_couple = bool(np.any(beam.load_couple != 0.0))
        self._factor = 0.0  # the load factor the callback applies (set before each run)
        self._breaks = None  # the bonds LAMMPS broke (dem.failure)

    # ------------------------------------------------------------------ engine contract
    @property
    def n_dofs(self) -> int:
        return self.beam.n_dofs

    @property
    def checkpoints(self) -> list:
        return self.beam.checkpoints

    def critical_dt(self) -> float:
        return self.beam.critical_dt()

    def energy_scale(self) -> float:
        return self.beam.energy_scale()

    def bridge_description(self) -> dict:
        return self.beam.bridge_description()

    def _load_factor(self, t: float) -> float:
        """The end load's magnitude at t: the built-in engine's own (its shares are in load_dir, load_couple)."""
        return self.beam.load_factor(t)

    # ------------------------------------------------------------------ ranks
    @property
    def rank(self) -> int:
        return 0 if self.comm is None else self.comm.Get_rank()

    @property
    def size(self) -> int:
        return 1 if self.comm is None else self.comm.Get_size()

    def _order(self, op: str, arg=None):
        """Rank 0: tell the other ranks (waiting in :func:`dem_solver.lammps.ranks.follow`) to run ``_do_<op>``."""
        if self.size > 1:
            self.comm.bcast((op, arg), root=0)
        return getattr(self, "_do_" + op)(arg)

    def _gather(self, name: str, atoms: np.ndarray) -> np.ndarray | None:
        """A per-atom array's rows for ``atoms`` (built-in indices), on rank 0 (None on the others)."""
        k = self.rows.row[atoms]
        a = self.rows.array(name)
        if self.size == 1:
            return a[k].copy()
        on = np.flatnonzero(k >= 0)
        parts = self.comm.gather((on, a[k[on]]), root=0)
        if self.rank != 0:
            return None
        out = np.empty((atoms.size,) + a.shape[1:])
        for idx, vals in parts:
            out[idx] = vals
        return out

    # ------------------------------------------------------------------ the step
    def start(self, dt: float) -> None:
        """Build the LAMMPS model and compute its forces at t = 0 (the loads' included: the first half-kick)."""
        self._order("start", float(dt))

    def _do_start(self, dt: float) -> None:
        t0 = time.perf_counter()
        self.dt = float(dt)
        self.beam.start(self.dt)  # the built-in's own force field: the energies of the samples
        lammps = load_lammps()
        b, s = self.beam, self.beam.state
        args = ["-log", "none", "-screen", "none", "-nocite"]
        self.lmp = lammps.lammps(cmdargs=args) if self.comm is None else lammps.lammps(comm=self.comm, cmdargs=args)
        data = None
        if self.rank == 0:  # read_data reads on rank 0 only and sends the atoms on
            self._tmp = tempfile.mkdtemp(prefix="bdcouple-lammps-")
            data = f"{self._tmp}/beam.data"
            vol = 4.0 / 3.0 * np.pi * s.radius**3
            atom_type = np.where(b.clamped, CLAMPED, FREE)
            write_data(data, s.x, s.radius, self._mass_lmp / vol, atom_type, b.bonds.pairs,
                       margin=4.0 * float(s.radius.max()))
        if self.size > 1:
            data = self.comm.bcast(data, root=0)
        skin = float(np.mean(s.radius))
        breaks = contact = None
        if b.failure is not None:  # the criterion on the unweighted resultants: weighted as the stiffnesses
            self.strength_factor = self._strength_factor()
            breaks = self.strength_factor * break_coefficients(b.bonds, b.failure.strength, b.failure.mode,
                                                               self._w_bond_lmp)
            self._breaks = LammpsBreaks(b.bonds.pairs, s.n)
            self._energy_of = EnergyOfBonds(b.dyn.field, s.n)
        if b.contacts is not None:  # the built-in's Hertz law and skin (the same rebuild rule: skin / 2)
            mat = b.contacts.material
            contact, skin = (float(mat.E), float(mat.nu)), b.contacts.skin
            self._scratch = (np.zeros((s.n, 3)), np.zeros((s.n, 3)))
        # no contacts: the pair cutoff only sizes the (empty) neighbour lists; the ghosts must hold every bond
        self.lmp.commands_list(script(data, bond_coefficients(b.bonds, self._w_bond_lmp), self.dt, skin,
                                      pair_cutoff=0.1 * skin, comm_cutoff=1.5 * float(b.bonds.L0.max()) + skin,
                                      breaks=breaks, contact=contact))
        self.rows = LocalRows(self.lmp, s.n)
        self.rows.refresh()
        self._set_state()
        self.lmp.set_fix_external_callback("bdc_ext", self._post_force)
        self._factor = self._load_factor(0.0)
        self.lmp.command("run 0 post no")  # forces at t = 0 with the loads at t = 0
        self.rows.refresh()
        self._sync_breaks()
        if self.rank == 0:
            log.info("lammps: %d atoms, %d bond types, %d rank(s), set up in %.2f s", s.n, b.bonds.m, self.size,
                     time.perf_counter() - t0)

    def _strength_factor(self) -> float:
        """kappa, the factor on bpm/rotational's critical loads that gives the built-in engine's macroscopic
        strength (:mod:`dem_solver.lammps.strength`; cached, computed on rank 0 the first time)."""
        from dem_solver.lammps.strength import scene_strength_factor

        kappa = None
        if self.rank == 0:
            f = scene_strength_factor(self.scene)
            kappa = f.kappa
            log.info("lammps: breakage calibrated to the built-in strength: kappa = %.4f (macroscopic peak per "
                     "unit micro strength %.4g built-in, %.4g LAMMPS before kappa)", f.kappa, f.c_builtin,
                     f.c_lammps)
        return float(self.comm.bcast(kappa, root=0) if self.size > 1 else kappa)

    def _set_state(self) -> None:
        """The exact masses and the initial velocities by atom id (the data file carries densities)."""
        s, r = self.beam.state, self.rows
        atoms = r.atoms
        r.array("rmass")[:] = self._mass_lmp[atoms]
        r.array("v")[:] = s.v[atoms]
        r.array("omega")[:] = s.w[atoms]

    def _post_force(self, caller, ntimestep, nlocal, tag, x, fext) -> None:
        """fix external: the end loads at the current time on this rank's loaded particles, their couples."""
        fext[:] = 0.0
        r = self.rows
        r.refresh_if(tag)  # a re-neighbouring inside the run may have moved atoms between ranks
        k = r.row[self.beam.loaded]
        on = k >= 0
        if self._factor == 0.0 or not on.any():
            return
        fext[k[on]] = self._factor * self._dir_lmp[on]
        if self._has_couple:
            torque = self.lmp.numpy.extract_atom("torque")
            torque[k[on]] += self._factor * self._couple_lmp[on]

    def predict(self, record: bool = False) -> np.ndarray:
        """One LAMMPS step to x_{n+1}; v* of the bridge particles (coupled) or all velocities (uncoupled)."""
        return self._order("predict", bool(record))

    def _do_predict(self, record: bool) -> np.ndarray | None:
        b, dt = self.beam, self.dt
        ld = b.loaded
        x_old = self._gather("x", ld)
        f_old = self._factor * self._dir_w
        if self._has_couple:  # the couples' work: the drift turns each particle by dt w_{n+1/2}
            w, t = self._gather("omega", ld), self._gather("torque", ld)
            if self.rank == 0:
                inertia = 0.4 * b.state.radius[ld] ** 2 * self._mass_lmp[ld]
                w_half = w + 0.5 * dt * t / inertia[:, None]
            c_old = self._factor * self._couple_w
        self.t += dt
        self.step += 1
        self._factor = self._load_factor(self.t)
        self.lmp.command("run 1 pre no post no")
        self.rows.refresh()
        self._sync_breaks()
        x_new = self._gather("x", ld)
        if self.rank == 0:
            self.external_work += float(0.5 * np.sum((f_old + self._factor * self._dir_w) * (x_new - x_old)))
            if self._has_couple:
                self.external_work += float(0.5 * np.sum((c_old + self._factor * self._couple_w) * dt * w_half))
        if b.coupled:
            return self._gather("v", b.bridge)
        return self._gather("v", np.arange(b.state.n))

    def _sync_breaks(self) -> None:
        """The bonds LAMMPS broke in the last run, booked as the built-in engine books its own (at time t, with
        their elastic energy at x_{n+1}); their pairs may touch from now on; a crack in a bridging zone is
        checked (rank 0 raises, as the built-in engine does)."""
        if self._breaks is None:
            return
        new = self._breaks.local_new(self.lmp, self.rows)
        if self.size > 1:
            new = np.unique(np.concatenate(self.comm.allgather(new)))
        if new.size == 0:
            return
        self._breaks.mark(new)
        b, s = self.beam, self.beam.state
        atoms = np.unique(b.bonds.pairs[new])
        x, q = self._gather("x", atoms), self._gather("quat", atoms)
        if self.rank != 0:
            return
        s.x[atoms], s.q[atoms] = x, q  # the state they broke at (a pull copies the rest when it is sampled)
        book(b.failure, new, self.t, self._energy_of(s.x, s.q, new))
        if b.contacts is not None:
            b.contacts.release(b.bonds.pairs[new])
        if b.coupled:
            b.t = self.t
            b._check_zone(new)

    def correct(self, g: np.ndarray | None) -> None:
        """v = v* + dt/2 g on the bridge particles, and m g into f for the next step's first half-kick."""
        if g is None or not self.beam.coupled:
            return
        self._order("correct", np.ascontiguousarray(g, float).reshape(-1, 3))

    def _do_correct(self, g: np.ndarray) -> None:
        r = self.rows
        k = r.row[self.beam.bridge]
        on = np.flatnonzero(k >= 0)  # this rank's bridge particles
        r.array("v")[k[on]] += 0.5 * self.dt * g[on]
        r.array("f")[k[on]] += r.array("rmass")[k[on], None] * g[on]

    # ------------------------------------------------------------------ restart
    def save_state(self) -> dict:
        """Everything the next steps depend on (checkpoint / restart, :class:`common.engine.Restartable`), at
        the end of a step, gathered to rank 0 by atom id: LAMMPS's positions, velocities, orientations
        (``quat``), spins (``omega``), and its forces and torques at x_n (the end loads and couples at t_n and
        the kept coupling acceleration m g included: the next first half-kick's); with bond failure also each
        atom's bond list as LAMMPS holds it (``num_bond``, ``bond_type``, ``bond_atom``, in its order, which the
        breaks have shuffled) and bpm/rotational's per-bond reference (its fix bond/history: r0 and the
        reference chord, stored per atom and bond slot); t (s), the step, the external work (J); the bonds
        LAMMPS broke as this engine tracks them; the built-in beam's own record (the failure history, the
        contacts' list the samples' contact energy comes from, a crack in a zone)."""
        return self._order("save")

    def _do_save(self, _=None) -> dict | None:
        names = _STATE + (_TOPOLOGY if self._breaks is not None else ())
        atoms = self._gather_atoms(names)
        if self.rank != 0:
            return None
        out = {"t": float(self.t), "step": int(self.step), "external_work": float(self.external_work),
               "ranks": int(self.size), "lammps": atoms, "beam": self.beam.save_state()}
        if self._breaks is not None:
            out["breaks"] = {"alive": self._breaks.alive.astype(np.uint8), "expected": self._breaks.expected.copy()}
        return out

    def load_state(self, state: dict) -> None:
        """Put back a :meth:`save_state` after ``start`` (which built LAMMPS from the scene as the run that saved
        it did: the same data file, so the same bond references at the set-up positions), on as many ranks or
        another number. The arrays are written by atom id; the atoms are then sent to the ranks their
        positions belong to (``displace_atoms ... move 0 0 0``: irregular migration), a ``run 0`` rebuilds the
        neighbour and bond lists (and bpm/rotational's bond references from the restored per-slot history)
        at the restored state, and the forces and torques it computed are replaced by the saved ones (they
        carry the loads and the kept m g)."""
        self._order("load", state)

    def _do_load(self, state: dict) -> None:
        if self.lmp is None:
            raise SolverError("dem lammps: load_state after start (the LAMMPS model is built there)")
        arrays = state["lammps"]
        n = self.beam.state.n
        if (self._breaks is None) != ("breaks" not in state) or any(np.shape(arrays[k])[:1] != (n,) for k in _STATE):
            raise ValueError(f"dem lammps: the state is not of this model ({n} atoms"
                             f"{', bond failure' if self._breaks is not None else ''})")
        self.t, self.step, self.external_work = float(state["t"]), int(state["step"]), float(state["external_work"])
        self._factor = self._load_factor(self.t)  # what the callback applies at t_n (the set-up run below)
        r = self.rows
        atoms = r.atoms
        for name in ("x", "v", "quat", "omega"):
            r.array(name)[:] = arrays[name][atoms]
        if self._breaks is not None:
            for name in _TOPOLOGY:
                if np.shape(arrays[name]) != (n,) + self._local(name).shape[1:]:
                    raise ValueError(f"dem lammps: state {name} has shape {np.shape(arrays[name])}")
                self._local(name)[:] = arrays[name][atoms]
            # the pairs a bond excludes from the contacts: the bonds left (fix update/special/bonds keeps the
            # special lists so, applying each break at the next re-neighbouring; its pending ones are applied here)
            nb = arrays["num_bond"][atoms]
            self._local("nspecial")[:] = nb[:, None]
            special = self._local("special")
            partners = arrays["bond_atom"][atoms]
            for k in range(special.shape[0]):
                special[k, :nb[k]] = partners[k, :nb[k]]
            self._breaks.alive[:] = np.asarray(state["breaks"]["alive"], bool)
            self._breaks.expected[:] = state["breaks"]["expected"]
        self.lmp.command("displace_atoms all move 0 0 0 units box")  # every atom to the rank its position is in
        self.lmp.command(f"reset_timestep {self.step}")
        self.lmp.command("run 0 post no")  # the lists at the restored state; forces replaced just below
        r.refresh()
        atoms = r.atoms
        for name in ("f", "torque"):
            r.array(name)[:] = arrays[name][atoms]
        if self._breaks is not None:  # no bond breaks at a state the saving run had already evaluated
            new = self._breaks.local_new(self.lmp, r)
            if self.size > 1:
                new = np.unique(np.concatenate(self.comm.allgather(new)))
            if new.size:
                raise SolverError(f"dem lammps: {new.size} bond(s) broke again at the restored state (bond "
                                  f"{int(new[0])}): the checkpoint is not this model's")
        if self.rank == 0:
            self.beam.load_state(state["beam"])
        self._pulled = -1

    def _local(self, name: str) -> np.ndarray:
        """This rank's rows of a per-atom array, the bond and special lists included (a view into LAMMPS)."""
        nlocal = self.rows.nlocal
        if name == "num_bond":
            return self.lmp.numpy.extract_atom(name, nelem=nlocal, dim=1)
        if name in ("bond_type", "bond_atom"):
            return self.lmp.numpy.extract_atom(name, nelem=nlocal, dim=int(self.lmp.extract_setting("bond_per_atom")))
        if name == "nspecial":
            return self.lmp.numpy.extract_atom(name, nelem=nlocal, dim=3)
        if name == "special":
            return self.lmp.numpy.extract_atom(name, nelem=nlocal, dim=int(self.lmp.extract_setting("maxspecial")))
        return self.rows.array(name)

    def _gather_atoms(self, names) -> dict | None:
        """Per-atom arrays (:meth:`_local`) of every atom by built-in index, on rank 0 (None on the others)."""
        mine = (self.rows.atoms.copy(), [np.array(self._local(name)) for name in names])
        parts = [mine] if self.size == 1 else self.comm.gather(mine, root=0)
        if self.rank != 0:
            return None
        n = self.beam.state.n
        out = {}
        for k, name in enumerate(names):
            first = parts[0][1][k]
            a = np.zeros((n,) + first.shape[1:], first.dtype)
            seen = np.zeros(n, bool)
            for atoms, values in parts:
                a[atoms] = values[k]
                seen[atoms] = True
            if not seen.all():
                raise SolverError(f"dem lammps: {int((~seen).sum())} atom(s) on no rank")
            out[name] = a
        return out

    # ------------------------------------------------------------------ results
    def _pull(self) -> None:
        """Copy LAMMPS's state into the Beam3D by atom id (once per step), with the time and the work."""
        if self._pulled == self.step:
            return
        if self.lmp is not None:
            self._order("pull")
        b = self.beam
        b.t, b.step, b.external_work = self.t, self.step, self.external_work
        self._pulled = self.step

    def _do_pull(self, _=None) -> None:
        s, r = self.beam.state, self.rows
        mine = (r.atoms, r.array("x"), r.array("v"), r.array("quat"), r.array("omega"))
        parts = [mine] if self.size == 1 else self.comm.gather(tuple(np.array(a) for a in mine), root=0)
        if self.rank == 0:
            for atoms, x, v, q, w in parts:
                s.x[atoms], s.v[atoms], s.q[atoms], s.w[atoms] = x, v, q, w
            if self.beam.contacts is not None:  # the samples' contact energy and count, at this state
                self.beam.contacts.add_forces(s.x, s.v, s.w, *self._scratch, 0.0)

    def sample(self) -> dict:
        self._pull()
        return self.beam.sample()

    def fields(self) -> dict:
        self._pull()
        return self.beam.fields()

    def field_positions(self) -> np.ndarray:
        return self.beam.field_positions()

    def statics(self) -> dict:
        return self.beam.statics()

    def close(self) -> None:
        """Release LAMMPS and its files (the engine cannot step afterwards); rank 0 releases the other ranks."""
        if self.lmp is not None:
            if self.size > 1 and self.rank == 0:
                self.comm.bcast(("stop", None), root=0)
            self.lmp.close()
            self.lmp = None
        if self._tmp is not None and not self.keep_files:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def build_lammps_beam(scene, progress: bool = False, comm=None) -> LammpsBeam:
    """The scene's beam as the built-in engine builds it, stepped by LAMMPS."""
    return LammpsBeam(build_beam(scene, progress=progress), comm=comm)
