"""``bdcouple calibrate`` (a ``bdcouple.commands`` entry point): fit the DEM beam-bond micro
parameters to a macroscopic E, nu, or print the packing family's calibration curve; imports
the calibration only when it runs."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "fit the DEM beam-bond micro parameters (E_mu, r_mu) to a macroscopic E, nu"


def add_arguments(cb: argparse.ArgumentParser) -> None:
    cb.add_argument("--E", required=True, help="target Young's modulus, e.g. 72.5GPa")
    cb.add_argument("--nu", required=True, type=float, help="target Poisson ratio")
    cb.add_argument("--particles", type=int, default=10000, help="particles per tension sample (>= 10^4 for the project's bound)")
    cb.add_argument("--samples", type=int, default=3, help="packings whose mean response is fitted")
    cb.add_argument("--nu-mu", type=float, default=0.3, help="beam-bond Poisson ratio")
    cb.add_argument("--seed", type=int, default=0, help="seed of the first specimen's packing (the others follow)")
    cb.add_argument("--no-check", action="store_true", help="skip the check on a fresh packing")
    cb.add_argument("--curve", action="store_true",
                    help="the packing family's calibration curve nu(r_mu), E/E_mu(r_mu) (what dem.E_mu = dem.r_mu = "
                         "\"auto\" interpolates), and the bond parameters of --E, --nu on it")
    cb.add_argument("--out", type=Path, default=None, help="--curve: also write the curve to this JSON file")
    cb.add_argument("--strength", default=None,
                    help="target tensile strength, e.g. 50MPa: the micro strength that dem.strength = \"auto\" "
                         "gives for it (bond parameters of --E, --nu from the curve; 4 specimens of 3000 particles, "
                         "as the scenes use), its scatter, and a check on a fresh packing")
    cb.add_argument("--failure", choices=("hydrostatic", "normal", "von_mises"), default="hydrostatic",
                    help="--strength: the criterion (dem.failure = hydrostatic, or beam_stress with this "
                         "dem.failure_stress)")


def run(a: argparse.Namespace) -> int:
    from common.io.units import parse_quantity
    from dem_solver.calibration import calibrate, format_calibration, verify_calibration

    E = parse_quantity(a.E, "pressure", field="--E")
    if a.strength is not None:
        return _strength(a, E, parse_quantity(a.strength, "pressure", field="--strength"))
    if a.curve:
        from dem_solver.calibration_curve import calibration_curve, format_curve, save_curve

        curve = calibration_curve(n_particles=a.particles, n_samples=a.samples, seed=a.seed, nu_mu=a.nu_mu,
                                  progress=sys.stderr.isatty())
        print(format_curve(curve, E, a.nu))
        if a.out is not None:
            save_curve(curve, a.out)
            print(f"curve written to {a.out}")
        return 0
    cal = calibrate(E, a.nu, n_particles=a.particles, seed=a.seed, nu_mu=a.nu_mu, n_samples=a.samples,
                    progress=sys.stderr.isatty())
    check = None if a.no_check else verify_calibration(cal)
    print(format_calibration(cal, check))
    print(f"scene lines: [dem] E_mu = \"{cal.E_mu / 1e9:.4g} GPa\", r_mu = {cal.r_mu:.4f}, nu_mu = {cal.nu_mu}")
    return 0


def _strength(a: argparse.Namespace, E: float, sigma_t: float) -> int:
    from dem_solver import strength as st
    from dem_solver.calibration_curve import calibration_curve

    progress = sys.stderr.isatty()
    E_mu, r_mu = calibration_curve(nu_mu=a.nu_mu, progress=progress).parameters(E, a.nu)
    cal = st.strength_calibration(r_mu, nu_mu=a.nu_mu, mode=a.failure, progress=progress)
    check = None if a.no_check else st.verify_strength(cal, sigma_t, progress=progress)
    print(st.format_strength(cal, sigma_t, check))
    crit = "hydrostatic\"" if a.failure == "hydrostatic" else f"beam_stress\", failure_stress = \"{a.failure}\""
    print(f"scene lines: [dem] failure = \"{crit}, strength = \"{cal.micro_strength(sigma_t) / 1e6:.4g} MPa\" "
          f"(or \"auto\" with [material] tensile_strength = \"{sigma_t / 1e6:g} MPa\"; E_mu {E_mu / 1e9:.4g} GPa, "
          f"r_mu {r_mu:.4f})")
    return 0
