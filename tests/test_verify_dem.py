"""Full-DEM verification runs (`bdcouple verify dem`): the beams against theory and the paper's DEM column.

Long runs, marked slow. They print the table and assert the goals of the
DEM issue (validation beams: means within 3 %, f0 within 2 %; paper beam:
U_mean within 2 %, f0 within 1 %). The particle size is chosen so the runs
fit a 2-core, 24 GiB machine (env BDCOUPLE_VERIFY_RADIUS overrides it).
"""
from __future__ import annotations

import os

import pytest

from common.io.scene import load_scene
from common.numerics.beam_theory import beam_theory, response_along_load, response_metrics
from dem_solver.beam3d import build_beam
from interface_server.local import run_local

# hours, not the default tests' 10 minutes: the paper beam packs 71 000 spheres and runs ~20 000 steps
pytestmark = [pytest.mark.slow, pytest.mark.timeout(6 * 3600)]

PAPER_DEM = {"validation-tension": (4.44e-6, 14235), "validation-bending": (5.86e-4, 1594),
             "validation-torsion": (2.34e-3, 9252), "paper-beam": (0.083e-3, 72408)}
PAPER_DEM_MODES = {"paper-beam": (217246, 362072)}  # VALIDATION.md Table 4, paper DEM f1, f2 (Hz)
RADIUS = os.environ.get("BDCOUPLE_VERIFY_RADIUS", "0.6mm")


def measure(name: str, radius: str, periods: float = 3.0, record_every: int = 5) -> dict:
    base = load_scene(name, [f"dem.mean_radius={radius}"])
    g, m, ld = base.geometry, base.material, base.load
    th = beam_theory(ld.kind, ld.magnitude, g.length, g.diameter, m.E, m.nu, m.rho)
    scene = load_scene(name, [f"dem.mean_radius={radius}", f"time.duration={periods / th['f0']}"])
    beam = build_beam(scene, progress=True)
    run = run_local(scene, {"dem": beam}, record_every=record_every)
    y = response_along_load(ld.kind, run.series("dem", "free_end/displacement"),
                            run.series("dem", "free_end/rotation"))
    tension = ld.kind == "step"
    res = response_metrics(run.series("dem", "time"), y, higher_modes=(3, 5) if tension else ())
    f0, u = res["f0"], res["u_mean"]
    out = {"scene": name, "radius": radius, "particles": beam.n_dofs, "u_mean": u, "theory_u": th["u_mean"],
           "f0": f0, "theory_f0": th["f0"], "u_err": u / th["u_mean"] - 1, "f0_err": f0 / th["f0"] - 1,
           "steps": run.n_steps}
    if "f0_timoshenko" in th:
        out["timo_u_err"], out["timo_f0_err"] = u / th["u_mean_timoshenko"] - 1, f0 / th["f0_timoshenko"] - 1
    if tension:
        for k in ("f1", "f2"):
            out[k], out[f"theory_{k}"] = res[k], th[k]
            out[f"{k}_err"] = res[k] / th[k] - 1 if res[k] else float("nan")
    return out


def table(rows) -> str:
    lines = ["| scene | mean radius | particles | u_mean | theory | paper DEM | error | f0 (Hz) | theory | paper DEM "
             "| error |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        pu, pf = PAPER_DEM[r["scene"]]
        lines.append(f"| {r['scene']} | {r['radius']} | {r['particles']} | {r['u_mean']:.4g} | {r['theory_u']:.4g} | "
                     f"{pu:.3g} | {r['u_err']:+.2%} | {r['f0']:.0f} | {r['theory_f0']:.0f} | {pf} | "
                     f"{r['f0_err']:+.2%} |")
    for r in rows:
        if "timo_u_err" in r:  # Euler-Bernoulli above; Timoshenko's beam (shear, rotary inertia) is closer at L/D = 5
            lines.append(f"\n{r['scene']} against Timoshenko's beam: u_mean {r['timo_u_err']:+.2%}, f0 {r['timo_f0_err']:+.2%}")
    modes = [r for r in rows if "f1" in r]
    if modes:
        lines += ["", "| scene | f1 (Hz) | theory | paper DEM | error | f2 (Hz) | theory | paper DEM | error |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in modes:
            p1, p2 = PAPER_DEM_MODES.get(r["scene"], ("-", "-"))
            lines.append(f"| {r['scene']} | {r['f1'] or float('nan'):.0f} | {r['theory_f1']:.0f} | {p1} | "
                         f"{r['f1_err']:+.2%} | {r['f2'] or float('nan'):.0f} | {r['theory_f2']:.0f} | {p2} | "
                         f"{r['f2_err']:+.2%} |")
    return "\n".join(lines)


@pytest.mark.parametrize("name", ["validation-tension", "validation-bending", "validation-torsion"])
def test_validation_beam_dem(name):
    r = measure(name, RADIUS, periods=2.0 if name == "validation-bending" else 3.0)
    print("\n" + table([r]))
    assert abs(r["u_err"]) < 0.03 and abs(r["f0_err"]) < 0.02, r  # the DEM issue's goals


def test_paper_beam_dem():
    r = measure("paper-beam", os.environ.get("BDCOUPLE_VERIFY_PAPER_RADIUS", "0.05mm"))
    print("\n" + table([r]))
    # the DEM issue's goals (VALIDATION.md Table 4): U_mean 2 %, f0 1 %, f1 1.5 %, f2 2 %
    assert abs(r["u_err"]) < 0.02 and abs(r["f0_err"]) < 0.01, r
    assert abs(r["f1_err"]) < 0.015 and abs(r["f2_err"]) < 0.02, r
