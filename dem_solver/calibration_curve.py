"""The calibration curve of a packing family: the bond parameters for any material, from one fit.

At fixed packing and ``nu_mu`` the macroscopic Poisson ratio depends on ``r_mu`` alone and
the Young's modulus is linear in ``E_mu`` (docs/physics.md section 1, "Calibration"), so two
curves over ``r_mu`` describe every material the family can represent:

    nu(r_mu)            and            E / E_mu (r_mu).

They are measured once per family (dispersion, bond gap, nu_mu; the tension specimen of
:mod:`dem_solver.calibration`) by virtual tension tests on a grid of ``r_mu``
(:data:`R_MU_GRID`), cached as JSON beside the calibrations, and interpolated per scene
by cubic splines (nu against log r_mu, log(E/E_mu) against log r_mu: leave-one-out errors
below 1.2e-5 in nu and 5e-5 in E on the default family, at twice the grid spacing): ``r_mu``
solves nu(r_mu) = nu, then ``E_mu = E / (E/E_mu)(r_mu)``.
A scene's ``dem.E_mu = dem.r_mu = "auto"`` (the default) is resolved here
(:func:`resolve_dem`); explicit numbers are kept and their macroscopic (E, nu) predicted, so
a coupled run whose two models disagree is refused (:func:`check_coupled`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import brentq
from tqdm import tqdm

from common.errors import SceneError
from dem_solver import calibration as _cal
from dem_solver.keyed_json import CachedRecord, read_keyed, write_keyed

log = logging.getLogger(__name__)

#: bump when the grid, the interpolation or the test changes: part of the cache key
CURVE_VERSION = "curve-1"
#: r_mu grid of the curve: nu spans ~0.37 (r_mu 0.18) to ~0.0 (1.3) on the project's packing,
#: which covers the documented range of materials, nu in [0.05, 0.35], with a node to spare
R_MU_GRID = tuple(float(v) for v in np.geomspace(0.18, 1.3, 12))
#: materials the curve is documented for (a target outside is refused even if the curve reaches it)
NU_RANGE = (0.05, 0.35)
#: coupled runs: the DEM's predicted macroscopic E and nu must match the continuum's within these
E_TOLERANCE = 0.02
NU_TOLERANCE = 0.02
#: the production family: the size and sample count of ``bdcouple calibrate`` (fresh-sample E
#: error -0.5 %, module doc of :mod:`dem_solver.calibration`)
DEFAULT_PARTICLES = 10000
DEFAULT_SAMPLES = 3


@dataclass(frozen=True)
class CalibrationCurve(CachedRecord):
    """nu(r_mu) and E/E_mu(r_mu) of one packing family, sample means over ``n_samples`` packings.

    Attributes: r_mu, nu, ratio (k,) (ratio = E / E_mu, dimensionless; r_mu increasing, nu
    decreasing); nu_mu, dispersion, bond_gap, n_particles, n_samples, seed (the family);
    timings (s: packing, factorisation, tests, total); from_cache.
    """

    r_mu: tuple[float, ...]
    nu: tuple[float, ...]
    ratio: tuple[float, ...]
    nu_mu: float
    dispersion: float
    bond_gap: float
    n_particles: int
    n_samples: int
    seed: int
    timings: dict = dataclasses.field(default_factory=dict)
    from_cache: bool = False

    def __post_init__(self):
        r, nu = np.asarray(self.r_mu), np.asarray(self.nu)
        if r.size < 4 or np.any(np.diff(r) <= 0):
            raise ValueError("a calibration curve needs at least 4 increasing r_mu values")
        if np.any(np.diff(nu) >= 0):
            raise ValueError("nu(r_mu) is not decreasing on this family: it cannot be inverted")

    @property
    def _splines(self):
        s = np.log(np.asarray(self.r_mu))
        log_ratio = CubicSpline(s, np.log(np.asarray(self.ratio)))
        return CubicSpline(s, np.asarray(self.nu)), lambda v: np.exp(log_ratio(v))

    @property
    def nu_reach(self) -> tuple[float, float]:
        """The Poisson ratios the grid spans (lowest, highest)."""
        return float(self.nu[-1]), float(self.nu[0])

    def predict(self, E_mu: float, r_mu: float) -> tuple[float, float]:
        """Macroscopic (E Pa, nu) of the bond parameters (E_mu Pa, r_mu)."""
        lo, hi = self.r_mu[0], self.r_mu[-1]
        if not lo <= r_mu <= hi:
            raise ValueError(f"r_mu = {r_mu:g} outside the curve's grid [{lo:g}, {hi:g}]")
        f_nu, f_ratio = self._splines
        s = math.log(r_mu)
        return float(E_mu * f_ratio(s)), float(f_nu(s))

    def parameters(self, E: float, nu: float) -> tuple[float, float]:
        """Bond parameters (E_mu Pa, r_mu) of the macroscopic (E Pa, nu); ValueError if unreachable."""
        lo, hi = self.nu_reach
        if not lo <= nu <= hi:
            raise ValueError(f"nu = {nu:g} outside the reach [{lo:.4f}, {hi:.4f}] of this packing family")
        f_nu, f_ratio = self._splines
        s = np.log(np.asarray(self.r_mu))
        root = brentq(lambda v: float(f_nu(v)) - nu, s[0], s[-1], xtol=1e-12, rtol=4 * np.finfo(float).eps)
        return float(E / f_ratio(root)), float(math.exp(root))

    @classmethod
    def from_json(cls, d: dict) -> "CalibrationCurve":
        d = dict(d)
        for k in ("r_mu", "nu", "ratio"):
            d[k] = tuple(float(v) for v in d[k])
        return cls(**d, from_cache=True)


def curve_key(dispersion: float, bond_gap: float, nu_mu: float, n_particles: int, n_samples: int, seed: int,
              grid: tuple[float, ...] = R_MU_GRID) -> tuple[dict, str]:
    """The cache key of a curve (every input, the packings' keys, the test constants) and its hash."""
    base, _ = _cal.cache_key(1.0, 0.25, n_particles, dispersion, seed, bond_gap, nu_mu, _cal.R_MU_BRACKET, n_samples)
    key = {"curve": CURVE_VERSION, "calibration": base["code"], "packings": base["packings"],
           "bond_gap": base["bond_gap"], "nu_mu": base["nu_mu"], "constants": base["constants"],
           "grid": [f"{float(v):.12g}" for v in grid]}  # 12 digits: numpy builds differ in geomspace's last ulp
    return key, hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


def _cache_path(digest: str, cache_dir) -> Path:
    return Path(cache_dir if cache_dir is not None else _cal.default_cache_dir()) / f"curve-{digest}.json"


def shipped_curve_path(digest: str) -> Path:
    """Where the package keeps a curve it ships (the default family's, so that a fresh machine's first
    run does not spend the ~3 minutes of measuring it; ``bdcouple calibrate --curve --out`` regenerates
    it, and a test checks its key against the code's)."""
    return Path(__file__).parent / "data" / f"curve-{digest}.json"


def _read(path: Path, key: dict) -> CalibrationCurve | None:
    return read_keyed(path, key, "curve", CalibrationCurve.from_json, "calibration-curve")


def _write(path: Path, key: dict, curve: CalibrationCurve) -> None:
    write_keyed(path, key, "curve", curve.to_json(), "calibration-curve")


def calibration_curve(*, dispersion: float = 0.25, bond_gap: float = 0.01, nu_mu: float = 0.3,
                      n_particles: int = DEFAULT_PARTICLES, n_samples: int = DEFAULT_SAMPLES, seed: int = 0,
                      cache_dir: str | os.PathLike | None = None, progress: bool = False,
                      cache: bool = True, grid: tuple[float, ...] = R_MU_GRID) -> CalibrationCurve:
    """The family's curve: read from the cache, or measured (one linear tension test per grid
    point and sample; each sample factorised once and that factorisation preconditioning the
    CG solves of the other r_mu, as in :func:`dem_solver.calibration.calibrate`)."""
    key, digest = curve_key(dispersion, bond_gap, nu_mu, n_particles, n_samples, seed, grid)
    path = _cache_path(digest, cache_dir)
    for where in (path, shipped_curve_path(digest)) if cache else ():
        hit = _read(where, key) if where.exists() else None
        if hit is not None:
            log.info("calibration curve loaded from %s", where)
            return hit
    t0 = time.perf_counter()
    specs, t_pack, t_factor = [], 0.0, 0.0
    r_mid = math.sqrt(grid[0] * grid[-1])
    for k in range(n_samples):
        spec, _, tp = _cal._pack_specimen(n_particles, dispersion, seed + k, bond_gap, cache_dir, progress)
        t1 = time.perf_counter()
        spec.set_preconditioner(spec.bonds(1.0, r_mid, nu_mu))
        t_factor += time.perf_counter() - t1
        t_pack += tp
        specs.append(spec)
    t1 = time.perf_counter()
    nus, ratios = [], []
    try:
        for r_mu in tqdm(grid, desc=f"calibration curve on {n_samples} x {n_particles} particles", file=sys.stderr,
                         disable=not progress, unit="r_mu"):
            res = [spec.test(1.0, r_mu, nu_mu) for spec in specs]   # E is linear in E_mu: test at E_mu = 1 Pa
            nus.append(float(np.mean([t.nu for t in res])))
            ratios.append(float(np.mean([t.E for t in res])))
    finally:
        for spec in specs:
            spec.set_preconditioner(None)
    t_tests = time.perf_counter() - t1
    curve = CalibrationCurve(r_mu=tuple(grid), nu=tuple(nus), ratio=tuple(ratios), nu_mu=float(nu_mu),
                             dispersion=float(dispersion), bond_gap=float(bond_gap), n_particles=int(n_particles),
                             n_samples=int(n_samples), seed=int(seed),
                             timings={"packing": t_pack, "factorisation": t_factor, "tests": t_tests,
                                      "total": time.perf_counter() - t0})
    log.info("calibration curve of %d x %d particles: nu in [%.4f, %.4f] over r_mu in [%g, %g] (%.1f s)",
             n_samples, n_particles, *curve.nu_reach, grid[0], grid[-1], curve.timings["total"])
    if cache:
        _write(path, key, curve)
    return curve


def scene_curve(scene, *, progress: bool = False, cache_dir=None) -> CalibrationCurve:
    """The curve of the scene's packing family (``dem.dispersion``, ``dem.bond_gap``, ``dem.nu_mu``)."""
    d = scene.dem
    return calibration_curve(dispersion=d.dispersion, bond_gap=d.bond_gap, nu_mu=d.nu_mu, progress=progress,
                             cache_dir=cache_dir)


@dataclass(frozen=True)
class DemParameters:
    """The DEM's bond parameters of a scene and the macroscopic (E, nu) they stand for (SI).

    ``derived``: names of the parameters taken from the curve (``E_mu``, ``r_mu``); the rest
    were given in the scene."""

    E_mu: float
    r_mu: float
    E: float
    nu: float
    derived: tuple[str, ...]


def resolve_dem(scene, curve: CalibrationCurve | None = None, *, progress: bool = False) -> DemParameters:
    """``dem.E_mu`` / ``dem.r_mu``: ``"auto"`` (None) from ``material.E``, ``material.nu`` by the curve;
    explicit numbers kept. A material whose nu the family cannot reach is a :class:`SceneError`
    naming the reachable range."""
    d, m = scene.dem, scene.material
    derived = tuple(k for k in ("E_mu", "r_mu") if getattr(d, k) is None)
    if not derived:
        if curve is None:
            return DemParameters(float(d.E_mu), float(d.r_mu), float("nan"), float("nan"), ())
        try:
            E, nu = curve.predict(d.E_mu, d.r_mu)
        except ValueError:
            E = nu = float("nan")
        return DemParameters(float(d.E_mu), float(d.r_mu), E, nu, ())
    curve = curve if curve is not None else scene_curve(scene, progress=progress)
    lo, hi = max(NU_RANGE[0], curve.nu_reach[0]), min(NU_RANGE[1], curve.nu_reach[1])
    if d.r_mu is None:
        if not lo <= m.nu <= hi:
            raise SceneError("material.nu", m.nu, f"in [{lo:.3g}, {hi:.3g}], the Poisson ratios this DEM packing "
                             f"family represents (dem.r_mu = \"auto\"; give dem.E_mu and dem.r_mu by hand otherwise)")
        E_mu, r_mu = curve.parameters(m.E, m.nu)
        if d.E_mu is not None:          # r_mu from nu, the given E_mu kept
            E_mu = float(d.E_mu)
    else:                               # E_mu from E at the given r_mu
        r_mu = float(d.r_mu)
        if not curve.r_mu[0] <= r_mu <= curve.r_mu[-1]:
            raise SceneError("dem.r_mu", r_mu, f"in [{curve.r_mu[0]:.3g}, {curve.r_mu[-1]:.3g}] for dem.E_mu = "
                             "\"auto\" (the calibration curve's range)")
        E_mu = m.E / curve.predict(1.0, r_mu)[0]
    E, nu = curve.predict(E_mu, r_mu)
    return DemParameters(float(E_mu), float(r_mu), E, nu, derived)


def check_coupled(scene, params: DemParameters) -> None:
    """A coupled run's DEM must stand for the continuum's material: its predicted E within
    :data:`E_TOLERANCE` and nu within :data:`NU_TOLERANCE`, else a :class:`SceneError` with both."""
    if scene.model != "coupled" or not math.isfinite(params.E):
        return
    m = scene.material
    dE, dnu = params.E / m.E - 1.0, params.nu - m.nu
    if abs(dE) > E_TOLERANCE or abs(dnu) > NU_TOLERANCE:
        raise SceneError("dem.E_mu", f"{params.E_mu / 1e9:.4g} GPa, r_mu = {params.r_mu:.4g}",
                         f"bond parameters standing for the continuum's material in a coupled run: they calibrate to "
                         f"E = {params.E / 1e9:.4g} GPa, nu = {params.nu:.4f} against material.E = {m.E / 1e9:.4g} GPa, "
                         f"nu = {m.nu:.4f} ({100 * dE:+.1f} %, {dnu:+.3f}; allowed {100 * E_TOLERANCE:g} %, "
                         f"{NU_TOLERANCE:g}); set dem.E_mu and dem.r_mu to \"auto\"")


def dem_parameters(scene, *, progress: bool = False) -> DemParameters:
    """The scene's bond parameters (:func:`resolve_dem`), checked against the continuum's material
    in a coupled run (:func:`check_coupled`). The curve is read (or measured) only when a parameter
    is ``"auto"`` or the run is coupled."""
    explicit = scene.dem.E_mu is not None and scene.dem.r_mu is not None
    curve = scene_curve(scene, progress=progress) if (not explicit or scene.model == "coupled") else None
    params = resolve_dem(scene, curve)
    check_coupled(scene, params)
    return params


def scene_overrides(scene, *, progress: bool = False) -> list[str]:
    """``--set`` lines that pin the scene's derived bond parameters (the launcher writes them into the
    run's resolved scene, so every process and the recorded scene.toml carry the same numbers).
    Empty for a scene without a 3D DEM."""
    if scene.model == "cnem" or scene.dim != 3:
        return []
    params = dem_parameters(scene, progress=progress)
    return [f"dem.{k}={getattr(params, k)!r}" for k in params.derived]


def save_curve(curve: CalibrationCurve, path: str | os.PathLike) -> None:
    """Write ``curve`` with its cache key (the form :func:`calibration_curve` reads, and ships)."""
    key, _ = curve_key(curve.dispersion, curve.bond_gap, curve.nu_mu, curve.n_particles, curve.n_samples,
                       curve.seed, curve.r_mu)
    _write(Path(path), key, curve)


def describe(params: DemParameters) -> str:
    """One line for ``bdcouple check``: the bond parameters, which were derived, what they stand for."""
    tag = " (derived: " + ", ".join(params.derived) + ")" if params.derived else ""
    stand = (f" -> E = {params.E / 1e9:.4g} GPa, nu = {params.nu:.4f}" if math.isfinite(params.E) else "")
    return f"dem: E_mu = {params.E_mu / 1e9:.4g} GPa, r_mu = {params.r_mu:.4f}{tag}{stand}"


def format_curve(curve: CalibrationCurve, E: float | None = None, nu: float | None = None) -> str:
    """A markdown table of the curve, and the bond parameters of (E, nu) on it when given."""
    lines = ["## DEM calibration curve", "",
             f"Packing family: dispersion {curve.dispersion:g}, bond gap {curve.bond_gap:g} Rm, nu_mu {curve.nu_mu:g}; "
             f"{curve.n_samples} x {curve.n_particles} particles (seeds from {curve.seed})"
             + (" (read from the cache)" if curve.from_cache else f", measured in {curve.timings.get('total', 0):.0f} s")
             + ".", "", "| r_mu | nu | E / E_mu |", "|---|---|---|"]
    lines += [f"| {r:.4f} | {n:.4f} | {q:.5g} |" for r, n, q in zip(curve.r_mu, curve.nu, curve.ratio)]
    if E is not None and nu is not None:
        E_mu, r_mu = curve.parameters(E, nu)
        lines += ["", f"E = {E / 1e9:.4g} GPa, nu = {nu:g}: E_mu = {E_mu / 1e9:.5g} GPa, r_mu = {r_mu:.5f}"]
    return "\n".join(lines)
