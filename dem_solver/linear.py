"""Linear analysis of a bonded DEM beam: static solves and natural frequencies, no time stepping.

The bond network linearised about the packed state (:func:`dem_solver.bonds.assemble_stiffness`,
6 dofs per particle) with the clamped particles removed gives

- the static response to the scene's end load per unit magnitude (sparse LU,
  :func:`static_response`), and from a unit axial end force the
  effective clamp plane, the axial modulus of the beam's middle and the extra compliance of the
  loaded end (:func:`axial_profile`);
- the lowest natural frequencies (shift-invert Lanczos at 0 with the lumped mass, as the
  CNEM's :mod:`cnem_solver.eigen`), each with its effective-mass fraction along x, y, z and in
  rotation about x, so the longitudinal, bending and torsion modes can be told apart
  (:func:`modes`).

These are what a time-domain run measures after several periods, in seconds; the tests check
one against the other.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from dem_solver.bonds import assemble_stiffness
from dem_solver.integrator import generalized_mass


@dataclass
class LinearBeam:
    """K and M of a beam's free dofs, in a nested-dissection order, and one factorisation of K.

    ``order`` the free dofs' indices in the (6 n,) vectors, ``K`` (csc) and ``M`` (diagonal) in that
    order. K is factorised once, Jacobi-scaled (translations and rotations have stiffnesses ~R^2
    apart) with diagonal pivots (SPD) in the geometric nested-dissection order of the calibration
    (:func:`dem_solver.calibration.nested_dissection`); the static solves and the shift-invert
    eigen-solves at sigma = 0 all reuse it."""

    K: sp.csc_matrix
    M: np.ndarray
    order: np.ndarray
    n: int
    _lu: object = None
    _d: np.ndarray | None = None

    def _solve_free(self, b: np.ndarray) -> np.ndarray:
        if self._lu is None:
            d = 1.0 / np.sqrt(self.K.diagonal())
            A = sp.csc_matrix(sp.diags(d) @ self.K @ sp.diags(d))
            self._lu = spla.splu(A, permc_spec="NATURAL", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
            self._d = d
        return self._d * self._lu.solve(self._d * b)

    def solve(self, f: np.ndarray) -> np.ndarray:
        """Static displacement (6 n,) (u (3), phi (3) per particle) under the load f (6 n,)."""
        u = np.zeros(6 * self.n)
        u[self.order] = self._solve_free(np.asarray(f, float)[self.order])
        return u


def linearise(beam) -> LinearBeam:
    """The linearised stiffness and lumped mass of a :class:`dem_solver.beam3d.Beam3D`'s free dofs."""
    from dem_solver.calibration import nested_dissection
    s = beam.state
    free = np.repeat(~beam.clamped, 6)
    nd = nested_dissection(beam.x0, beam.bonds.pairs)
    dofs = (6 * nd[:, None] + np.arange(6)).reshape(-1)
    order = dofs[free[dofs]]
    K = assemble_stiffness(beam.bonds, beam.x0, s.n).tocsr()
    return LinearBeam(K=K[order][:, order].tocsc(), M=generalized_mass(s)[order], order=order, n=s.n)


def _arm(beam) -> np.ndarray:
    """(k, 3) offsets (L - x_i) e_x from the loaded particles' centres to their face points."""
    arm = np.zeros((beam.loaded.size, 3))
    arm[:, 0] = beam.scene.geometry.length - beam.x0[beam.loaded, 0]
    return arm


def _face_load(beam, share: np.ndarray) -> np.ndarray:
    """Forces ``share`` (k, 3) on the loaded particles acting at their face points: the forces plus
    the couples (L - x_i) e_x x f_i, as the beam applies its load, (6 n,)."""
    f = np.zeros((beam.state.n, 6))
    f[beam.loaded, :3] = share
    f[beam.loaded, 3:] = np.cross(_arm(beam), share)
    return f.reshape(-1)


def end_load(beam, direction: int) -> np.ndarray:
    """Unit force along axis ``direction`` (0: x, 1: y) on the loaded particles at their face points,
    statically equivalent to a traction (no moment about the axis: :mod:`common.numerics.loads`), (6 n,)."""
    from common.numerics.loads import end_load_shares
    kind = {0: "step", 1: "transverse"}[direction]
    share = end_load_shares(kind, beam.x0[beam.loaded, 1:], np.ones(beam.loaded.size), centroid=(0.0, 0.0))
    return _face_load(beam, share)


def face_response(beam, u: np.ndarray) -> dict:
    """The beam's free-end probe for a small static displacement u (6 n,): the face points' mean
    ``displacement`` (3,) m and mean ``rotation`` about x (rad), as Beam3D.free_end_response."""
    from common.numerics.sampling import section_rotation
    idx = beam.loaded
    d = u.reshape(-1, 6)[idx, :3] + np.cross(u.reshape(-1, 6)[idx, 3:], _arm(beam))
    return {"displacement": d.mean(axis=0), "rotation": section_rotation(beam.x0[idx], d)}


def static_response(beam, lin: LinearBeam | None = None) -> float:
    """The free-end response along the scene's load (m or rad) per unit load magnitude: the beam's
    own load shares (``load_dir``) at the face points, applied statically."""
    from common.numerics.beam_theory import response_along_load
    lin = lin or linearise(beam)
    r = face_response(beam, lin.solve(_face_load(beam, beam.load_dir)))
    return float(response_along_load(beam.scene.load.kind, r["displacement"][None, :], np.array([r["rotation"]]))[0])


def axial_profile(beam, lin: LinearBeam | None = None, window=(0.1, 0.9)) -> dict:
    """Static response to a unit axial end force.

    ``u_end`` (m/N) the face's mean axial displacement; the particles' axial displacements in the
    middle ``window`` (fractions of L) fitted by u = s (x - x_clamp): ``x_clamp`` (m) the effective
    clamp plane (0 for a bar clamped at its face), ``E_axial`` = 1 / (A s) (Pa); and ``end`` =
    u_end / (s (L - x_clamp)) - 1, the loaded end's compliance beyond the bar's (a fraction)."""
    lin = lin or linearise(beam)
    g = beam.scene.geometry
    u = lin.solve(end_load(beam, 0))
    x = beam.x0[:, 0]
    sel = (x > window[0] * g.length) & (x < window[1] * g.length) & ~beam.clamped
    slope, icpt = np.polyfit(x[sel], u.reshape(-1, 6)[sel, 0], 1)
    x_clamp = -icpt / slope
    u_end = float(face_response(beam, u)["displacement"][0])
    return {"u_end": u_end, "x_clamp": float(x_clamp), "E_axial": float(1.0 / (math.pi * g.diameter**2 / 4 * slope)),
            "end": float(u_end / (slope * (g.length - x_clamp)) - 1.0)}


def modes(beam, k: int = 12, lin: LinearBeam | None = None) -> list[dict]:
    """The k lowest natural frequencies (Hz), ascending, each with ``participation``: the
    effective-mass fractions (x, y, z, rotation about x) of the mode, (4,), each in [0, 1]."""
    lin = lin or linearise(beam)
    nf = lin.order.size
    k = min(k, nf - 2)
    op = spla.LinearOperator((nf, nf), matvec=lin._solve_free, dtype=float)
    lam, vec = spla.eigsh(lin.K, k=k, M=sp.diags(lin.M).tocsc(), sigma=0.0, which="LM", OPinv=op,
                          v0=np.random.default_rng(12345).standard_normal(nf))
    # rigid-body influence vectors over the free dofs: translations, and the rotation about x
    # (v = e_x x r for the translation dofs plus a unit phi_x)
    x = beam.x0
    r = np.zeros((4, beam.state.n, 6))
    for a in range(3):
        r[a, :, a] = 1.0
    r[3, :, 1], r[3, :, 2], r[3, :, 3] = -x[:, 2], x[:, 1], 1.0
    r = r.reshape(4, -1)[:, lin.order]
    total = np.array([ri @ (lin.M * ri) for ri in r])
    out = []
    for j in np.argsort(lam):
        v = vec[:, j]
        part = np.array([(v @ (lin.M * ri)) ** 2 for ri in r]) / (v @ (lin.M * v)) / total
        out.append({"f": float(math.sqrt(max(lam[j], 0.0)) / (2.0 * math.pi)), "participation": part})
    return out


def fundamental(beam, kind: str, f_guess: float, lin: LinearBeam | None = None) -> float:
    """The frequency (Hz) of the lowest mode the ``kind`` load excites most: axial (``step``,
    ``velocity``), y-bending (``transverse``) or torsion (``torque``). The lowest modes are
    computed until they pass 1.5 f_guess (f_guess: the theory's f0)."""
    col = {"step": 0, "velocity": 0, "transverse": 1, "torque": 3}[kind]
    lin = lin or linearise(beam)
    k = 12
    while True:
        ms = modes(beam, k=k, lin=lin)
        if ms[-1]["f"] > 1.5 * f_guess or k >= lin.order.size - 2:
            break
        k *= 2
    return max(ms, key=lambda m: m["participation"][col])["f"]
