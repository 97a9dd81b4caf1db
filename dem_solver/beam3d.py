"""The 3D DEM beam as a participant engine: packed spheres, beam bonds, loads and probes.

A cylinder along x in [0, L] is packed by the cooker, near-touching pairs are
bonded, the particle density is chosen so that the total mass is
rho_macro * V (paper: the packing is ~63 % compact). The ``left`` end clamps
the particles within one mean diameter of x = 0; loads are spread over the
particles within one mean diameter of x = L, ramped over ``load.rise_time``:

- ``step``: axial force F (x), equal shares;
- ``transverse``: force F along y, equal shares;
- ``torque``: torque T about x as tangential forces f_i = T (e_x x r_i) / sum |r_i|^2
  (r_i the particle's offset from the axis), so that sum r_i x f_i = T e_x;
- ``velocity``: a uniform initial axial velocity, no load.

Probes: the paper's check points as the mean axial velocity/displacement of the
particles in a slab one mean diameter thick at x; the free end's mean
displacement along the load and its mean rotation about x.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from common.errors import SceneError
from common.io.scene import Scene
from common.numerics.beam_theory import beam_theory
from dem_solver import integrator as vv
from dem_solver.state import BondSet, ParticleState

log = logging.getLogger(__name__)


def theory(scene: Scene) -> dict:
    """Static free-end response and first frequency of the scene's fixed-free beam (VALIDATION.md)."""
    g, m, ld = scene.geometry, scene.material, scene.load
    return beam_theory(ld.kind, ld.magnitude, g.length, g.diameter, m.E, m.nu, m.rho)


@dataclass
class Beam3D:
    """A 3D DEM beam participant (uncoupled for now: ``bridge_description`` refuses)."""

    role: str
    scene: Scene
    state: ParticleState
    bonds: BondSet
    clamped: np.ndarray  # bool (n,)
    loaded: np.ndarray  # int indices of the free-end face
    load_dir: np.ndarray  # (k, 3) unit load share per loaded particle (force per unit magnitude)
    checkpoints: list  # (name, slab mask, x)
    x0: np.ndarray  # reference positions (n, 3)
    dyn: vv.Dynamics | None = None
    dt: float = 0.0
    t: float = 0.0
    step: int = 0
    external_work: float = 0.0

    # ------------------------------------------------------------------ engine protocol
    @property
    def n_dofs(self) -> int:
        return self.state.n

    def _load_factor(self, t: float) -> float:
        ld = self.scene.load
        if ld.kind not in ("step", "transverse", "torque"):
            return 0.0
        return ld.magnitude * (1.0 if ld.rise_time <= 0 else min(t / ld.rise_time, 1.0))

    def _f_ext(self, t: float) -> np.ndarray:
        f = np.zeros((self.state.n, 3))
        f[self.loaded] = self._load_factor(t) * self.load_dir
        return f

    def critical_dt(self) -> float:
        """2 / omega_max with rotations, of the unclamped beam (clamping only raises it), s."""
        return float(vv.critical_time_step(self.state, self.bonds, method="lanczos"))

    def energy_scale(self) -> float:
        th = theory(self.scene)
        e0 = self.state.kinetic_energy()
        if th["u_mean"] is not None:
            e0 += abs(self.scene.load.magnitude * th["u_mean"]) * 2.0
        return float(e0)

    def bridge_description(self) -> dict:
        raise SceneError("model", self.scene.model, "dem: the 3D coupling is not built yet")

    def start(self, dt: float) -> None:
        self.dt = float(dt)
        self.state.v[self.clamped] = 0.0
        self.state.w[self.clamped] = 0.0
        self.dyn = vv.init(self.state, self.bonds, f_ext=self._f_ext(0.0), fixed=self.clamped)

    def predict(self) -> np.ndarray:
        x_old = self.state.x.copy()
        f_old = self.dyn.f_ext
        self.t += self.dt
        self.step += 1
        self.dyn.f_ext = self._f_ext(self.t)
        v = vv.predict(self.state, self.dyn, self.dt)
        du = self.state.x - x_old
        self.external_work += float(0.5 * np.sum((f_old + self.dyn.f_ext) * du))
        return v

    def correct(self, g: np.ndarray | None) -> None:
        vv.correct(self.state, self.dyn, self.dt, None if g is None else g)

    # ------------------------------------------------------------------ diagnostics
    def free_end_response(self) -> dict:
        u = self.state.x[self.loaded] - self.x0[self.loaded]
        r = self.x0[self.loaded] - np.array([0.0, 0.0, 0.0])
        r[:, 0] = 0.0
        r2 = np.sum(r * r, axis=1)
        rot = np.cross(r, u)[:, 0] / np.where(r2 > 0, r2, np.inf)
        return {"free_end/displacement": u.mean(axis=0), "free_end/rotation": float(rot.mean())}

    def sample(self) -> dict:
        s = self.state
        ke = s.kinetic_energy()
        ie = self.dyn.elastic_energy(s) if self.dyn is not None else 0.0
        u = s.x - self.x0
        vel = np.array([s.v[m, 0].mean() for _, m, _ in self.checkpoints])
        disp = np.array([u[m, 0].mean() for _, m, _ in self.checkpoints])
        out = {"time": self.t, "step": self.step, "energy/kinetic": float(ke), "energy/internal": ie,
               "energy/external_work": self.external_work, "energy/pure": float(ke + ie), "energy/overlap": 0.0,
               "checkpoints/velocity": vel, "checkpoints/displacement": disp}
        out.update(self.free_end_response())
        return out

    def field_positions(self) -> np.ndarray:
        return self.x0

    def fields(self) -> dict:
        return {"fields/time": self.t, "fields/u": (self.state.x - self.x0).copy(), "fields/v": self.state.v.copy()}


def build_beam(scene: Scene, progress: bool = False) -> Beam3D:
    """Pack, bond and load the scene's cylinder."""
    from dem_solver.geometry import Cylinder
    from dem_solver.packing import pack

    g, mat, dem = scene.geometry, scene.material, scene.dem
    L, D = g.length, g.diameter
    domain = Cylinder(length=L, diameter=D)
    pk = pack(domain, mean_radius=dem.mean_radius, dispersion=dem.dispersion, seed=dem.seed,
              bond_gap=dem.bond_gap, progress=progress)
    x, radius, pairs = np.asarray(pk.positions, float), np.asarray(pk.radii, float), np.asarray(pk.bond_pairs, np.int64)
    # rattlers (no bond) would float free in a bonded DEM: drop them (~0.4 % of a packing)
    keep = np.bincount(pairs.ravel(), minlength=x.shape[0]) > 0
    if not keep.all():
        new_index = np.cumsum(keep) - 1
        x, radius, pairs = x[keep], radius[keep], new_index[pairs]
        log.info("dropped %d unbonded particles", int((~keep).sum()))
    volume = math.pi * D**2 / 4 * L
    density = mat.rho * volume / float(np.sum(4.0 / 3.0 * math.pi * radius**3))
    state = ParticleState.from_spheres(x, radius, density)
    bonds = BondSet.from_positions(x, radius, pairs, dem.E_mu, dem.r_mu, dem.nu_mu)
    layer = 2.0 * dem.mean_radius
    clamped = np.zeros(state.n, bool)
    if "left" in scene.bc.clamped:
        clamped |= x[:, 0] < layer
    if "right" in scene.bc.clamped:
        clamped |= x[:, 0] > L - layer
    loaded = np.flatnonzero(x[:, 0] > L - layer)
    if loaded.size == 0:
        raise SceneError("dem.mean_radius", dem.mean_radius, "small enough that particles lie at the free end")
    ld = scene.load
    share = np.zeros((loaded.size, 3))
    if ld.kind == "step":
        share[:, 0] = 1.0 / loaded.size
    elif ld.kind == "transverse":
        share[:, 1] = 1.0 / loaded.size
    elif ld.kind == "torque":
        r = x[loaded].copy()
        r[:, 0] = 0.0
        share = np.cross(np.array([1.0, 0.0, 0.0]), r) / np.sum(r * r)
    if ld.kind == "velocity":
        state.v[:, 0] = ld.magnitude
    cps = []
    specified = [(c.name, c.model, c.x) for c in scene.outputs.checkpoints] or [
        ("CnemCheckPoint", "cnem", 0.25 * L), ("OverlapCnemCheckPoint", "cnem", 0.5 * L),
        ("OverlapDemCheckPoint", "dem", 0.5 * L), ("DemCheckPoint", "dem", 0.75 * L)]
    for name, _model, xc in specified:
        slab = np.abs(x[:, 0] - xc) < dem.mean_radius
        if slab.any():
            cps.append((name, slab, float(xc)))
    log.info("beam: %d particles, %d bonds (coordination %.2f), compactness %.3f, %d clamped, %d loaded",
             state.n, bonds.m, 2 * bonds.m / state.n, float(np.sum(4 / 3 * math.pi * radius**3)) / volume,
             int(clamped.sum()), loaded.size)
    return Beam3D(role="dem", scene=scene, state=state, bonds=bonds, clamped=clamped, loaded=loaded,
                  load_dir=share, checkpoints=cps, x0=x.copy())
