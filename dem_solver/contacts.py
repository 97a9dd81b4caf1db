"""Contacts between unbonded spheres: Hertz repulsion, optional Mindlin friction, Verlet neighbour lists.

Particles that share no alive bond (never bonded, or bonded once and broken)
repel when they overlap, so that crack faces close under compression and
fragments do not pass through each other.

Normal force (Hertz): for spheres i, j with centres x_i, x_j, radii R_i, R_j
and ``n = (x_j - x_i) / d``, ``d = |x_j - x_i|``, the overlap is
``delta = R_i + R_j - d`` and, for delta > 0::

    F_n = 4/3 E* sqrt(R*) delta^(3/2)      on j along +n, on i along -n
    1/E* = (1 - nu_i^2)/E_i + (1 - nu_j^2)/E_j      1/R* = 1/R_i + 1/R_j
    U_n = 8/15 E* sqrt(R*) delta^(5/2) = 2/5 F_n delta     (dU_n/d delta = F_n)

Tangential force (Mindlin, optional, ``friction = mu``; default off): an
incremental tangential spring with the Mindlin no-slip stiffness
``k_t = 8 G* sqrt(R* delta)``, ``1/G* = (2 - nu_i)/G_i + (2 - nu_j)/G_j``,
``G = E / (2 (1 + nu))``, capped by Coulomb at ``mu F_n``. The history kept
per contact is the tangential displacement xi (world frame, m), the choice
of LAMMPS's granular ``tangential mindlin``: each force pass

1. xi is projected on the current tangent plane and rescaled to its former
   length (the contact frame follows the pair's rotation);
2. ``xi += v_t dt`` with v_t the tangential part of the relative velocity
   of the contact point, ``v_c = (v_j - v_i) - (a_i w_i + a_j w_j) x n``;
3. ``F_t = -k_t xi`` on j (``-F_t`` on i); if ``|F_t| > mu F_n`` the contact
   slides: F_t is scaled to ``mu F_n`` and xi to ``-F_t / k_t``;
4. the torques are ``T_i = -a_i n x F_t``, ``T_j = -a_j n x F_t``.

The lever arms are ``a_i = R_i - delta/2``, ``a_j = R_j - delta/2`` (the
middle of the overlap), not R_i, R_j: with ``a_i + a_j = d`` the forces and
torques of a contact have zero total moment, so angular momentum is
conserved to round-off, and v_c vanishes for any rigid motion of the pair.
A contact that opens (delta <= 0) forgets its xi. The tangential energy
``U_t = k_t |xi|^2 / 2`` is the spring's; the tangential force is not the
gradient of a potential in delta (Mindlin's stiffness changes with delta
while xi is held), and sliding dissipates: energy is exact only without
friction, which is why friction is off by default. There is no damping
(normal or tangential): an elastic collision keeps its energy.

``v`` and ``w`` given to the force pass must be the mid-step velocities of
velocity Verlet (after the drift, before the second half-kick: what the
state holds at the force evaluation of :func:`dem_solver.integrator.predict`),
so that ``v_t dt`` is the contact's tangential displacement over the step;
the pass updates xi, so it must run exactly once per step.

Contact material: E, nu per particle (one value or one per particle, SI),
independent of the scene's bond calibration; by default the macroscopic
material's E and nu (:meth:`ContactMaterial.from_material`): the spheres
stand for grains of the material, and Hertz's law is written for the
grain's own elasticity, not for the bonded assembly's.

Neighbour lists (Verlet lists with a skin s): the candidate pairs are the
unbonded pairs with ``|x_j - x_i| < R_i + R_j + s`` at the positions of the
last build, found by a cell grid in O(n) (:func:`dem_solver.packing_kernels.build_pairs`
with reach ``R + s/2``) and sorted by (i, j). The list is rebuilt when some
particle has moved by more than s/2 since the last build: two particles
then approach by at most s, so every overlapping pair is in the list.
Excluded are the pairs joined by an alive bond (:meth:`ContactField.set_bonded`
and, when bonds only break, the faster :meth:`ContactField.release` update the
exclusion without a rebuild: freed pairs within reach at the build positions
are merged into the list, newly bonded pairs removed).

Kernels (numba, arrays and scalars only, ``cache=True``) with a plain-Python
reference each: :func:`filter_pairs` / :func:`neighbour_pairs_reference`,
:func:`contact_forces` / :func:`contact_forces_reference`,
:func:`contact_energy` / :func:`contact_energy_reference`,
:func:`carry_history` / :func:`carry_history_reference`, :func:`unexclude`
(checked through the list against brute force),
:func:`pair_incidence` / :func:`dem_solver.bonds.incidence`. The parallel
pass (:func:`contact_resultants` over pairs, then :func:`scatter_contacts`
over particles) is race-free like the bonds' and sums in a fixed order.
"""
from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass

import numba
import numpy as np

from dem_solver.contact_kernels import (carry_history, contact_energy, contact_forces, contact_resultants,
                                       filter_pairs, max_displacement2, pair_incidence, scatter_contacts, unexclude)
from dem_solver.packing_kernels import build_pairs

log = logging.getLogger(__name__)

#: default skin, fraction of the mean radius
DEFAULT_SKIN = 0.2


# ---------------------------------------------------------------------- material
@dataclass(frozen=True)
class ContactMaterial:
    """Elastic constants of the particles for Hertz-Mindlin contacts (SI).

    ``E`` (Pa) and ``nu`` (-): one value or one per particle. ``friction``:
    the Coulomb coefficient mu of the Mindlin tangential spring, or None for
    frictionless contacts (the default: no dissipation, exact energy).
    """

    E: float | np.ndarray
    nu: float | np.ndarray
    friction: float | None = None

    @classmethod
    def from_material(cls, material, friction: float | None = None) -> "ContactMaterial":
        """The macroscopic material's E and nu (any object with attributes ``E``, ``nu``, SI)."""
        return cls(E=material.E, nu=material.nu, friction=friction)

    def compliances(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Per-particle ``(1 - nu^2)/E`` and ``(2 - nu)/G = 2 (2 - nu)(1 + nu)/E`` (1/Pa), (n,) each."""
        E = np.broadcast_to(np.asarray(self.E, float), (n,))
        nu = np.broadcast_to(np.asarray(self.nu, float), (n,))
        if not (np.all(E > 0) and np.all(np.isfinite(E)) and np.all(nu > -1.0) and np.all(nu < 0.5)):
            raise ValueError("contact material needs E > 0 and -1 < nu < 0.5")
        if self.friction is not None and not (np.isfinite(self.friction) and self.friction >= 0):
            raise ValueError(f"friction must be >= 0 or None, got {self.friction!r}")
        return (np.ascontiguousarray((1.0 - nu**2) / E),
                np.ascontiguousarray(2.0 * (2.0 - nu) * (1.0 + nu) / E))


# ---------------------------------------------------------------------- plain-Python references
def neighbour_pairs_reference(x: np.ndarray, radius: np.ndarray, skin: float,
                              bonded: np.ndarray | None = None) -> np.ndarray:
    """Brute force O(n^2): the unbonded pairs (i < j) with |x_j - x_i| < R_i + R_j + skin, sorted (k, 2)."""
    x = np.asarray(x, float)
    radius = np.asarray(radius, float)
    n = len(x)
    excl = set() if bonded is None else {(min(a, b), max(a, b)) for a, b in np.asarray(bonded).tolist()}
    out = []
    for i in range(n):
        d = np.linalg.norm(x[i + 1:] - x[i], axis=1)
        for jj in np.flatnonzero(d < radius[i] + radius[i + 1:] + skin):
            j = i + 1 + int(jj)
            if (i, j) not in excl:
                out.append((i, j))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def filter_pairs_reference(cand: np.ndarray, bonded: np.ndarray) -> np.ndarray:
    """Plain Python of :func:`filter_pairs`: drop the bonded pairs, sort by (i, j)."""
    excl = {(min(a, b), max(a, b)) for a, b in np.asarray(bonded).tolist()}
    keep = sorted((int(i), int(j)) for i, j in np.asarray(cand).tolist() if (min(i, j), max(i, j)) not in excl)
    return np.array(keep, dtype=np.int64).reshape(-1, 2)


def carry_history_reference(old_pairs: np.ndarray, old_xi: np.ndarray, new_pairs: np.ndarray) -> np.ndarray:
    """Plain Python of :func:`carry_history` (a dictionary lookup)."""
    old = {(int(i), int(j)): old_xi[k] for k, (i, j) in enumerate(np.asarray(old_pairs).tolist())}
    return np.array([old.get((int(i), int(j)), np.zeros(3)) for i, j in np.asarray(new_pairs).tolist()],
                    float).reshape(-1, 3)


def contact_forces_reference(x, v, w, radius, material: ContactMaterial, pairs, xi, dt
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The module docstring's law with numpy vectors, pair by pair (slow; for tests).

    Returns forces (n, 3), torques (n, 3), the updated histories (m, 3) and the number of touching
    pairs; ``xi`` is not modified.
    """
    n = len(x)
    E = np.broadcast_to(np.asarray(material.E, float), (n,))
    nu = np.broadcast_to(np.asarray(material.nu, float), (n,))
    G = E / (2.0 * (1.0 + nu))
    mu = material.friction
    f = np.zeros((n, 3))
    t = np.zeros((n, 3))
    xi = np.array(xi, float).reshape(-1, 3).copy()
    nc = 0
    for b, (i, j) in enumerate(np.asarray(pairs).tolist()):
        r = x[j] - x[i]
        d = float(np.linalg.norm(r))
        delta = radius[i] + radius[j] - d
        if delta <= 0 or d == 0:
            xi[b] = 0.0
            continue
        nc += 1
        nv = r / d
        Es = 1.0 / ((1 - nu[i] ** 2) / E[i] + (1 - nu[j] ** 2) / E[j])
        Rs = 1.0 / (1.0 / radius[i] + 1.0 / radius[j])
        F = 4.0 / 3.0 * Es * math.sqrt(Rs) * delta**1.5 * nv
        if mu is not None:
            Gs = 1.0 / ((2 - nu[i]) / G[i] + (2 - nu[j]) / G[j])
            kt = 8.0 * Gs * math.sqrt(Rs * delta)
            ai, aj = radius[i] - delta / 2, radius[j] - delta / 2
            vc = v[j] - v[i] - np.cross(ai * w[i] + aj * w[j], nv)
            vt = vc - (vc @ nv) * nv
            s = xi[b]
            if s @ s > 0:
                p = s - (s @ nv) * nv
                s = p * (np.linalg.norm(s) / np.linalg.norm(p)) if p @ p > 0 else 0.0 * p
            s = s + vt * dt
            Ft = -kt * s
            cap = mu * np.linalg.norm(F)
            if np.linalg.norm(Ft) > cap:
                Ft = Ft * cap / np.linalg.norm(Ft)
                s = -Ft / kt
            xi[b] = s
            F = F + Ft
            t[i] += np.cross(ai * nv, -Ft)
            t[j] += np.cross(-aj * nv, Ft)
        f[j] += F
        f[i] -= F
    return f, t, xi, nc


def contact_energy_reference(x, radius, material: ContactMaterial, pairs, xi) -> tuple[float, float]:
    """Plain Python of :func:`contact_energy`: (Hertz energy, tangential spring energy), J."""
    n = len(x)
    E = np.broadcast_to(np.asarray(material.E, float), (n,))
    nu = np.broadcast_to(np.asarray(material.nu, float), (n,))
    G = E / (2.0 * (1.0 + nu))
    un = ut = 0.0
    for b, (i, j) in enumerate(np.asarray(pairs).tolist()):
        delta = radius[i] + radius[j] - float(np.linalg.norm(x[j] - x[i]))
        if delta <= 0:
            continue
        Es = 1.0 / ((1 - nu[i] ** 2) / E[i] + (1 - nu[j] ** 2) / E[j])
        Rs = 1.0 / (1.0 / radius[i] + 1.0 / radius[j])
        un += 8.0 / 15.0 * Es * math.sqrt(Rs) * delta**2.5
        if material.friction is not None:
            Gs = 1.0 / ((2 - nu[i]) / G[i] + (2 - nu[j]) / G[j])
            ut += 0.5 * 8.0 * Gs * math.sqrt(Rs * delta) * float(xi[b] @ xi[b])
    return un, ut


# ---------------------------------------------------------------------- the field
def _pair_keys(pairs: np.ndarray, n: int) -> np.ndarray:
    """Sorted unique int64 keys min * n + max of (k, 2) pairs."""
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return np.unique(np.minimum(p[:, 0], p[:, 1]) * n + np.maximum(p[:, 0], p[:, 1]))


def _exclusion_csr(keys: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR (ptr (n+1,), partners) of the excluded pairs ``keys``, both directions."""
    a, b = keys // n, keys % n
    ends = np.concatenate([a, b])
    other = np.concatenate([b, a])
    order = np.argsort(ends, kind="stable")
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(ends, minlength=n), out=ptr[1:])
    return ptr, np.ascontiguousarray(other[order], dtype=np.int64)


class ContactField:
    """Hertz(-Mindlin) contacts between the unbonded particles, with a Verlet neighbour list.

    Parameters
    ----------
    radius : (n,) sphere radii, m
    material : :class:`ContactMaterial` (E, nu per particle; friction mu or None)
    skin : Verlet skin, m (default :data:`DEFAULT_SKIN` mean radii)
    bonded : (k, 2) pairs that do not interact by contact (the alive bonds), or None
    parallel : the per-pair parallel kernel and the race-free gather instead of the serial kernel

    Use: :meth:`add_forces` once per step, at the force evaluation (it rebuilds the list when
    needed and advances the tangential histories); :meth:`set_bonded` after bonds break;
    :meth:`energy` for the budget. Counters: :attr:`rebuilds`, :attr:`n_pairs`, :attr:`n_contacts`,
    :attr:`rebuild_time` and :attr:`force_time` (s, accumulated).

    Measured (``python -m dem_solver.contacts 10000 1500``, :func:`bench_contacts`: a packed box of
    10^4 spheres, no bonds, 0.2 % compression released; 2-core machine shared with other runs, load
    average 8-10): ~40 000 candidate pairs, 250-960 contacts; serial force pass 0.14 ms (median;
    ~4 ns per candidate pair), 0.17 ms with friction; a rebuild 9-17 ms (the cooker's cell grid,
    ~1 us per particle), 13 rebuilds in 1500 steps: 30-36 % of the contact time here, and well under
    1 % of a bonded step (the bond kernel takes ~1.4 ms per 3 * 10^4 bonds). The parallel pass (per
    pair, then gather) took 0.31 ms on one thread and 0.33 ms on two: it writes and gathers every
    candidate pair while the serial pass only touches the few in contact, and on busy cores the
    threads wait for each other; the serial kernel is the default.
    """

    def __init__(self, radius: np.ndarray, material: ContactMaterial, *, skin: float | None = None,
                 bonded: np.ndarray | None = None, parallel: bool = False):
        self.radius = np.ascontiguousarray(radius, dtype=float)
        if self.radius.ndim != 1 or np.any(self.radius <= 0):
            raise ValueError("radius must be (n,) and > 0")
        self.n = n = self.radius.shape[0]
        self.material = material
        self._c_e, self._c_g = material.compliances(n)
        self.friction = material.friction is not None
        self.mu = float(material.friction) if self.friction else 0.0
        self.skin = float(DEFAULT_SKIN * np.mean(self.radius)) if skin is None else float(skin)
        if not (np.isfinite(self.skin) and self.skin > 0):
            raise ValueError(f"skin must be > 0 (m), got {skin!r}")
        self.parallel = bool(parallel)
        self.rebuilds = 0
        self.n_contacts = 0
        self.rebuild_time = 0.0
        self.force_time = 0.0
        self.pairs = np.zeros((0, 2), np.int64)
        self.xi = np.zeros((0, 3))
        self._x_build: np.ndarray | None = None
        self._x_last: np.ndarray | None = None
        self._buf = np.empty((8 * n + 16, 2), np.int64)
        self._excl_keys: np.ndarray | None = np.zeros(0, np.int64)
        self._last_bonded: np.ndarray | None = None
        self._excl = (np.zeros(n + 1, np.int64), np.zeros(0, np.int64))
        if bonded is not None:
            self.set_bonded(bonded)

    # ------------------------------------------------------------------ list
    @property
    def n_pairs(self) -> int:
        """Candidate pairs in the current list."""
        return int(self.pairs.shape[0])

    def _grid(self, x: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        cell = 2.0 * float(reach.max())
        lo, hi = x.min(axis=0), x.max(axis=0)
        # bounded cell count when fragments spread the bounding box: larger cells, still >= 2 reach
        span = hi - lo + 2.0 * cell
        cap = 4 * self.n + 64
        ncell = float(np.prod(np.ceil(span / cell)))
        if ncell > cap:
            cell *= (ncell / cap) ** (1.0 / 3.0) * 1.01
        glo = np.ascontiguousarray(lo - cell, dtype=float)
        dims = np.maximum(np.ceil((hi + cell - glo) / cell).astype(np.int64), 1)
        return glo, cell, np.ascontiguousarray(dims, dtype=np.int64)

    def rebuild(self, x: np.ndarray) -> None:
        """Build the list at x (n, 3): unbonded pairs within R_i + R_j + skin, histories carried over."""
        t0 = time.perf_counter()
        x = np.ascontiguousarray(x, dtype=float)
        reach = self.radius + 0.5 * self.skin
        glo, cell, dims = self._grid(x, reach)
        while True:
            m = build_pairs(x, reach, glo, cell, dims, self._buf)
            if m <= len(self._buf):
                break
            self._buf = np.empty((int(1.25 * m) + 16, 2), np.int64)
        out = np.empty((m, 2), np.int64)
        k = filter_pairs(self._buf, m, self._excl[0], self._excl[1], out)
        self._set_pairs(np.ascontiguousarray(out[:k]))
        self._x_build = x.copy()
        self.rebuilds += 1
        self.rebuild_time += time.perf_counter() - t0

    def _set_pairs(self, pairs: np.ndarray) -> None:
        """Replace the list by ``pairs`` (sorted by (i, j)), carrying the histories, refreshing the incidence."""
        xi = np.zeros((pairs.shape[0], 3))
        if self.friction and self.pairs.shape[0]:
            carry_history(self.pairs, self.xi, pairs, xi)
        self.pairs, self.xi = pairs, xi
        if self.parallel:
            m = pairs.shape[0]
            self._inc = (np.empty(self.n + 1, np.int64), np.empty(2 * m, np.int64), np.empty(2 * m, np.int64))
            pair_incidence(pairs, self.n, *self._inc)
            self._fp = np.zeros((m, 3))
            self._tp = np.zeros((m, 2, 3))

    def needs_rebuild(self, x: np.ndarray) -> bool:
        """True when no list exists or some particle moved by more than skin / 2 since the last build."""
        if self._x_build is None:
            return True
        return max_displacement2(x, self._x_build) > (0.5 * self.skin) ** 2

    def update(self, x: np.ndarray) -> bool:
        """Rebuild the list if :meth:`needs_rebuild`; returns whether it did."""
        if self.needs_rebuild(x):
            self.rebuild(x)
            return True
        return False

    def set_bonded(self, pairs: np.ndarray) -> None:
        """The pairs (k, 2) that must not interact by contact: the alive bonds, e.g. ``bonds.pairs[alive]``.

        Updates the current list in place of a rebuild: pairs no longer bonded that lie within
        R_i + R_j + skin at the build positions join it (zero history), newly bonded pairs leave
        it; the list is then the one a rebuild at the build positions would give. The same array
        as the last call costs one comparison; any change sorts every bond (15 ms at 3 * 10^4
        bonds): when bonds only break, :meth:`release` the broken ones instead.
        """
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        last = self._last_bonded
        if last is not None and last.shape == pairs.shape and np.array_equal(last, pairs):
            return
        keys = _pair_keys(pairs, self.n)
        if keys.size and (keys[0] < 0 or keys[-1] >= self.n * self.n or np.any(keys // self.n == keys % self.n)):
            raise ValueError("bonded pairs must hold distinct particle indices in [0, n)")
        old = self._exclusion_keys()
        self._last_bonded = pairs.copy()
        if keys.shape == old.shape and np.array_equal(keys, old):
            return
        self._excl_keys = keys
        self._excl = _exclusion_csr(keys, self.n)
        if self._x_build is None:
            return
        n = self.n
        freed = np.setdiff1d(old, keys, assume_unique=True)
        added = np.setdiff1d(keys, old, assume_unique=True)
        cur = self.pairs[:, 0] * n + self.pairs[:, 1]
        if added.size:
            cur = cur[~np.isin(cur, added, assume_unique=True)]
        near = self._within_reach(freed)
        if near.size:
            cur = np.union1d(cur, near)
        if added.size or near.size:
            self._set_pairs(np.ascontiguousarray(np.stack([cur // n, cur % n], axis=1), dtype=np.int64))

    def release(self, pairs: np.ndarray) -> int:
        """Bonds that just broke (k, 2): their pairs may now touch. The fast form of :meth:`set_bonded`
        when bonds only break (O(k) plus one pass over the list when a freed pair is within reach);
        the list is then the one a rebuild at the build positions would give. Returns how many of
        the pairs were excluded (bonded) before."""
        p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if not p.size:
            return 0
        a = np.ascontiguousarray(np.minimum(p[:, 0], p[:, 1]))
        b = np.ascontiguousarray(np.maximum(p[:, 0], p[:, 1]))
        if a.min() < 0 or b.max() >= self.n or np.any(a == b):
            raise ValueError("released pairs must hold distinct particle indices in [0, n)")
        found = np.zeros(len(a), np.bool_)
        unexclude(self._excl[0], self._excl[1], a, b, found)
        if not found.any():
            return 0
        self._excl_keys = None                     # derived from the CSR again when needed
        self._last_bonded = None
        near = self._within_reach(np.unique(a[found] * self.n + b[found]))
        if near.size:
            n = self.n
            cur = self.pairs[:, 0] * n + self.pairs[:, 1]
            cur = np.insert(cur, np.searchsorted(cur, near), near)
            self._set_pairs(np.ascontiguousarray(np.stack([cur // n, cur % n], axis=1), dtype=np.int64))
        return int(np.count_nonzero(found))

    def _within_reach(self, keys: np.ndarray) -> np.ndarray:
        """The pair keys among ``keys`` (sorted) within R_i + R_j + skin at the build positions."""
        if self._x_build is None or not keys.size:
            return keys[:0]
        i, j = keys // self.n, keys % self.n
        d = np.linalg.norm(self._x_build[j] - self._x_build[i], axis=1)
        return keys[d < self.radius[i] + self.radius[j] + self.skin]

    def _exclusion_keys(self) -> np.ndarray:
        """Sorted keys of the excluded pairs (from the CSR after :meth:`release`)."""
        if self._excl_keys is None:
            ptr, idx = self._excl
            ends = np.repeat(np.arange(self.n, dtype=np.int64), np.diff(ptr))
            keep = idx > ends                      # each pair once; released entries are -1
            self._excl_keys = np.unique(ends[keep] * self.n + idx[keep])
        return self._excl_keys

    # ------------------------------------------------------------------ restart
    def save_state(self) -> dict:
        """The list and its history (checkpoint / restart): the candidate pairs in their order, the
        tangential springs, the build positions, the exclusions (bonds, with the released ones marked),
        the counters."""
        ptr, idx = self._excl
        return {"pairs": self.pairs.copy(), "xi": self.xi.copy(),
                "x_build": None if self._x_build is None else self._x_build.copy(),
                "excl_ptr": ptr.copy(), "excl_idx": idx.copy(), "rebuilds": int(self.rebuilds),
                "n_contacts": int(self.n_contacts)}

    def load_state(self, state: dict, x_last: np.ndarray | None = None) -> None:
        """Put back a :meth:`save_state`; ``x_last``: the positions array the next :meth:`energies` reads."""
        self._excl = (np.ascontiguousarray(state["excl_ptr"], dtype=np.int64),
                      np.ascontiguousarray(state["excl_idx"], dtype=np.int64))
        self._excl_keys = None
        self._last_bonded = None
        self.pairs = np.zeros((0, 2), np.int64)
        self._set_pairs(np.ascontiguousarray(state["pairs"], dtype=np.int64).reshape(-1, 2))
        self.xi = np.ascontiguousarray(state["xi"], dtype=float).reshape(-1, 3).copy()
        xb = state.get("x_build")
        self._x_build = None if xb is None else np.ascontiguousarray(xb, dtype=float).copy()
        self.rebuilds, self.n_contacts = int(state["rebuilds"]), int(state["n_contacts"])
        self._x_last = x_last

    # ------------------------------------------------------------------ forces, energy
    def add_forces(self, x: np.ndarray, v: np.ndarray, w: np.ndarray, f_out: np.ndarray, t_out: np.ndarray,
                   dt: float) -> int:
        """Add the contact forces (N) and torques (N m) at x to f_out, t_out (n, 3); returns the contacts.

        Rebuilds the list first when a particle moved by more than skin / 2. With friction, v and w
        (n, 3) are the mid-step velocities and the tangential histories advance by ``v_t dt``: call
        once per step. Without friction v, w and dt are not used.
        """
        self.update(x)
        t0 = time.perf_counter()
        self._x_last = x
        fr = self.friction
        if self.parallel:
            nc = contact_resultants(x, v, w, self.radius, self._c_e, self._c_g, self.pairs, self.xi, self.mu, fr,
                                    float(dt), self._fp, self._tp)
            scatter_contacts(*self._inc, self._fp, self._tp, fr, f_out, t_out)
        else:
            nc = contact_forces(x, v, w, self.radius, self._c_e, self._c_g, self.pairs, self.xi, self.mu, fr,
                                float(dt), f_out, t_out)
        self.n_contacts = int(nc)
        self.force_time += time.perf_counter() - t0
        return self.n_contacts

    def energies(self, x: np.ndarray | None = None) -> tuple[float, float]:
        """(Hertz elastic energy, tangential spring energy), J, at x (default: the array last given to
        :meth:`add_forces`, as it is now) with the current histories. x must be covered by the list
        (no particle moved by more than skin / 2 since the build)."""
        x = self._x_last if x is None else np.ascontiguousarray(x, dtype=float)
        if x is None:
            return 0.0, 0.0
        out = np.zeros(2)
        contact_energy(x, self.radius, self._c_e, self._c_g, self.pairs, self.xi, self.friction, out)
        return float(out[0]), float(out[1])

    def energy(self, x: np.ndarray | None = None) -> float:
        """Total contact energy (Hertz + tangential spring), J (see :meth:`energies`)."""
        un, ut = self.energies(x)
        return un + ut

    def stats(self) -> dict:
        """Counters: rebuilds, pairs, contacts, accumulated rebuild and force times (s)."""
        return {"rebuilds": self.rebuilds, "pairs": self.n_pairs, "contacts": self.n_contacts,
                "rebuild_time": self.rebuild_time, "force_time": self.force_time, "skin": self.skin}


# ---------------------------------------------------------------------- benchmark
def bench_contacts(n: int = 10_000, steps: int = 300, strain: float = 2e-3, friction: float | None = None,
                   seed: int = 0, threads: tuple[int, ...] = (1, 2)) -> dict:
    """Contact-force time per step, rebuild share and parallel speed-up on a packed box (no bonds).

    A box of ``n`` spheres (:func:`dem_solver.packing.pack`, cached; mean radius ~0.5 mm, silica
    contacts) with every bond removed is compressed affinely by ``strain`` about its centre and
    released: the free box expands, the contacts unload, particles move and the list is rebuilt
    as the skin requires. The same ``steps`` of velocity Verlet (contacts only, dt = 0.2 /
    sqrt(12 k_max / m_min) from the stiffest contact) run with the serial kernel and with the
    parallel kernel at each thread count in ``threads``. Returns a dict of the timings (ms per
    step: the whole :meth:`ContactField.add_forces`, list check and rebuilds included) and
    counters; nothing here is asserted (the machine is shared).
    """
    from dem_solver.geometry import Box
    from dem_solver.packing import pack

    side = (n * 4.0 / 3.0 * math.pi * (0.5e-3) ** 3 * 1.0625 / 0.63) ** (1.0 / 3.0)
    pk = pack(Box((0.0, 0.0, 0.0), (side, side, side)), n_particles=n, seed=seed, progress=False)
    rad = pk.radii
    mass = 2200.0 / 0.63 * 4.0 / 3.0 * math.pi * rad**3
    inertia = 0.4 * mass * rad**2
    c = pk.positions.mean(axis=0)
    x0 = np.ascontiguousarray(c + (1.0 - strain) * (pk.positions - c))
    mat = ContactMaterial(E=72.5e9, nu=0.17, friction=friction)
    probe = ContactField(rad, mat)
    probe.update(x0)
    i, j = probe.pairs[:, 0], probe.pairs[:, 1]
    delta = np.maximum(rad[i] + rad[j] - np.linalg.norm(x0[j] - x0[i], axis=1), 0.0)
    c_e, _ = mat.compliances(len(rad))
    rs = rad[i] * rad[j] / (rad[i] + rad[j])
    k_max = float(np.max(2.0 / (c_e[i] + c_e[j]) * np.sqrt(rs * delta)))
    dt = 0.2 / math.sqrt(12.0 * k_max / float(mass.min()))
    out = {"particles": len(rad), "strain": strain, "friction": friction, "steps": steps, "dt": dt,
           "mean_radius": float(rad.mean())}

    def run(parallel: bool) -> dict:
        cf = ContactField(rad, mat, parallel=parallel)
        x, v, w = x0.copy(), np.zeros_like(x0), np.zeros_like(x0)
        f, t = np.zeros_like(x0), np.zeros_like(x0)
        cf.add_forces(x, v, w, f, t, 0.0)                 # compiles, first build
        plain, rebuilt = [], []
        h = 0.5 * dt
        for _ in range(steps):
            v += h * f / mass[:, None]
            w += h * t / inertia[:, None]
            x += dt * v
            f.fill(0.0)
            t.fill(0.0)
            b0 = cf.rebuilds
            t0 = time.perf_counter()
            cf.add_forces(x, v, w, f, t, dt)
            (rebuilt if cf.rebuilds > b0 else plain).append(time.perf_counter() - t0)
            v += h * f / mass[:, None]
            w += h * t / inertia[:, None]
        # medians: robust to the other processes on a shared machine
        step = float(np.median(plain))
        build = [cf.rebuild_time / cf.rebuilds]
        for _ in range(5):
            t0 = time.perf_counter()
            cf.rebuild(x)
            build.append(time.perf_counter() - t0)
        build_ms = 1e3 * float(np.median(build))
        total = step * len(plain) + 1e-3 * build_ms * len(rebuilt)
        return {"ms_per_step": 1e3 * step, "ms_per_step_mean": 1e3 * float(np.mean(plain + rebuilt)),
                "rebuilds": len(rebuilt), "rebuild_ms": build_ms,
                "rebuild_share": 1e-3 * build_ms * len(rebuilt) / total,
                "pairs": cf.n_pairs, "contacts": cf.n_contacts}

    out["serial"] = run(False)
    old = numba.get_num_threads()
    try:
        for nt in threads:
            numba.set_num_threads(min(nt, numba.config.NUMBA_NUM_THREADS))
            out[f"parallel_{nt}"] = run(True)
    finally:
        numba.set_num_threads(old)
    for nt in threads:
        out[f"speedup_{nt}"] = out["serial"]["ms_per_step"] / out[f"parallel_{nt}"]["ms_per_step"]
    out["load_average"] = os.getloadavg()[0]
    return out


if __name__ == "__main__":  # python -m dem_solver.contacts [n] [steps]: the benchmark as JSON
    import json
    import sys

    args = [int(a) for a in sys.argv[1:3]]
    res = {"frictionless": bench_contacts(*args[:2])}
    res["friction"] = bench_contacts(*args[:2], friction=0.5)
    sys.stdout.write(json.dumps(res, indent=2) + "\n")
