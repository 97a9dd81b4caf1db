"""Corotational Euler-Bernoulli beam bonds between spheres: forces, torques, energy, stiffness.

The cohesive beam model of André, Iordanoff, Charles & Néauport, "Discrete
element method to simulate continuous material by using the cohesive beam
model", CMAME 213-216 (2012) (docs/physics.md section 1). A bond (i, j) is
a beam between the two sphere centres, clamped in both spheres. Its
deformation is measured in the corotational frame of the chord:

* chord ``r = x_j - x_i``, current length ``L = |r|``, axis ``e = r / L``;
* current end directions ``d_k = R(q_k) d0_k`` (k = i, j; both d0 point from
  i to j, see :mod:`dem_solver.state`);
* end bending rotations relative to the chord, as rotation vectors normal to
  e: ``th_k = atan2(|e x d_k|, e . d_k) (e x d_k) / |e x d_k|``
  (the rotation taking e onto d_k);
* twist ``psi = atan2(e . (p_i x p_j), p_i . p_j)`` with ``p_k`` the marker
  ``R(q_k) m0_k`` projected on the plane normal to e (the rotation of end j
  relative to end i about the chord).

Resultants (the Euler-Bernoulli 12-dof beam with the chord as local x axis,
so the transverse end displacements are zero; the forms of docs/physics.md
section 1 for André et al. 2012, whose full text was not available to check
them: they are verified here against Euler-Bernoulli theory instead - the
linearisation is the standard 12-dof beam stiffness and a clamped pair
reproduces the cantilever tip deflection and rotation), with w the per-bond
weight (1 normally; the bridging-domain weight alpha at the bond midpoint in
the coupled zone)::

    F_j = w [ -EA (L - L0)/L0 e + 6 EI/L^2 (th_i + th_j) x e ]      F_i = -F_j
    T_i = w [ -2 EI/L (2 th_i + th_j) + GJ/L psi e ]
    T_j = w [ -2 EI/L (th_i + 2 th_j) - GJ/L psi e ]

(forces on the particle centres, N; torques on the particles, N m, world
frame). By construction ``T_i + T_j + r x F_j = 0`` (moment balance, since
th_k is normal to e) and ``F_i = -F_j``; a rigid motion of the pair leaves
th_k, psi and L unchanged, hence gives zero force and torque.

Elastic energy (the small-strain quadratic form; its gradient equals the
resultants above up to terms O(strain) relative to them - the L-dependence
of EI/L and GJ/L, the marker projection - measured 0.5 x strain; so the
resultants are conservative to first order, which is what the energy
checks need)::

    U = w [ EA (L - L0)^2 / (2 L0) + 2 EI/L (|th_i|^2 + th_i . th_j + |th_j|^2)
            + GJ psi^2 / (2 L) ]

Kernels (numba, arrays and scalars only) and a plain-Python reference of the
same formulas (:func:`bond_forces_reference`, :func:`bond_energy_reference`)
for the tests. :func:`compute_bond_forces` is the checked wrapper.
"""
from __future__ import annotations

import logging
import math

import numba
import numpy as np
import scipy.sparse as sp

from dem_solver.state import BondSet, ParticleState, quat_rotate

log = logging.getLogger(__name__)

_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


# ---------------------------------------------------------------------- per-bond maths (numba)
@numba.njit(inline="always", **_JIT)
def _qrot(q, k, a0, a1, a2):
    """R(q[k]) a, for q (n, 4) (w, x, y, z)."""
    w = q[k, 0]
    ux = q[k, 1]
    uy = q[k, 2]
    uz = q[k, 3]
    tx = 2.0 * (uy * a2 - uz * a1)
    ty = 2.0 * (uz * a0 - ux * a2)
    tz = 2.0 * (ux * a1 - uy * a0)
    return (a0 + w * tx + (uy * tz - uz * ty),
            a1 + w * ty + (uz * tx - ux * tz),
            a2 + w * tz + (ux * ty - uy * tx))


@numba.njit(inline="always", **_JIT)
def _end_rotation(ex, ey, ez, dx, dy, dz):
    """Rotation vector taking the unit chord e onto the unit end direction d."""
    cx = ey * dz - ez * dy
    cy = ez * dx - ex * dz
    cz = ex * dy - ey * dx
    s = math.sqrt(cx * cx + cy * cy + cz * cz)
    co = ex * dx + ey * dy + ez * dz
    if s > 1e-8:
        fac = math.atan2(s, co) / s
    else:
        # atan2(s, co)/s = 1 + s^2/6 + O(s^4) for co > 0 (relative error < 1e-32 here)
        fac = 1.0 + s * s / 6.0
    return cx * fac, cy * fac, cz * fac


@numba.njit(inline="always", **_JIT)
def _bond_kinematics(b, x, q, pairs, d0_i, d0_j, m0_i, m0_j):
    """Chord length and axis, end rotations th_i, th_j and twist psi of bond b."""
    i = pairs[b, 0]
    j = pairs[b, 1]
    rx = x[j, 0] - x[i, 0]
    ry = x[j, 1] - x[i, 1]
    rz = x[j, 2] - x[i, 2]
    L = math.sqrt(rx * rx + ry * ry + rz * rz)
    ex = rx / L
    ey = ry / L
    ez = rz / L
    dix, diy, diz = _qrot(q, i, d0_i[b, 0], d0_i[b, 1], d0_i[b, 2])
    djx, djy, djz = _qrot(q, j, d0_j[b, 0], d0_j[b, 1], d0_j[b, 2])
    t1x, t1y, t1z = _end_rotation(ex, ey, ez, dix, diy, diz)
    t2x, t2y, t2z = _end_rotation(ex, ey, ez, djx, djy, djz)
    mix, miy, miz = _qrot(q, i, m0_i[b, 0], m0_i[b, 1], m0_i[b, 2])
    mjx, mjy, mjz = _qrot(q, j, m0_j[b, 0], m0_j[b, 1], m0_j[b, 2])
    a = mix * ex + miy * ey + miz * ez
    pix = mix - a * ex
    piy = miy - a * ey
    piz = miz - a * ez
    a = mjx * ex + mjy * ey + mjz * ez
    pjx = mjx - a * ex
    pjy = mjy - a * ey
    pjz = mjz - a * ez
    cx = piy * pjz - piz * pjy
    cy = piz * pjx - pix * pjz
    cz = pix * pjy - piy * pjx
    psi = math.atan2(ex * cx + ey * cy + ez * cz, pix * pjx + piy * pjy + piz * pjz)
    return i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi


@numba.njit(inline="always", **_JIT)
def _bond_resultants(b, x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight):
    """(i, j, F_j, T_i, T_j) of bond b; F_i = -F_j."""
    i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi = _bond_kinematics(
        b, x, q, pairs, d0_i, d0_j, m0_i, m0_j)
    return _resultants(b, i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, weight)


@numba.njit(inline="always", **_JIT)
def _energy(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, weight):
    """Weighted elastic energy of bond b from its kinematics, J (the quadratic form of the module docstring)."""
    dl = L - L0[b]
    ub = 0.5 * EA[b] * dl * dl / L0[b]
    ub += 2.0 * EI[b] / L * (t1x * t1x + t1y * t1y + t1z * t1z + t1x * t2x + t1y * t2y + t1z * t2z
                             + t2x * t2x + t2y * t2y + t2z * t2z)
    ub += 0.5 * GJ[b] * psi * psi / L
    return weight[b] * ub


@numba.njit(inline="always", **_JIT)
def _resultants(b, i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, weight):
    """(i, j, F_j, T_i, T_j) of bond b from its kinematics."""
    fa = EA[b] * (L - L0[b]) / L0[b]
    kb = 2.0 * EI[b] / L
    return _resultants_of(i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi, fa, kb, EI[b], GJ[b], weight[b])


@numba.njit(inline="always", **_JIT)
def _resultants_of(i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi, fa, kb, EIb, GJb, wb):
    """:func:`_resultants` from the bond's axial force fa = EA (L - L0) / L0 and kb = 2 EI / L, which a
    caller that needs them too (the failure check) computes once; EIb, GJb, wb the bond's EI, GJ, weight."""
    ks = 6.0 * EIb / (L * L)
    sx = t1x + t2x
    sy = t1y + t2y
    sz = t1z + t2z
    # F_j = -fa e + ks (th1 + th2) x e
    fx = wb * (-fa * ex + ks * (sy * ez - sz * ey))
    fy = wb * (-fa * ey + ks * (sz * ex - sx * ez))
    fz = wb * (-fa * ez + ks * (sx * ey - sy * ex))
    mt = GJb * psi / L
    tix = wb * (-kb * (2.0 * t1x + t2x) + mt * ex)
    tiy = wb * (-kb * (2.0 * t1y + t2y) + mt * ey)
    tiz = wb * (-kb * (2.0 * t1z + t2z) + mt * ez)
    tjx = wb * (-kb * (t1x + 2.0 * t2x) - mt * ex)
    tjy = wb * (-kb * (t1y + 2.0 * t2y) - mt * ey)
    tjz = wb * (-kb * (t1z + 2.0 * t2z) - mt * ez)
    return i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz


# ---------------------------------------------------------------------- kernels
@numba.njit(inline="always", **_JIT)
def _add_bond(f_out, t_out, i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz):
    """Accumulate one bond's resultants: F_j on j, -F_j on i, T_i on i, T_j on j."""
    f_out[j, 0] += fx
    f_out[j, 1] += fy
    f_out[j, 2] += fz
    f_out[i, 0] -= fx
    f_out[i, 1] -= fy
    f_out[i, 2] -= fz
    t_out[i, 0] += tix
    t_out[i, 1] += tiy
    t_out[i, 2] += tiz
    t_out[j, 0] += tjx
    t_out[j, 1] += tjy
    t_out[j, 2] += tjz


@numba.njit(**_JIT)
def bond_forces(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight, f_out, t_out):
    """Bond forces and torques on the particles (serial kernel; overwrites f_out, t_out).

    Parameters
    ----------
    x : (n, 3) centres, m;  q : (n, 4) unit quaternions (w, x, y, z)
    pairs : (m, 2) int64;  L0 : (m,) m
    d0_i, d0_j, m0_i, m0_j : (m, 3) body-frame bond directions (i -> j) and markers
    EA (N), EI (N m^2), GJ (N m^2), weight (-) : (m,)
    f_out, t_out : (n, 3) outputs, N and N m (zeroed, then accumulated)
    """
    f_out[:, :] = 0.0
    t_out[:, :] = 0.0
    for b in range(pairs.shape[0]):
        i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz = _bond_resultants(
            b, x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight)
        _add_bond(f_out, t_out, i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz)


@numba.njit(**_JIT)
def bond_forces_subset(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight, idx, f_out, t_out):
    """Add the forces and torques of the bonds ``idx`` (int64, increasing) to f_out, t_out (n, 3).

    The serial kernel over a subset, accumulating (no zeroing): two calls over a
    partition of the bonds give :func:`bond_forces` up to the summation order,
    and exactly for a particle whose bonds all lie in one part (the split step
    of :func:`dem_solver.integrator.predict_begin`).
    """
    for k in range(idx.shape[0]):
        b = idx[k]
        i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz = _bond_resultants(
            b, x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight)
        _add_bond(f_out, t_out, i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz)


@numba.njit(**_JIT)
def bond_forces_energy_subset(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight, idx, f_out, t_out,
                              u_out):
    """:func:`bond_forces_subset` that also writes each bond's energy to u_out[b] (b in idx): one
    kinematics pass where forces then :func:`bond_energy` take two (a recorded step's energies)."""
    for k in range(idx.shape[0]):
        b = idx[k]
        i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi = _bond_kinematics(
            b, x, q, pairs, d0_i, d0_j, m0_i, m0_j)
        u_out[b] = _energy(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, weight)
        i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz = _resultants(
            b, i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, weight)
        _add_bond(f_out, t_out, i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz)


@numba.njit(**_JIT)
def bond_forces_range(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight, b0, b1, f_out, t_out):
    """:func:`bond_forces_subset` over the bonds b0 <= b < b1 (0 <= b0 <= b1 <= m): the split step's two
    parts when the bonds of the bridge particles are stored first.

    The bond index is unsigned, so the per-bond array reads carry no negative-index wrap-around
    and the two ranges cost what :func:`bond_forces` over all bonds does (docs/studies.md section 7).
    The bounds are not checked here: :meth:`BondForceField.add_forces` does."""
    lo = numba.uint64(b0)
    for k in range(b1 - b0):
        b = lo + numba.uint64(k)
        i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz = _bond_resultants(
            b, x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight)
        _add_bond(f_out, t_out, i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz)


def as_range(idx: np.ndarray) -> np.ndarray | range:
    """``idx`` (int64, increasing) as a ``range`` when it is contiguous (for :func:`bond_forces_range`),
    else unchanged."""
    if idx.size and idx[-1] - idx[0] == idx.size - 1:
        return range(int(idx[0]), int(idx[-1]) + 1)
    return idx


def bonds_touching(pairs: np.ndarray, particles: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Partition the bonds: (those with an end among ``particles``, the rest), int64 increasing each."""
    mark = np.zeros(n, bool)
    mark[np.asarray(particles, dtype=np.int64)] = True
    pairs = np.asarray(pairs, dtype=np.int64)
    touch = mark[pairs[:, 0]] | mark[pairs[:, 1]] if pairs.size else np.zeros(0, bool)
    return np.flatnonzero(touch).astype(np.int64), np.flatnonzero(~touch).astype(np.int64)


@numba.njit(parallel=True, **_JIT)
def bond_resultants(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight, fb_out, tb_out):
    """Per-bond resultants, parallel over bonds: fb_out (m, 3) = F_j (N), tb_out (m, 2, 3) = (T_i, T_j) (N m)."""
    for b in numba.prange(pairs.shape[0]):
        i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz = _bond_resultants(
            b, x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight)
        fb_out[b, 0] = fx
        fb_out[b, 1] = fy
        fb_out[b, 2] = fz
        tb_out[b, 0, 0] = tix
        tb_out[b, 0, 1] = tiy
        tb_out[b, 0, 2] = tiz
        tb_out[b, 1, 0] = tjx
        tb_out[b, 1, 1] = tjy
        tb_out[b, 1, 2] = tjz


@numba.njit(parallel=True, **_JIT)
def scatter_resultants(inc_ptr, inc_bond, inc_side, fb, tb, f_out, t_out):
    """Race-free gather of per-bond resultants onto particles, parallel over particles.

    ``inc_ptr`` (n+1,), ``inc_bond``, ``inc_side`` (2m,) are the CSR particle -> bond
    incidence (:func:`incidence`); side 0 is end i (gets -F_j, T_i), side 1 end j.
    Overwrites f_out, t_out (n, 3).
    """
    for p in numba.prange(inc_ptr.shape[0] - 1):
        fx = 0.0
        fy = 0.0
        fz = 0.0
        tx = 0.0
        ty = 0.0
        tz = 0.0
        for k in range(inc_ptr[p], inc_ptr[p + 1]):
            b = inc_bond[k]
            s = inc_side[k]
            sg = 2.0 * s - 1.0
            fx += sg * fb[b, 0]
            fy += sg * fb[b, 1]
            fz += sg * fb[b, 2]
            tx += tb[b, s, 0]
            ty += tb[b, s, 1]
            tz += tb[b, s, 2]
        f_out[p, 0] = fx
        f_out[p, 1] = fy
        f_out[p, 2] = fz
        t_out[p, 0] = tx
        t_out[p, 1] = ty
        t_out[p, 2] = tz


@numba.njit(**_JIT)
def bond_energy(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight, u_out):
    """Weighted elastic energy per bond, J, into u_out (m,) (the quadratic form of the module docstring)."""
    for b in range(pairs.shape[0]):
        i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi = _bond_kinematics(
            b, x, q, pairs, d0_i, d0_j, m0_i, m0_j)
        u_out[b] = _energy(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, weight)


def incidence(pairs: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR particle -> (bond, side) incidence for :func:`scatter_resultants`.

    Returns ``inc_ptr`` (n+1,) int64 and ``inc_bond``, ``inc_side`` (2m,) int64,
    sorted by particle then bond (a fixed summation order: results do not
    depend on the thread count).
    """
    pairs = np.asarray(pairs, dtype=np.int64)
    m = pairs.shape[0]
    part = pairs.T.reshape(-1)                      # side 0 (i) for all bonds, then side 1 (j)
    bond = np.concatenate([np.arange(m), np.arange(m)]).astype(np.int64)
    side = np.repeat(np.array([0, 1], dtype=np.int64), m)
    order = np.lexsort((bond, part))
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(part, minlength=n), out=ptr[1:])
    return ptr, np.ascontiguousarray(bond[order]), np.ascontiguousarray(side[order])


# ---------------------------------------------------------------------- wrappers
def _bond_arrays(bonds: BondSet, weight: np.ndarray | float | None) -> tuple:
    m = bonds.m
    w = np.ones(m) if weight is None else np.array(np.broadcast_to(np.asarray(weight, float), (m,)))  # own copy
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("bond weights must be finite and >= 0")
    return (bonds.pairs, bonds.L0, np.ascontiguousarray(bonds.d0[:, 0]), np.ascontiguousarray(bonds.d0[:, 1]),
            np.ascontiguousarray(bonds.m0[:, 0]), np.ascontiguousarray(bonds.m0[:, 1]),
            np.ascontiguousarray(bonds.EA), np.ascontiguousarray(bonds.EI), np.ascontiguousarray(bonds.GJ), w)


class BondForceField:
    """Bond forces of one :class:`BondSet`, with its kernel arrays prepared once.

    ``parallel=False`` uses the serial kernel :func:`bond_forces`;
    ``parallel=True`` the per-bond parallel kernel :func:`bond_resultants`
    followed by the race-free parallel gather :func:`scatter_resultants`.
    Both give the same sums up to round-off (different summation order).

    Measured (2-core Xeon, 87 742 bonds, 10 648 particles): serial 6.6 ms
    (76 ns/bond), parallel 3.6-4.7 ms on two free cores (1.4-1.8x from 768
    bonds up), but its median rose to 16 ms when other processes shared the
    cores; the plain-Python reference takes 260 us/bond. The serial kernel is
    the default because the co-simulation runs three processes on few cores.
    """

    def __init__(self, bonds: BondSet, n: int, weight: np.ndarray | float | None = None, parallel: bool = False):
        if bonds.m and bonds.pairs.max() >= n:
            raise ValueError(f"bond pairs refer to particle {bonds.pairs.max()} but there are only {n}")
        self.bonds = bonds
        self.n = n
        self.parallel = parallel
        self.set_weight(weight)
        if parallel:
            self._inc = incidence(bonds.pairs, n)
            self._fb = np.zeros((bonds.m, 3))
            self._tb = np.zeros((bonds.m, 2, 3))

    def set_weight(self, weight: np.ndarray | float | None) -> None:
        """Per-bond weights (m,) or a scalar; None means 1."""
        self._args = _bond_arrays(self.bonds, weight)

    @property
    def weight(self) -> np.ndarray:
        return self._args[-1]

    def forces(self, x: np.ndarray, q: np.ndarray, f_out: np.ndarray | None = None,
               t_out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Forces (n, 3) N and torques (n, 3) N m at positions x (n, 3), orientations q (n, 4)."""
        f_out = np.empty((self.n, 3)) if f_out is None else f_out
        t_out = np.empty((self.n, 3)) if t_out is None else t_out
        if self.parallel:
            bond_resultants(x, q, *self._args, self._fb, self._tb)
            scatter_resultants(*self._inc, self._fb, self._tb, f_out, t_out)
        else:
            bond_forces(x, q, *self._args, f_out, t_out)
        return f_out, t_out

    def add_forces(self, x: np.ndarray, q: np.ndarray, idx: np.ndarray | range, f_out: np.ndarray,
                   t_out: np.ndarray, energy: np.ndarray | None = None) -> None:
        """Add the forces and torques of the bonds ``idx`` (int64 indices, or a ``range`` of step 1) to
        f_out, t_out (serial kernel); with ``energy`` (m,), also write those bonds' energies (J) to it in
        the same pass."""
        if isinstance(idx, range):
            if idx.step != 1 or not 0 <= idx.start <= idx.stop <= self.bonds.m:
                raise ValueError(f"a bond range must be of step 1 within [0, {self.bonds.m}], not {idx}")
            if energy is None:
                bond_forces_range(x, q, *self._args, idx.start, idx.stop, f_out, t_out)
                return
            idx = self.all_bonds[idx.start:idx.stop]  # a recorded step: the energies' kernel takes indices
        if energy is None:
            bond_forces_subset(x, q, *self._args, idx, f_out, t_out)
        else:
            bond_forces_energy_subset(x, q, *self._args, idx, f_out, t_out, energy)

    @property
    def all_bonds(self) -> np.ndarray:
        """0 .. m-1 as int64 (cached): the index set of :meth:`add_forces` over every bond."""
        idx = getattr(self, "_all", None)
        if idx is None or idx.size != self.bonds.m:
            idx = self._all = np.arange(self.bonds.m, dtype=np.int64)
        return idx

    def resultants(self, x: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-bond F_j (m, 3) and (T_i, T_j) (m, 2, 3) (e.g. for the virial stress)."""
        fb = np.empty((self.bonds.m, 3))
        tb = np.empty((self.bonds.m, 2, 3))
        bond_resultants(x, q, *self._args, fb, tb)
        return fb, tb

    def energy(self, x: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Weighted elastic energy per bond, J, (m,)."""
        u = np.empty(self.bonds.m)
        bond_energy(x, q, *self._args, u)
        return u


def compute_bond_forces(state: ParticleState, bonds: BondSet, weight: np.ndarray | float | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Forces (n, 3) and torques (n, 3) of all bonds on the particles (one-off; see :class:`BondForceField`)."""
    return BondForceField(bonds, state.n, weight).forces(state.x, state.q)


def total_bond_energy(state: ParticleState, bonds: BondSet, weight: np.ndarray | float | None = None) -> float:
    """Sum of the weighted bond elastic energies, J."""
    return float(np.sum(BondForceField(bonds, state.n, weight).energy(state.x, state.q)))


# ---------------------------------------------------------------------- plain-Python reference
def _ref_kinematics(xi, xj, qi, qj, d0i, d0j, m0i, m0j):
    r = xj - xi
    L = float(np.linalg.norm(r))
    e = r / L

    def end_rotation(d):
        c = np.cross(e, d)
        s = float(np.linalg.norm(c))
        co = float(np.dot(e, d))
        fac = math.atan2(s, co) / s if s > 1e-8 else 1.0 + s * s / 6.0
        return c * fac

    th1 = end_rotation(quat_rotate(qi, d0i))
    th2 = end_rotation(quat_rotate(qj, d0j))
    mi = quat_rotate(qi, m0i)
    mj = quat_rotate(qj, m0j)
    pi_ = mi - np.dot(mi, e) * e
    pj = mj - np.dot(mj, e) * e
    psi = math.atan2(float(np.dot(e, np.cross(pi_, pj))), float(np.dot(pi_, pj)))
    return L, e, th1, th2, psi


def bond_forces_reference(x: np.ndarray, q: np.ndarray, bonds: BondSet, weight: np.ndarray | float | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Plain-Python loop over bonds, the module-docstring formulas written with numpy vectors.

    Returns particle forces (n, 3), torques (n, 3), per-bond F_j (m, 3) and
    per-bond (T_i, T_j) (m, 2, 3). For tests; slow.
    """
    m = bonds.m
    w = np.ones(m) if weight is None else np.broadcast_to(np.asarray(weight, float), (m,))
    EA, EI, GJ = bonds.EA, bonds.EI, bonds.GJ
    f = np.zeros((x.shape[0], 3))
    t = np.zeros((x.shape[0], 3))
    fb = np.zeros((m, 3))
    tb = np.zeros((m, 2, 3))
    for b in range(m):
        i, j = bonds.pairs[b]
        L, e, th1, th2, psi = _ref_kinematics(x[i], x[j], q[i], q[j], bonds.d0[b, 0], bonds.d0[b, 1],
                                              bonds.m0[b, 0], bonds.m0[b, 1])
        fj = w[b] * (-EA[b] * (L - bonds.L0[b]) / bonds.L0[b] * e + 6.0 * EI[b] / L**2 * np.cross(th1 + th2, e))
        ti = w[b] * (-2.0 * EI[b] / L * (2.0 * th1 + th2) + GJ[b] * psi / L * e)
        tj = w[b] * (-2.0 * EI[b] / L * (th1 + 2.0 * th2) - GJ[b] * psi / L * e)
        f[j] += fj
        f[i] -= fj
        t[i] += ti
        t[j] += tj
        fb[b] = fj
        tb[b, 0] = ti
        tb[b, 1] = tj
    return f, t, fb, tb


def bond_energy_reference(x: np.ndarray, q: np.ndarray, bonds: BondSet, weight: np.ndarray | float | None = None
                          ) -> np.ndarray:
    """Plain-Python per-bond energy (m,), J, same formula as :func:`bond_energy`."""
    m = bonds.m
    w = np.ones(m) if weight is None else np.broadcast_to(np.asarray(weight, float), (m,))
    u = np.zeros(m)
    for b in range(m):
        i, j = bonds.pairs[b]
        L, e, th1, th2, psi = _ref_kinematics(x[i], x[j], q[i], q[j], bonds.d0[b, 0], bonds.d0[b, 1],
                                              bonds.m0[b, 0], bonds.m0[b, 1])
        u[b] = w[b] * (0.5 * bonds.EA[b] * (L - bonds.L0[b]) ** 2 / bonds.L0[b]
                       + 2.0 * bonds.EI[b] / L * (th1 @ th1 + th1 @ th2 + th2 @ th2)
                       + 0.5 * bonds.GJ[b] * psi**2 / L)
    return u


# ---------------------------------------------------------------------- linearisation
def bond_stiffness_matrices(bonds: BondSet, x: np.ndarray, q: np.ndarray | None = None,
                            weight: np.ndarray | float | None = None) -> np.ndarray:
    """Linearised 12 x 12 bond stiffness matrices (m, 12, 12) about a stress-free configuration.

    Dofs per bond: (u_i, phi_i, u_j, phi_j), translations (m) and small
    rotation vectors (rad), world frame; ``f = -K u`` gives forces (N) and
    torques (N m). With e the chord axis and P = I - e e^T, the strains are
    ``e . (u_j - u_i)`` (D = EA/L0), ``e . (phi_j - phi_i)`` (D = GJ/L0) and the
    end rotations relative to the chord ``th_k = P phi_k - e x (u_j - u_i)/L0``
    (D = EI/L0 [[4, 2], [2, 4]]): ``K = w B^T D B``, the Euler-Bernoulli
    12-dof beam stiffness. Geometric stiffness (pre-stress) is neglected, so
    this is exact at the bonds' creation configuration (or any rigid motion of
    it). ``q`` is unused (the linearisation depends only on the chord) and kept
    for a uniform signature.
    """
    m = bonds.m
    w = np.ones(m) if weight is None else np.broadcast_to(np.asarray(weight, float), (m,))
    i, j = bonds.pairs[:, 0], bonds.pairs[:, 1]
    r = x[j] - x[i]
    L = np.linalg.norm(r, axis=1)
    e = r / L[:, None]
    eye = np.broadcast_to(np.eye(3), (m, 3, 3))
    P = eye - e[:, :, None] * e[:, None, :]
    S = np.zeros((m, 3, 3))                         # S a = e x a
    S[:, 0, 1], S[:, 0, 2] = -e[:, 2], e[:, 1]
    S[:, 1, 0], S[:, 1, 2] = e[:, 2], -e[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -e[:, 1], e[:, 0]
    S = S / L[:, None, None]
    B = np.zeros((m, 8, 12))
    B[:, 0, 0:3], B[:, 0, 6:9] = -e, e
    B[:, 1, 3:6], B[:, 1, 9:12] = -e, e
    B[:, 2:5, 0:3], B[:, 2:5, 3:6], B[:, 2:5, 6:9] = S, P, -S
    B[:, 5:8, 0:3], B[:, 5:8, 6:9], B[:, 5:8, 9:12] = S, -S, P
    D = np.zeros((m, 8, 8))
    D[:, 0, 0] = bonds.EA / L
    D[:, 1, 1] = bonds.GJ / L
    kb = (bonds.EI / L)[:, None, None]
    D[:, 2:5, 2:5] = 4.0 * kb * np.eye(3)
    D[:, 5:8, 5:8] = 4.0 * kb * np.eye(3)
    D[:, 2:5, 5:8] = 2.0 * kb * np.eye(3)
    D[:, 5:8, 2:5] = 2.0 * kb * np.eye(3)
    return w[:, None, None] * (np.transpose(B, (0, 2, 1)) @ (D @ B))


def assemble_stiffness(bonds: BondSet, x: np.ndarray, n: int, weight: np.ndarray | float | None = None
                       ) -> sp.csr_matrix:
    """Global linearised stiffness (6n, 6n), dofs per particle (u (3), phi (3)) (see :func:`bond_stiffness_matrices`)."""
    Kb = bond_stiffness_matrices(bonds, x, weight=weight)
    i, j = bonds.pairs[:, 0], bonds.pairs[:, 1]
    dofs = np.concatenate([6 * i[:, None] + np.arange(6), 6 * j[:, None] + np.arange(6)], axis=1)  # (m, 12)
    rows = np.repeat(dofs, 12, axis=1).reshape(-1)
    cols = np.tile(dofs, (1, 12)).reshape(-1)
    return sp.csr_matrix((Kb.reshape(-1), (rows, cols)), shape=(6 * n, 6 * n))
