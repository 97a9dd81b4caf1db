"""Calibration of the beam-bond parameters (E_mu, r_mu) by quasi-static virtual tension tests.

docs/physics.md section 1, "Calibration" and "Virial stress": the macroscopic
Young's modulus E of a bonded packing is linear in E_mu at fixed r_mu, and
its Poisson ratio nu depends on r_mu only (at fixed nu_mu and packing). So
the fit is a 1D root-find of nu(r_mu) = nu_target (Brent's method on a
bracket), then one scaling ``E_mu = E_mu_trial * E_target / E(E_mu_trial)``.
The curves depend on the packing: they are computed here on the project's
own packing (:func:`dem_solver.packing.pack`), never copied from the paper
(André et al. 2012 / the paper's Table 3: E_mu = 265 GPa, r_mu = 0.71 for
silica, E = 72.5 GPa, nu = 0.17, on their packing).

The virtual tension test
------------------------
* **Specimen**: a box ``2a x a x a`` (axis x) packed with ``n_particles``
  spheres (dispersion, seed, bond gap as given). The response is scale-free
  (forces scale as E_mu Rm^2, so E depends only on the packing's shape and
  on E_mu, r_mu, nu_mu), so ``a`` is a fixed 10 mm. Particles outside the
  largest bonded cluster (rattlers and any loose bonded cluster, ~0.5 %)
  are dropped, as :mod:`dem_solver.beam3d` does.
* **Boundary conditions** ("frictionless grips"): the particles whose centres
  lie within one mean diameter of an end face form the end slabs; only their
  *axial* displacement is prescribed, ``u_x = 0`` on the left slab and
  ``u_x = eps0 L`` on the right one. Their lateral displacements and every
  rotation are free, so the ends do not restrain the Poisson contraction
  (clamping them fully would stiffen the specimen and bias nu towards 0 near
  the ends). The homogeneous uniaxial-stress field ``u_x = eps x`` satisfies
  these conditions exactly, so they add no end disturbance of their own
  beyond the packing's discreteness. The three rigid motions they leave
  (translations y, z, rotation about x) are removed by pinning ``u_y, u_z``
  of the particle nearest the centre and ``u_z`` of the particle nearest a
  point a/4 from it along y: a statically determinate support, whose
  reactions vanish (to round-off) because the grip reactions are axial.
* **Surface correction**: the bonds with an end in the wall layer of the four
  lateral faces (centres closer than ``SURFACE_LAYER`` mean radii) get
  ``SURFACE_BOND_FACTOR`` E_mu (:func:`dem_solver.packing.surface_bond_factor`),
  exactly as the beams' lateral surface does (:mod:`dem_solver.beam3d`): the
  fit then describes the bulk and a surface layer that carries its share, so
  the moduli apply to tension, bending and torsion alike (without it the box's
  soft wall layer was folded into E_mu, right for tension only).
* **Solve**: small-strain linear elasticity with the linearised bond stiffness
  (:func:`dem_solver.bonds.assemble_stiffness`, dofs ``[ux, uy, uz, phix,
  phiy, phiz]`` per particle): partition into prescribed (c) and free (f)
  dofs, ``K_ff u_f = -K_fc u_c``, after a symmetric Jacobi scaling
  (translations and rotations have stiffnesses ~Rm^2 apart). One linear
  solve per parameter set is exact - no dynamic relaxation (the tests check
  it against one, with the nonlinear kernel). Direct: SuperLU in a geometric
  nested-dissection order (:func:`nested_dissection`). In the fit, each
  sample is factorised once and that factorisation preconditions conjugate
  gradients for every other r_mu (:meth:`TensionSpecimen.set_preconditioner`).
* **Measurements**, on the *gauge*: the particles whose centres are at least
  ``GAUGE_MARGIN`` mean radii inside the slabs' inner edges.

  - strain: the least-squares affine fit ``u = c + G x`` of the displacements
    of the gauge particles deeper than ``LATERAL_MARGIN`` mean radii from the
    lateral faces; ``eps = sym(G)``; ``nu = -(eps_yy + eps_zz) / (2 eps_xx)``;
  - virial stress (docs/physics.md section 1): ``sigma = (1/V_G) sum_b w_b sym(r_b (x) f_b)``
    over the bonds b, ``r_b = x_j - x_i``, ``f_b`` the force the bond exerts
    on its end i (minus the force on j; along +r_b in tension), w_b = 1 when
    both ends are in the gauge, 1/2 when one is (the particle form
    ``(1/(2V)) sum_i sum_j`` counts each bond twice), V_G = A * (gauge
    length between the bounding planes);
    ``E = sigma_xx / eps_xx``;
  - the same with the per-particle volumes of docs/physics.md section 1 ``V_i = (4/3 pi R_i^3) /
    compactness`` instead of V_G (``sigma_virial_particles``);
  - reaction: F = the sum of the axial reactions of the right slab,
    ``E_reaction = (F / A) / eps_xx``, A = a^2.

  Every section carries the axial force F exactly (equilibrium), so the
  gauge virial equals F/A up to the crossing bonds at the two gauge planes
  (counted half, whatever their fraction inside: zero mean, small scatter);
  the per-particle form also carries the ratio of the gauge's compactness to
  the whole specimen's (the loose layers along the walls).

Measured (2-core reference machine, dispersion 0.25, bond gap 1e-2, nu_mu 0.3,
targets E = 72.5 GPa, nu = 0.17; times with the packings cached - packing
10^4 spheres takes 15 s more each)::

    particles  samples  E_mu (GPa)  r_mu    fresh-sample E error        fresh nu error     time
    3000       1        230.4       0.7265  -1.0 ... -2.7 % (seeds 1-5)  -0.003 ... -0.010  7 s
    10^4       1        242.2       0.7018  -0.5 ... -2.3 % (seeds 1-6)  -0.004 ... -0.000  36 s
    10^4       3        247.2       0.6987  -0.6 ... -1.5 % (seeds 3-6)  -0.003 ... +0.001  101 s

With the surface correction (calibration-2, the lines above are without it):
10^4 particles, 3 samples: E_mu = 232.5 GPa, r_mu = 0.6994; fresh sample (seed 3):
E -0.46 %, nu +0.001 (the box's stiffened wall layer carries 6 % of E_mu).
With the packings brought to the overlap band (packing-2): E_mu = 233.3 GPa,
r_mu = 0.6999; fresh sample (seed 3): E -0.52 %, nu +0.0011 (273 s in all).

nu(r_mu) at 10^4: 0.356 (r_mu 0.2), 0.170 (0.70), 0.147 (0.77), -0.065 (1.5).
The gauge virial and F/A agree within 0.3 %; a fresh-sample test at 10^4
(one direct solve, 60k dofs) takes 13 s. The sample-to-sample scatter of E
at fixed bond parameters is ~0.6 % (1 sd; 0.8 % with seed 0, the stiffest
of seeds 0-6) at both 3000 and 10^4 particles: it does not shrink with the
size here, so a one-sample fit carries its sample's deviation to every
other packing; ``n_samples`` fits the mean of several.

Cache: ``<dir>/calibration-<hash>.json`` with the hash of every input (the
packings' cache keys, bond gap, nu_mu, the targets, the bracket, the test
constants, :data:`CODE_VERSION`); ``dir`` is ``cache_dir`` if given (the
packing is cached there too), else ``$BDCOUPLE_CACHE``, else
``~/.cache/bdcouple/calibration``.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import brentq
from tqdm import tqdm

from common.errors import BdcoupleError
from dem_solver import packing as _packing
from dem_solver.keyed_json import CachedRecord, read_keyed, write_keyed
# the specimen's names, importable from here too
from dem_solver.tension_specimen import (ASPECT, GAUGE_MARGIN, LATERAL_MARGIN, SIDE, SLAB, STRAIN,  # noqa: F401
                                        TensionResult, TensionSpecimen, largest_bonded_cluster, nested_dissection,
                                        specimen_domain)

log = logging.getLogger(__name__)

#: bump when the test or the fit changes: it is part of the cache key
CODE_VERSION = "calibration-2"   # 2: the wall layer's surface correction (packing.surface_bond_factor)

R_MU_BRACKET = (0.2, 1.5)   # r_mu search interval
PACK_COMPACTNESS = 0.63     # packing target and overlap limit (the cooker's defaults, explicit for the cache key)
PACK_OVERLAP_LIMIT = 2e-3
NU_TOL = 1e-5               # root-finding tolerance on nu (well below the 0.02 requirement)


# ---------------------------------------------------------------------- errors
class CalibrationError(BdcoupleError):
    """The calibration cannot reach its targets with this packing and these fixed parameters."""

    exit_code = 2


class UnreachableTarget(CalibrationError):
    """``nu_target`` lies outside the range of nu(r_mu) over the search bracket."""

    def __init__(self, nu_target: float, nu_range: tuple[float, float], r_mu_range: tuple[float, float],
                 nu_mu: float):
        self.nu_target = nu_target
        self.nu_range = nu_range
        self.r_mu_range = r_mu_range
        self.nu_mu = nu_mu
        super().__init__(
            f"nu_target = {nu_target:g} is unreachable with nu_mu = {nu_mu:g} on this packing: "
            f"nu(r_mu) spans [{nu_range[0]:.4f}, {nu_range[1]:.4f}] for r_mu in "
            f"[{r_mu_range[0]:g}, {r_mu_range[1]:g}] (nu decreases as r_mu grows)")


# ---------------------------------------------------------------------- results
@dataclass(frozen=True)
class SampleFit:
    """One fitting sample, tested with the calibrated parameters (SI units).

    seed; n_used particles (after dropping the unbonded ones); n_bonds;
    compactness (all packed particles / box volume); coordination (2 n_bonds / n_used);
    E (virial, Pa), nu, E_reaction ((F/A)/eps_xx, Pa), virial_vs_reaction (sigma_virial / (F/A) - 1).
    """

    seed: int
    n_used: int
    n_bonds: int
    compactness: float
    coordination: float
    E: float
    nu: float
    E_reaction: float
    virial_vs_reaction: float


@dataclass(frozen=True)
class Calibration(CachedRecord):
    """Calibrated bond parameters and how they were obtained (SI units).

    Attributes
    ----------
    E_target, nu_target : the macroscopic targets (Pa, -)
    E_mu, r_mu, nu_mu : the calibrated beam modulus (Pa), dimensionless beam
        radius, and the fixed beam Poisson ratio
    E, nu : measured with (E_mu, r_mu) on the fitting sample (virial E, Pa;
        the mean over the fitting samples when there are several): E equals
        E_target to round-off by construction, nu equals nu_target to
        :data:`NU_TOL`
    E_reaction : (F/A)/eps_xx, the same way, Pa
    samples : one :class:`SampleFit` per fitting sample (seeds seed, seed + 1, ...)
    n_particles : requested particle count per sample
    dispersion, seed, bond_gap : packing parameters (seed of the first sample)
    specimen : (3,) box size, m
    strain : prescribed nominal axial strain
    r_mu_bracket : the search interval
    curve : ((r_mu, nu, E / E_mu), ...) every evaluation of the fit, in order (sample means)
    timings : s: "packing", "factorisation", "fit" (all solves), "solves", "solve_mean", "total"
    from_cache : True when read from the calibration cache
    """

    E_target: float
    nu_target: float
    E_mu: float
    r_mu: float
    nu_mu: float
    E: float
    nu: float
    E_reaction: float
    samples: tuple[SampleFit, ...]
    n_particles: int
    dispersion: float
    seed: int
    bond_gap: float
    specimen: tuple[float, float, float]
    strain: float
    r_mu_bracket: tuple[float, float]
    curve: tuple[tuple[float, float, float], ...]
    timings: dict = field(default_factory=dict)
    from_cache: bool = False

    @property
    def seeds(self) -> tuple[int, ...]:
        """Seeds of the fitting samples."""
        return tuple(smp.seed for smp in self.samples)

    @classmethod
    def from_json(cls, d: dict) -> "Calibration":
        d = dict(d)
        d["samples"] = tuple(SampleFit(**smp) for smp in d["samples"])
        d["specimen"] = tuple(d["specimen"])
        d["r_mu_bracket"] = tuple(d["r_mu_bracket"])
        d["curve"] = tuple(tuple(c) for c in d["curve"])
        return cls(**d, from_cache=True)


@dataclass(frozen=True)
class CalibrationCheck:
    """The tension test with calibrated parameters on a fresh packing (a different seed).

    Attributes
    ----------
    seed : packing seed of the fresh sample
    E, nu : measured there (virial E, Pa)
    E_reaction : (F/A)/eps_xx there, Pa
    E_error : E / E_target - 1;  nu_error : nu - nu_target
    result : the full :class:`TensionResult`
    timings : s: "packing", "solve", "total"
    """

    seed: int
    E: float
    nu: float
    E_reaction: float
    E_error: float
    nu_error: float
    result: TensionResult
    timings: dict


# ---------------------------------------------------------------------- packing, cache
def _check_targets(E_target: float, nu_target: float, nu_mu: float, bracket: tuple[float, float]) -> None:
    if not (math.isfinite(E_target) and E_target > 0):
        raise ValueError(f"E_target must be a finite modulus > 0 (Pa), got {E_target!r}")
    if not (math.isfinite(nu_target) and -1.0 < nu_target < 0.5):
        raise ValueError(f"nu_target must lie in (-1, 0.5), got {nu_target!r}")
    if not (math.isfinite(nu_mu) and -1.0 < nu_mu < 0.5):
        raise ValueError(f"nu_mu must lie in (-1, 0.5), got {nu_mu!r}")
    if not (len(bracket) == 2 and 0 < bracket[0] < bracket[1] and math.isfinite(bracket[1])):
        raise ValueError(f"r_mu_bracket must be (lo, hi) with 0 < lo < hi, got {bracket!r}")


def _pack_specimen(n_particles: int, dispersion: float, seed: int, bond_gap: float, cache_dir, progress: bool
                   ) -> tuple[TensionSpecimen, "_packing.Packing", float]:
    domain = specimen_domain()
    t0 = time.perf_counter()
    pk = _packing.pack(domain, n_particles=n_particles, dispersion=dispersion, seed=seed, bond_gap=bond_gap,
                       target_compactness=PACK_COMPACTNESS, overlap_limit=PACK_OVERLAP_LIMIT, cache_dir=cache_dir,
                       progress=progress)
    spec = TensionSpecimen.from_packing(pk, domain, STRAIN)
    return spec, pk, time.perf_counter() - t0


def default_cache_dir() -> Path:
    """``$BDCOUPLE_CACHE`` if set, else ``~/.cache/bdcouple/calibration``."""
    env = os.environ.get("BDCOUPLE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "bdcouple" / "calibration"


def cache_key(E_target: float, nu_target: float, n_particles: int, dispersion: float, seed: int, bond_gap: float,
              nu_mu: float, bracket: tuple[float, float], n_samples: int = 1) -> tuple[dict, str]:
    """The calibration cache key (every input, the packings' keys, the test constants) and its hash."""
    pkeys = [_packing.cache_key(specimen_domain(), int(n_particles), None, dispersion, seed + k, PACK_COMPACTNESS,
                                PACK_OVERLAP_LIMIT)[0] for k in range(n_samples)]
    key = {"code": CODE_VERSION, "packings": pkeys, "bond_gap": repr(float(bond_gap)), "nu_mu": repr(float(nu_mu)),
           "E_target": repr(float(E_target)), "nu_target": repr(float(nu_target)),
           "bracket": [repr(float(b)) for b in bracket],
           "constants": {k: repr(float(v)) for k, v in dict(SIDE=SIDE, ASPECT=ASPECT, SLAB=SLAB,
                                                                GAUGE_MARGIN=GAUGE_MARGIN,
                                                                LATERAL_MARGIN=LATERAL_MARGIN, STRAIN=STRAIN,
                                                                NU_TOL=NU_TOL,
                                                                SURFACE_LAYER=_packing.SURFACE_LAYER,
                                                                SURFACE_BOND_FACTOR=_packing.SURFACE_BOND_FACTOR
                                                                ).items()}}
    return key, hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


def _load(path: Path, key: dict) -> Calibration | None:
    return read_keyed(path, key, "calibration", Calibration.from_json, "calibration")


def _save(path: Path, key: dict, cal: Calibration) -> None:
    write_keyed(path, key, "calibration", cal.to_json(), "calibration")


# ---------------------------------------------------------------------- the fit
def calibrate(E_target: float, nu_target: float, *, n_particles: int = 10000, dispersion: float = 0.25,
              seed: int = 0, bond_gap: float = 0.01, nu_mu: float = 0.3, cache_dir: str | os.PathLike | None = None,
              progress: bool = True, n_samples: int = 3, r_mu_bracket: tuple[float, float] = R_MU_BRACKET,
              cache: bool = True) -> Calibration:
    """Bond parameters (E_mu, r_mu) giving the macroscopic (E_target, nu_target) on the project's packing.

    Parameters
    ----------
    E_target : macroscopic Young's modulus, Pa;  nu_target : macroscopic Poisson ratio
    n_particles, dispersion, seed, bond_gap : the packing of the tension
        specimen (:func:`dem_solver.packing.pack`; >= 10^4 particles for a
        calibration used in production, fewer in tests)
    nu_mu : the fixed beam Poisson ratio (it sets the torsional rigidity only)
    cache_dir : folder of the packing and calibration caches (see the module docstring)
    progress : progress bars on stderr
    n_samples : fit the mean response of this many packings (seeds seed, seed + 1, ...);
        1 = fit one sample exactly. The sample-to-sample scatter of E is
        ~0.6-0.8 % (1 sd, measured over 7 seeds at 10^4 particles), so a
        one-sample fit carries its sample's deviation to every other
        packing (module docstring: 2 of 6 fresh samples off by > 2 % with
        n_samples = 1 and seed 0, none of 4 with n_samples = 3)
    r_mu_bracket : r_mu search interval
    cache : False skips the calibration cache (the packing cache is still used)

    Method: nu(r_mu) at the bracket ends; :class:`UnreachableTarget` if
    nu_target is not between them; Brent's method for nu(r_mu) = nu_target
    (tolerance :data:`NU_TOL` on nu); E_mu = E_target / (E / E_mu) at that
    r_mu (E is linear in E_mu); a last test with (E_mu, r_mu) gives the
    fitted E (= E_target to round-off) and nu. Each sample's stiffness is
    factorised once (at the bracket's geometric midpoint) and preconditions
    the CG solves of every other r_mu.
    """
    bracket = (float(r_mu_bracket[0]), float(r_mu_bracket[1]))
    _check_targets(E_target, nu_target, nu_mu, bracket)
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    t_start = time.perf_counter()
    key, digest = cache_key(E_target, nu_target, n_particles, dispersion, seed, bond_gap, nu_mu, bracket, n_samples)
    path = Path(cache_dir if cache_dir is not None else default_cache_dir()) / f"calibration-{digest}.json"
    if cache and path.exists():
        hit = _load(path, key)
        if hit is not None:
            log.info("calibration loaded from %s", path)
            return hit
    E_trial = float(E_target)              # nu does not depend on E_mu; any trial modulus does
    r0 = math.sqrt(bracket[0] * bracket[1])
    specs, packs, t_pack, t_factor = [], [], 0.0, 0.0
    for k in range(n_samples):
        spec, pk, tp = _pack_specimen(n_particles, dispersion, seed + k, bond_gap, cache_dir, progress)
        t0 = time.perf_counter()
        # one factorisation per sample; every test of the fit is then a short PCG
        spec.set_preconditioner(spec.bonds(E_trial, r0, nu_mu))
        t_factor += time.perf_counter() - t0
        t_pack += tp
        specs.append(spec)
        packs.append(pk)
    curve: list[tuple[float, float, float]] = []
    solve_times: list[float] = []
    t_fit = time.perf_counter()
    with tqdm(desc=f"calibrating on {n_samples} x {n_particles} particles", file=sys.stderr,
              disable=not progress, unit="test") as bar:
        def run(E_mu: float, r_mu: float) -> list[TensionResult]:
            out = [spec.test(E_mu, r_mu, nu_mu) for spec in specs]
            solve_times.extend(res.solve_time for res in out)
            bar.update(1)
            return out

        tested: dict[float, float] = {}

        def nu_of(r_mu: float) -> float:
            if r_mu in tested:                     # brentq re-evaluates the bracket ends
                return tested[r_mu]
            res = run(E_trial, r_mu)
            nu, ratio = float(np.mean([t.nu for t in res])), float(np.mean([t.E for t in res])) / E_trial
            curve.append((float(r_mu), nu, ratio))
            bar.set_postfix_str(f"r_mu={r_mu:.4f} nu={nu:.4f}")
            log.debug("r_mu = %.6f: nu = %.6f, E/E_mu = %.6f", r_mu, nu, ratio)
            tested[r_mu] = nu - nu_target
            return tested[r_mu]

        g_lo, g_hi = nu_of(bracket[0]), nu_of(bracket[1])
        if g_lo * g_hi > 0:
            nus = (curve[0][1], curve[1][1])
            raise UnreachableTarget(nu_target, (min(nus), max(nus)), bracket, nu_mu)
        # |d nu / d r_mu| < 0.5 over the bracket (measured), so xtol = NU_TOL / 2 gives nu to NU_TOL
        r_mu = float(brentq(nu_of, bracket[0], bracket[1], xtol=0.5 * NU_TOL, rtol=4 * np.finfo(float).eps,
                            maxiter=60))
        nu_of(r_mu)
        ratio = next(c[2] for c in reversed(curve) if c[0] == r_mu)
        E_mu = float(E_target / ratio)
        final = run(E_mu, r_mu)
    for spec in specs:
        spec.set_preconditioner(None)
    t_fit = time.perf_counter() - t_fit
    samples = tuple(SampleFit(seed=seed + k, n_used=res.n, n_bonds=res.n_bonds, compactness=float(pk.compactness),
                              coordination=2.0 * res.n_bonds / res.n, E=res.E, nu=res.nu, E_reaction=res.E_reaction,
                              virial_vs_reaction=res.virial_vs_reaction)
                    for k, (res, pk) in enumerate(zip(final, packs)))
    cal = Calibration(
        E_target=float(E_target), nu_target=float(nu_target), E_mu=E_mu, r_mu=r_mu, nu_mu=float(nu_mu),
        E=float(np.mean([s_.E for s_ in samples])), nu=float(np.mean([s_.nu for s_ in samples])),
        E_reaction=float(np.mean([s_.E_reaction for s_ in samples])), samples=samples,
        n_particles=int(n_particles), dispersion=float(dispersion), seed=int(seed), bond_gap=float(bond_gap),
        specimen=tuple(float(v) for v in specs[0].size), strain=STRAIN, r_mu_bracket=bracket, curve=tuple(curve),
        timings={"packing": t_pack, "factorisation": t_factor, "fit": t_fit, "solves": len(solve_times),
                 "solve_mean": float(np.mean(solve_times)), "total": time.perf_counter() - t_start})
    log.info("calibrated on %d x %d particles: E_mu = %.4g Pa, r_mu = %.4f (nu_mu = %g) -> E = %.4g Pa, nu = %.4f "
             "(%d solves, %.1f s)", n_samples, n_particles, E_mu, r_mu, nu_mu, cal.E, cal.nu, len(solve_times), t_fit)
    if cache:
        _save(path, key, cal)
    return cal


def verify_calibration(cal: Calibration, seed: int | None = None, *, n_particles: int | None = None,
                       cache_dir: str | os.PathLike | None = None, progress: bool = True) -> CalibrationCheck:
    """The tension test with ``cal``'s (E_mu, r_mu, nu_mu) on a fresh packing.

    Same specimen, particle count (unless ``n_particles``), dispersion and
    bond gap as the fit; the default seed is the first one after the fitting
    samples' (``cal.seed + len(cal.samples)``); a fitting seed is refused at
    the fitting size (that is not a fresh sample).
    """
    seed = cal.seed + len(cal.samples) if seed is None else int(seed)
    n = cal.n_particles if n_particles is None else int(n_particles)
    if seed in cal.seeds and n == cal.n_particles:
        raise ValueError(f"seed {seed} is one of the fitting samples {cal.seeds}: a fresh sample needs another seed")
    t0 = time.perf_counter()
    spec, _, t_pack = _pack_specimen(n, cal.dispersion, seed, cal.bond_gap, cache_dir, progress)
    res = spec.test(cal.E_mu, cal.r_mu, cal.nu_mu)
    log.info("fresh sample (seed %d, %d particles): E = %.4g Pa (%+.2f %%), nu = %.4f (%+.4f)", seed, spec.n,
             res.E, 100 * (res.E / cal.E_target - 1), res.nu, res.nu - cal.nu_target)
    return CalibrationCheck(seed=seed, E=res.E, nu=res.nu, E_reaction=res.E_reaction,
                            E_error=res.E / cal.E_target - 1.0, nu_error=res.nu - cal.nu_target, result=res,
                            timings={"packing": t_pack, "solve": res.solve_time, "total": time.perf_counter() - t0})


def format_calibration(cal: Calibration, check: CalibrationCheck | None = None) -> str:
    """A markdown summary: targets, calibrated parameters, the fitting sample(s) and the fresh-sample check."""
    GPa = 1e-9
    sx, sy, sz = (1e3 * v for v in cal.specimen)
    lines = [
        "## DEM bond calibration",
        "",
        f"Tension specimen: box {sx:g} x {sy:g} x {sz:g} mm, {cal.n_particles} particles requested; "
        f"dispersion {cal.dispersion:g}, bond gap {cal.bond_gap:g} Rm; axial strain {cal.strain:g}, "
        f"grips on the axial displacement only; fitting seed(s) {', '.join(map(str, cal.seeds))}.",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| E target | {cal.E_target * GPa:.4g} GPa |",
        f"| nu target | {cal.nu_target:.4f} |",
        f"| **E_mu** | **{cal.E_mu * GPa:.4g} GPa** |",
        f"| **r_mu** | **{cal.r_mu:.4f}** |",
        f"| nu_mu (fixed) | {cal.nu_mu:g} |",
        f"| E fitted (virial{', mean' if len(cal.samples) > 1 else ''}) | {cal.E * GPa:.4g} GPa "
        f"({100 * (cal.E / cal.E_target - 1):+.3f} %) |",
        f"| E fitted (reaction F/A) | {cal.E_reaction * GPa:.4g} GPa "
        f"({100 * (cal.E_reaction / cal.E_target - 1):+.2f} %) |",
        f"| nu fitted | {cal.nu:.4f} ({cal.nu - cal.nu_target:+.4f}) |",
    ]
    if check is not None:
        r = check.result
        lines += [
            f"| fresh sample (seed {check.seed}, {r.n} particles): E | {check.E * GPa:.4g} GPa "
            f"({100 * check.E_error:+.2f} %) |",
            f"| fresh sample: E reaction | {check.E_reaction * GPa:.4g} GPa "
            f"({100 * (check.E_reaction / cal.E_target - 1):+.2f} %) |",
            f"| fresh sample: nu | {check.nu:.4f} ({check.nu_error:+.4f}; nu_y {r.nu_y:.4f}, nu_z {r.nu_z:.4f}) |",
        ]
    lines += ["", "| fitting sample (seed) | particles | bonds | coordination | compactness | E (GPa) | nu | "
                  "virial / (F/A) - 1 |", "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {smp.seed} | {smp.n_used} | {smp.n_bonds} | {smp.coordination:.3f} | {smp.compactness:.4f} | "
              f"{smp.E * GPa:.4g} | {smp.nu:.4f} | {100 * smp.virial_vs_reaction:+.2f} % |" for smp in cal.samples]
    t = cal.timings
    nan = float("nan")
    lines += ["", f"Timings: packing {t.get('packing', nan):.1f} s, factorisation {t.get('factorisation', nan):.1f} s, "
                  f"fit {t.get('fit', nan):.1f} s ({t.get('solves', 0)} solves, {t.get('solve_mean', nan):.2f} s "
                  f"each), total {t.get('total', nan):.1f} s" + (" (now read from the cache)" if cal.from_cache else "")
              + (f"; fresh sample {check.timings['total']:.1f} s" if check is not None else "") + "."]
    lines += ["", "nu(r_mu) during the fit: " + ", ".join(f"{r:.4f}: {nu:.4f}" for r, nu, _ in sorted(cal.curve))]
    return "\n".join(lines)
