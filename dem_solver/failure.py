"""Brittle failure of the beam bonds, checked inside the bond kernel.

A bond breaks for good when its stress exceeds its micro strength ``sigma_t`` (Pa) at the
end of a drift (the configuration x_{n+1} the step's forces are computed at). The stress is
that of the beam's cross-section (docs/physics.md section 1, "Bond failure"), from the
unweighted resultants of :mod:`dem_solver.bonds` (a bridging weight partitions a bond's
energy, not its strength):

- ``normal`` (the default, ``beam_stress``): the largest normal stress of the section,
  sigma = N / A + |M| r_b / I, N = EA (L - L0) / L0 the axial force (tension > 0) and
  |M| the larger of the two end bending moments |2 EI / L (2 th_i + th_j)|,
  |2 EI / L (th_i + 2 th_j)|; compression alone never breaks a bond (sigma <= |M| r_b / I);
- ``von_mises``: sqrt(max(sigma, 0)^2 + 3 tau^2) with the largest shear stress of the
  section tau = |T| r_b / J + 4 |V| / (3 A) (T = GJ psi / L the twisting moment,
  V = 6 EI |th_i + th_j| / L^2 the shear force; the two peaks added, an upper bound).

A bond that breaks at x_{n+1} still acts in step n's last half-kick and is removed after it
(:meth:`BreakableBondField.remove_broken_forces`): the step is an ordinary velocity-Verlet
step, and the (weighted) elastic energy the bond holds at x_{n+1} is booked as released
energy, so that kinetic + elastic + released energy still equals the work of the loads. The kernel records the broken bonds in order
(their count and indices), so the caller can stamp their time of failure.

:func:`bond_forces_failure` is the kernel (a range of bonds, unsigned index, as
:func:`dem_solver.bonds.bond_forces_range`); :class:`BreakableBondField` the force field that
uses it; :func:`bond_stress_reference` the plain-Python reference of the stress for the tests.
The kernel screens the ``normal`` stress in the forces' own terms (:func:`_normal_may_exceed`: the
axial force and 2 EI / L it computes anyway, two per-bond constants, squares; no division, no square
root) and evaluates the section stress only for the bonds within FILTER_MARGIN of their strength, so
its decisions are the stress's own; the ``hydrostatic`` end pass screens the particles likewise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from dem_solver.bonds import (BondForceField, _JIT, _add_bond, _bond_kinematics, _bond_resultants, _energy,
                              _ref_kinematics, _resultants_of, incidence)
from dem_solver.state import BondSet

#: Stress measures by kernel code: the ``beam_stress`` criterion's two, and ``hydrostatic``.
STRESS_MODES = {"normal": 1, "von_mises": 2, "hydrostatic": 3}


@numba.njit(inline="always", **_JIT)
def _moment2(t1x, t1y, t1z, t2x, t2y, t2z):
    """The larger of |2 th_i + th_j|^2 and |th_i + 2 th_j|^2 (the end moments over 2 EI / L, squared)."""
    mix = 2.0 * t1x + t2x
    miy = 2.0 * t1y + t2y
    miz = 2.0 * t1z + t2z
    mjx = t1x + 2.0 * t2x
    mjy = t1y + 2.0 * t2y
    mjz = t1z + 2.0 * t2z
    return max(mix * mix + miy * miy + miz * miz, mjx * mjx + mjy * mjy + mjz * mjz)


@numba.njit(inline="always", **_JIT)
def _section_stress(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, A, I, J, r_b, mode):
    """The bond's failure stress (Pa) from its kinematics (module doc)."""
    fa = EA[b] * (L - L0[b]) / L0[b]
    kb = 2.0 * EI[b] / L
    mm = kb * math.sqrt(_moment2(t1x, t1y, t1z, t2x, t2y, t2z))
    sigma = fa / A[b] + mm * r_b[b] / I[b]
    if mode == 1:
        return sigma
    sx = t1x + t2x
    sy = t1y + t2y
    sz = t1z + t2z
    shear = 6.0 * EI[b] / (L * L) * math.sqrt(sx * sx + sy * sy + sz * sz)
    tau = abs(GJ[b] * psi / L) * r_b[b] / J[b] + 4.0 * shear / (3.0 * A[b])
    sp = max(sigma, 0.0)
    return math.sqrt(sp * sp + 3.0 * tau * tau)


#: the ``normal`` filter's relative margin: a bond whose section stress is below (1 - margin) sigma_t by the
#: filter's arithmetic cannot exceed sigma_t by the stress's own (their round-off is ~1e-15 of the terms)
FILTER_MARGIN = 1e-9


@numba.njit(inline="always", **_JIT)
def _normal_may_exceed(fa, kb, m2, g, fc):
    """Whether the ``normal`` stress may exceed the strength: the filter of the bond kernel. From the axial
    force fa = EA (L - L0) / L0 and kb = 2 EI / L the forces need anyway, m2 of :func:`_moment2` and the
    bond's two constants (:func:`normal_constants`) g = r_b A / I (1/m) and fc = (1 - margin) sigma_t A (N):
    A sigma = fa + kb g sqrt(m2), so sigma > (1 - margin) sigma_t is fa + kb g sqrt(m2) > fc, i.e. with
    d = fc - fa: d < 0 or (kb g)^2 m2 > d^2 (no square root, no division: both sides squared are >= 0 when
    d >= 0). False for a NaN stress (which breaks nothing, as the stress's comparison says)."""
    d = fc - fa
    h = kb * g
    return d < 0.0 or h * h * m2 > d * d


def normal_constants(bonds: BondSet, strength: np.ndarray) -> np.ndarray:
    """The ``normal`` filter's per-bond constants (m, 2): g = r_b A / I (1/m) and fc = (1 - FILTER_MARGIN)
    sigma_t A (N), about the axial force that alone breaks the bond (:func:`_normal_may_exceed`); one array,
    so the kernel reads one stream of 16 bytes per bond where the stress's A, I, r_b and strength are four."""
    A = np.asarray(bonds.A, float)
    return np.ascontiguousarray(np.stack([np.asarray(bonds.r_b, float) * A / np.asarray(bonds.I, float),
                                          (1.0 - FILTER_MARGIN) * np.asarray(strength, float) * A], axis=1))


@numba.njit(**_JIT)
def bond_stress(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, A, I, J, r_b, mode, out):
    """Each bond's failure stress into out (m,), Pa (alive or not: a diagnostic)."""
    for b in range(pairs.shape[0]):
        i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi = _bond_kinematics(
            b, x, q, pairs, d0_i, d0_j, m0_i, m0_j)
        out[b] = _section_stress(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, A, I, J, r_b, mode)


@numba.njit(**_JIT)
def bond_forces_failure(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight, b0, b1, alive, A, I, J, r_b,
                        strength, crit, mode, f_out, t_out, want_energy, u_out, broken, n_broken, released, virial):
    """Add the forces of the alive bonds b0 <= b < b1 to f_out, t_out (n, 3), breaking those whose
    stress exceeds ``strength`` (m,) Pa.

    alive (m,) uint8 (1 = bonded; a broken bond is set to 0 and skipped for good); A, I, J, r_b (m,)
    the beam sections; mode 1 ``normal`` or 2 ``von_mises`` (the stress of :func:`_section_stress`; the
    normal one only for the bonds that pass the filter :func:`_normal_may_exceed` with crit (m, 2),
    :func:`normal_constants`: from the axial force and bending factor the forces use, no division or square
    root, and the decisions are the stress's own); with want_energy, u_out[b] gets each
    bond's weighted energy (0 for a broken one). broken (m,) int64 receives the indices of the bonds
    broken, in order, at broken[n_broken[0]:] (n_broken (1,) int64 advanced); released (1,) gains
    their weighted elastic energy at breaking, J. Mode 3 (``hydrostatic``) checks no bond here: it adds
    each alive bond's N L (N the unweighted axial force, tension > 0) to virial[i] and virial[j] (n,),
    from which :func:`break_hydrostatic` takes the particles' hydrostatic stress.
    """
    lo = numba.uint64(b0)
    for k in range(b1 - b0):
        b = lo + numba.uint64(k)
        if alive[b] == 0:
            if want_energy:
                u_out[b] = 0.0
            continue
        i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi = _bond_kinematics(
            b, x, q, pairs, d0_i, d0_j, m0_i, m0_j)
        fa = EA[b] * (L - L0[b]) / L0[b]
        kb = 2.0 * EI[b] / L
        # the end moments over kb before the branches: the torques' own (computed once)
        mix = 2.0 * t1x + t2x
        miy = 2.0 * t1y + t2y
        miz = 2.0 * t1z + t2z
        mjx = t1x + 2.0 * t2x
        mjy = t1y + 2.0 * t2y
        mjz = t1z + 2.0 * t2z
        if mode == 3:
            nl = fa * L
            virial[i] += nl
            virial[j] += nl
            brk = False
        elif mode == 1 and not _normal_may_exceed(
                fa, kb, max(mix * mix + miy * miy + miz * miz, mjx * mjx + mjy * mjy + mjz * mjz), crit[b, 0],
                crit[b, 1]):
            brk = False
        else:
            # von Mises, or a normal stress within the filter's margin of the strength: the stress decides
            brk = _section_stress(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, A, I, J, r_b,
                                  mode) > strength[b]
        if brk:
            # still acts in this step's last half-kick; removed after it (remove_broken_forces)
            alive[b] = 0
            released[0] += _energy(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, weight)
            broken[n_broken[0]] = b
            n_broken[0] += 1
            if want_energy:
                u_out[b] = 0.0
        elif want_energy:
            u_out[b] = _energy(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, weight)
        i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz = _resultants_of(
            i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi, fa, kb, EI[b], GJ[b], weight[b])
        _add_bond(f_out, t_out, i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz)


@numba.njit(**_JIT)
def bond_forces_normal(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight, b0, b1, alive, A, I, J, r_b,
                       strength, crit, f_out, t_out, broken, n_broken, released):
    """:func:`bond_forces_failure` for the ``normal`` stress without energies (a step that records none):
    the same arithmetic and decisions, without the loop's mode and energy branches."""
    lo = numba.uint64(b0)
    for k in range(b1 - b0):
        b = lo + numba.uint64(k)
        if alive[b] == 0:
            continue
        i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi = _bond_kinematics(
            b, x, q, pairs, d0_i, d0_j, m0_i, m0_j)
        fa = EA[b] * (L - L0[b]) / L0[b]
        kb = 2.0 * EI[b] / L
        mix = 2.0 * t1x + t2x
        miy = 2.0 * t1y + t2y
        miz = 2.0 * t1z + t2z
        mjx = t1x + 2.0 * t2x
        mjy = t1y + 2.0 * t2y
        mjz = t1z + 2.0 * t2z
        if _normal_may_exceed(fa, kb, max(mix * mix + miy * miy + miz * miz, mjx * mjx + mjy * mjy + mjz * mjz),
                              crit[b, 0], crit[b, 1]):
            if _section_stress(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, A, I, J, r_b,
                               1) > strength[b]:
                alive[b] = 0
                released[0] += _energy(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, weight)
                broken[n_broken[0]] = b
                n_broken[0] += 1
        i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz = _resultants_of(
            i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi, fa, kb, EI[b], GJ[b], weight[b])
        _add_bond(f_out, t_out, i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz)


@numba.njit(**_JIT)
def break_hydrostatic(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight, alive, virial, volume, strength,
                      threshold, inc_ptr, inc_bond, broken, n_broken, released):
    """The ``hydrostatic`` criterion (André et al. 2013): a particle whose hydrostatic stress
    virial[p] / (6 V_p) (the trace of its virial stress (1/(2 V_p)) sum_b sym(r (x) f) over 3; V_p its
    sphere's volume over the packing's compactness) exceeds the micro strength breaks all its bonds
    (strength[b] the bond's, the lower of its two ends' decides). Visits only the bonds of the
    particles over the strength: a particle with virial[p] <= threshold[p] (n,), (1 - FILTER_MARGIN) 6 V_p times
    the least strength of its bonds, is skipped without a division or a visit of its bonds (the filter's
    margin makes it pass every particle the stress's own comparison could break); books their energy and
    records them as the bond kernel does."""
    for p in range(virial.shape[0]):
        if not virial[p] > threshold[p]:
            continue
        sh = virial[p] / (6.0 * volume[p])
        for k in range(inc_ptr[p], inc_ptr[p + 1]):
            b = inc_bond[k]
            if alive[b] == 0 or not sh > strength[b]:
                continue
            i, j, L, ex, ey, ez, t1x, t1y, t1z, t2x, t2y, t2z, psi = _bond_kinematics(
                b, x, q, pairs, d0_i, d0_j, m0_i, m0_j)
            alive[b] = 0
            released[0] += _energy(b, L, t1x, t1y, t1z, t2x, t2y, t2z, psi, L0, EA, EI, GJ, weight)
            broken[n_broken[0]] = b
            n_broken[0] += 1


@numba.njit(**_JIT)
def remove_bond_forces(x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight, idx, scale, has_scale, fixed,
                       f_out, t_out):
    """Subtract the forces of the bonds ``idx`` at x, q from f_out, t_out (n, 3), each particle's share
    times scale[p] when has_scale (the ``particle`` force weighting); rows with fixed[p] != 0 stay."""
    for k in range(idx.shape[0]):
        b = idx[k]
        i, j, fx, fy, fz, tix, tiy, tiz, tjx, tjy, tjz = _bond_resultants(
            b, x, q, pairs, L0, d0_i, d0_j, m0_i, m0_j, EA, EI, GJ, weight)
        si = scale[i] if has_scale else 1.0
        sj = scale[j] if has_scale else 1.0
        if fixed[i] == 0:
            f_out[i, 0] += si * fx
            f_out[i, 1] += si * fy
            f_out[i, 2] += si * fz
            t_out[i, 0] -= si * tix
            t_out[i, 1] -= si * tiy
            t_out[i, 2] -= si * tiz
        if fixed[j] == 0:
            f_out[j, 0] -= sj * fx
            f_out[j, 1] -= sj * fy
            f_out[j, 2] -= sj * fz
            t_out[j, 0] -= sj * tjx
            t_out[j, 1] -= sj * tjy
            t_out[j, 2] -= sj * tjz


@dataclass
class BondFailure:
    """The failure state of a bond set (SI units).

    strength (m,) Pa, the micro strength; mode ``normal``, ``von_mises`` (a bond's section) or
    ``hydrostatic`` (its particles', with their volumes ``volume`` (n,) m^3); alive (m,) uint8;
    broken (m,) int64, the broken bonds' indices in order of failure (the first ``count``);
    t_fail (m,) s, each bond's time of failure (nan while alive); released (1,) J, the
    weighted elastic energy the broken bonds held when they broke.
    """

    strength: np.ndarray
    mode: str = "normal"
    volume: np.ndarray | None = None  # (n,) m^3, the particles' volumes (``hydrostatic`` only)

    def __post_init__(self) -> None:
        self.strength = np.ascontiguousarray(self.strength, dtype=float)
        if self.mode not in STRESS_MODES:
            raise ValueError(f"failure stress mode must be one of {tuple(STRESS_MODES)}, got {self.mode!r}")
        if self.strength.ndim != 1 or not np.all(self.strength > 0):
            raise ValueError("bond strengths must be a (m,) array of positive stresses (Pa)")
        if self.mode == "hydrostatic":
            if self.volume is None or not np.all(np.asarray(self.volume) > 0):
                raise ValueError("the hydrostatic criterion needs the particles' volumes (n,) > 0")
            self.volume = np.ascontiguousarray(self.volume, dtype=float)
        m = self.strength.size
        self.alive = np.ones(m, np.uint8)
        self.broken = np.zeros(m, np.int64)
        self._count = np.zeros(1, np.int64)
        self.released = np.zeros(1)
        self.t_fail = np.full(m, np.nan)
        self._stamped = 0

    @property
    def count(self) -> int:
        """Bonds broken so far."""
        return int(self._count[0])

    @property
    def released_energy(self) -> float:
        """Weighted elastic energy the broken bonds held when they broke, J."""
        return float(self.released[0])

    def save_state(self) -> dict:
        """The bonds' failure history (checkpoint / restart): alive, the broken ones in order, their
        count, the released energy, the failure times and how many are stamped."""
        return {"alive": self.alive.copy(), "broken": self.broken.copy(), "count": int(self._count[0]),
                "released": float(self.released[0]), "t_fail": self.t_fail.copy(), "stamped": int(self._stamped)}

    def load_state(self, state: dict) -> None:
        """Put back a :meth:`save_state`, in place (the force field holds these arrays)."""
        for k in ("alive", "broken", "t_fail"):
            a = getattr(self, k)
            if np.shape(state[k]) != a.shape:
                raise ValueError(f"failure state {k} has shape {np.shape(state[k])}, the bonds {a.shape}")
            a[...] = state[k]
        self._count[0] = int(state["count"])
        self.released[0] = float(state["released"])
        self._stamped = int(state["stamped"])

    def stamp(self, t: float) -> np.ndarray:
        """Give the bonds broken since the last call the time of failure t (s); returns their indices."""
        new = self.broken[self._stamped:self.count]
        self.t_fail[new] = t
        self._stamped = self.count
        return new


class BreakableBondField(BondForceField):
    """A :class:`~dem_solver.bonds.BondForceField` whose bonds break (:func:`bond_forces_failure`).

    Serial only, and over ranges of bonds (the whole set, or the split step's two ranges)."""

    def __init__(self, bonds: BondSet, n: int, failure: BondFailure, weight: np.ndarray | float | None = None):
        if failure.strength.size != bonds.m:
            raise ValueError(f"{failure.strength.size} strengths for {bonds.m} bonds")
        super().__init__(bonds, n, weight, parallel=False)
        self.failure = failure
        self._sec = (np.ascontiguousarray(bonds.A), np.ascontiguousarray(bonds.I), np.ascontiguousarray(bonds.J),
                     np.ascontiguousarray(bonds.r_b))
        # the normal criterion's per-bond constants (the strengths are fixed once the field is built)
        self._crit = normal_constants(bonds, failure.strength) if failure.mode == "normal" else np.zeros((1, 2))
        self._dummy = np.zeros(1)
        self._removed = 0
        self._hydro = failure.mode == "hydrostatic"
        if self._hydro:
            if failure.volume.shape != (n,):
                raise ValueError(f"the hydrostatic criterion needs {n} particle volumes")
            self._virial = np.zeros(n)
            self._inc = incidence(bonds.pairs, n)[:2]
            # each particle's weakest bond (the strengths are fixed once the field is built), as the virial
            # below which break_hydrostatic skips the particle
            weakest = np.full(n, np.inf)
            np.minimum.at(weakest, bonds.pairs[:, 0], failure.strength)
            np.minimum.at(weakest, bonds.pairs[:, 1], failure.strength)
            self._threshold = (1.0 - FILTER_MARGIN) * 6.0 * failure.volume * weakest
        else:
            self._virial = self._dummy

    def begin_pass(self) -> None:
        """Start a step's bond pass (the hydrostatic criterion's per-particle sums restart)."""
        if self._hydro:
            self._virial.fill(0.0)

    def end_pass(self, x: np.ndarray, q: np.ndarray) -> None:
        """After a step's bond pass: the hydrostatic criterion breaks the bonds of over-stressed particles
        (their forces still act through this step's last half-kick, as the bond criteria's do)."""
        if self._hydro:
            fl = self.failure
            break_hydrostatic(x, q, *self._args, fl.alive, self._virial, fl.volume, fl.strength, self._threshold,
                              *self._inc, fl.broken, fl._count, fl.released)

    def _run(self, x, q, b0, b1, f_out, t_out, energy) -> None:
        fl = self.failure
        want = energy is not None
        if fl.mode == "normal" and not want:
            bond_forces_normal(x, q, *self._args, b0, b1, fl.alive, *self._sec, fl.strength, self._crit, f_out, t_out,
                               fl.broken, fl._count, fl.released)
            return
        bond_forces_failure(x, q, *self._args, b0, b1, fl.alive, *self._sec, fl.strength, self._crit,
                            STRESS_MODES[fl.mode], f_out, t_out, want, energy if want else self._dummy, fl.broken,
                            fl._count, fl.released, self._virial)

    def forces(self, x, q, f_out=None, t_out=None):
        f_out = np.empty((self.n, 3)) if f_out is None else f_out
        t_out = np.empty((self.n, 3)) if t_out is None else t_out
        f_out.fill(0.0)
        t_out.fill(0.0)
        self.begin_pass()
        self._run(x, q, 0, self.bonds.m, f_out, t_out, None)
        return f_out, t_out

    def add_forces(self, x, q, idx, f_out, t_out, energy=None) -> None:
        if idx is self.all_bonds:
            idx = range(0, self.bonds.m)
        elif not isinstance(idx, range):
            idx = np.asarray(idx)
            if idx.size and not np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
                raise ValueError("breakable bonds take contiguous ranges of bonds (store the split's bonds in order)")
            idx = range(int(idx[0]), int(idx[0]) + idx.size) if idx.size else range(0, 0)
        if idx.step != 1 or not 0 <= idx.start <= idx.stop <= self.bonds.m:
            raise ValueError(f"a bond range must be of step 1 within [0, {self.bonds.m}], not {idx}")
        self._run(x, q, idx.start, idx.stop, f_out, t_out, energy)

    def remove_broken_forces(self, x: np.ndarray, q: np.ndarray, f: np.ndarray, t: np.ndarray,
                             scale: np.ndarray | None, fixed: np.ndarray | None) -> None:
        """Take the bonds broken since the last call out of the forces f, t (n, 3) at x, q: a bond that
        breaks at x_{n+1} acts through step n's last half-kick and is removed after it, so the step is
        an ordinary velocity-Verlet step and the energy it held there is exactly the released energy."""
        fl = self.failure
        new = fl.broken[self._removed:fl.count]
        if new.size == 0:
            return
        self._removed = fl.count
        has_s = scale is not None
        fx = np.zeros(self.n, np.uint8) if fixed is None else np.ascontiguousarray(fixed, dtype=np.uint8)
        remove_bond_forces(x, q, *self._args, np.ascontiguousarray(new), scale if has_s else self._dummy, has_s, fx,
                           f, t)

    def stress(self, x: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Each bond's failure stress (m,), Pa, at x, q (:func:`bond_stress`); for the ``hydrostatic``
        criterion each particle's hydrostatic stress (n,), Pa, over the alive bonds."""
        if self._hydro:
            return hydrostatic_stress(x, self.bonds, self.failure.volume, self.failure.alive == 1)
        a = self._args
        out = np.empty(self.bonds.m)
        bond_stress(x, q, *a[:9], *self._sec, STRESS_MODES[self.failure.mode], out)
        return out

    def energy(self, x, q):
        u = super().energy(x, q)
        u[self.failure.alive == 0] = 0.0
        return u

    def resultants(self, x, q):
        fb, tb = super().resultants(x, q)
        dead = self.failure.alive == 0
        fb[dead] = 0.0
        tb[dead] = 0.0
        return fb, tb


# ---------------------------------------------------------------------- plain-Python references
def bond_stress_reference(x: np.ndarray, q: np.ndarray, bonds: BondSet, mode: str = "normal") -> np.ndarray:
    """Each bond's failure stress (m,), Pa (module doc), with numpy vectors; for the tests."""
    out = np.zeros(bonds.m)
    for b in range(bonds.m):
        i, j = bonds.pairs[b]
        L, e, th1, th2, psi = _ref_kinematics(x[i], x[j], q[i], q[j], bonds.d0[b, 0], bonds.d0[b, 1],
                                              bonds.m0[b, 0], bonds.m0[b, 1])
        EI = bonds.EI[b]
        N = bonds.EA[b] * (L - bonds.L0[b]) / bonds.L0[b]
        M = 2.0 * EI / L * max(np.linalg.norm(2 * th1 + th2), np.linalg.norm(th1 + 2 * th2))
        sigma = N / bonds.A[b] + M * bonds.r_b[b] / bonds.I[b]
        if mode == "normal":
            out[b] = sigma
            continue
        V = 6.0 * EI / L**2 * np.linalg.norm(th1 + th2)
        tau = abs(bonds.GJ[b] * psi / L) * bonds.r_b[b] / bonds.J[b] + 4.0 * V / (3.0 * bonds.A[b])
        out[b] = math.sqrt(max(sigma, 0.0) ** 2 + 3.0 * tau**2)
    return out


def hydrostatic_stress(x: np.ndarray, bonds: BondSet, volume: np.ndarray, alive: np.ndarray | None = None
                       ) -> np.ndarray:
    """Each particle's hydrostatic stress (n,), Pa: (1/(6 V_p)) sum over its (alive) bonds of N L, the trace
    over 3 of the virial stress (1/(2 V_p)) sum sym(r (x) f) (the shear part of f is normal to r)."""
    i, j = bonds.pairs.T
    r = x[j] - x[i]
    L = np.linalg.norm(r, axis=1)
    nl = bonds.EA * (L - bonds.L0) / bonds.L0 * L
    if alive is not None:
        nl = np.where(alive, nl, 0.0)
    n = len(volume)
    return (np.bincount(i, nl, minlength=n) + np.bincount(j, nl, minlength=n)) / (6.0 * np.asarray(volume))
