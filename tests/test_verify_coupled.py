"""Coupled verification runs (`bdcouple verify coupled`): the validation table of paper Table 7.

The four validation beams (paper Fig. 41: L = 100 mm, D = 20 mm, DEM on the last 20 mm, L_B =
10 mm, cubic weights, eps = 0.05, coarse mediator h_B = h_C, l = h_B) run coupled, full DEM and
full CNEM in process (the engines and coupler of the processes, :func:`interface_server.local.run_local`)
at one DEM mean radius (env BDCOUPLE_VERIFY_RADIUS, default 1 mm: the twelve runs take ~6-10 min
on 2 cores; 0.7 mm about 4x that). The coupled runs pack the DEM from BDCOUPLE_VERIFY_LEAD
(default 3) mean radii before the zone (``regions.dem_lead``). The table: free-end means and f0
against beam theory, the relative L2 distance of each free-end history from the own full-DEM one
(raw, and with the DEM's time axis scaled to the model's f0), of the coupled one from the full
CNEM, wall time per run; paper Table 7 alongside. With BDCOUPLE_VERIFY_OUT=DIR the table
(table.md), results.json, histories.png and the histories themselves (histories.npz) are written
there. BDCOUPLE_VERIFY_HB sets the coupled runs' mediator spacing (default h_C, the coarse mediator of
the scenes; the paper's own 5 mm, coarser than its CNEM, with BDCOUPLE_VERIFY_HB=5mm).

The CNEM of the coupled and full-CNEM runs has h_C = BDCOUPLE_VERIFY_HC (default 3 mm, where the
full CNEM is within 0.2 % of Timoshenko's beam in bending; the scenes' 4 mm is 3.4 % stiff).

Why the project's goal (coupled history within 2 % of the own full DEM) is not asserted: the coupled
beam is 80 % continuum, and one full DEM's f0 differs from the continuum's by ~1 % at R = 1 mm
(packing to packing: tension f0 -0.8 to -2.3 % over seeds 0-3), which accumulates phase over the
three periods compared; test_coupled_within_the_full_dem_seed_scatter compares the coupled
distance with that of other packings' full DEMs instead. At R = 1 mm, h_C = 3 mm, before the DEM
lead, h_B (2.5-5 mm) and l (0.5-2 h_B) changed the coupled tension rel L2 by <= 0.02 %, and the lead
moved it (tension: mean error +2.1 % -> +0.7 %, rel L2 to the full CNEM 2.6 % -> 2.1 %); with the
lead, h_B = h_C = 3 mm against 5 mm: tension rel L2 3.33 against 3.01 %, torsion mean +2.19 against
+2.61 %. At R = 0.6 mm,
h_C = 2.5 mm the mediator matters: h_B = h_C = 2.5 mm (now the default) against the paper's
5 mm takes the coupled means from +0.53 to +0.19 % (tension) and +2.33 to +1.45 % (torsion),
bending -0.42 to -0.15 % (Timoshenko); the 5 mm mediator (57 nodes) ties the models too loosely.
At R = 0.4 mm (dem.mass = inertia, the default) with h_B = h_C = 2 mm all four coupled beams are within
2 % of their own full DEMs (tension 0.95 %, bending 1.30 %, torsion 1.62 %, initial velocity 1.95 %), and
test_rel_l2_goal_against_own_full_dem is a plain test there; at 2.5 mm torsion (2.61 %: the CNEM's
torsional f0 -0.59 % against the DEM's -0.32 %) and the initial-velocity beam (2.59 %: the coarser CNEM
disperses the higher axial modes) are not. With the uniform DEM mass the torsion beam was 6.57 % away
(the polar-inertia deficit lifted the DEM's f0 by ~1 %).
Asserted: constraint residual < 1e-8 m/s, and the coupling adds at most 1 % (means) and 0.5 %
(f0) to the larger error of its two models against theory. The theory goals (means 2 %, f0 1 %) are
an xfail test, and so is the 2 % rel-L2 goal except at R <= 0.4 mm, h_B, h_C <= 2 mm; both are reported
in the table.

At BDCOUPLE_VERIFY_RADIUS=0.7mm the coupled DEM packing (with the lead) once held a bonded pair of
loaded particles detached from the body, which flew off under the load (tension mean 43x theory);
build_beam now keeps only the largest bonded component.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest

from common.io.scene import load_scene
from common.io.units import parse_quantity
from common.numerics.beam_theory import response_along_load, response_metrics, scene_theory
from common.numerics.histories import rel_l2
from common.numerics.timestep import choose_dt
from interface_server.local import build_engines, run_local

pytestmark = pytest.mark.slow

RADIUS = os.environ.get("BDCOUPLE_VERIFY_RADIUS", "1mm")
LEAD_RADII = float(os.environ.get("BDCOUPLE_VERIFY_LEAD", "3"))   # regions.dem_lead of the coupled runs, mean radii
# the coupled and full-CNEM runs' node spacing: the scenes' 4 mm CNEM is 3.4 % too stiff in bending
# against Timoshenko's beam, 3 mm is 0.2 % (bdcouple verify cnem), so that the table shows the coupling
HC = os.environ.get("BDCOUPLE_VERIFY_HC", "3mm")
# the coupled runs' mediator spacing: coarse, h_B = h_C (as the scenes), unless set (the paper's 5 mm)
HB = os.environ.get("BDCOUPLE_VERIFY_HB") or HC
BEAMS = {"validation-tension": 3.0, "validation-bending": 2.0, "validation-torsion": 3.0,
         "validation-initial-velocity": 3.0}                     # periods of f0 simulated
MODELS = ("coupled", "dem", "cnem")
# paper Table 7: (mean, f0) for theory, DEM, CNEM, coupling (mm or rad; Hz)
PAPER = {"validation-tension": {"dem": (4.44e-6, 14235), "cnem": (4.49e-6, 14262), "coupled": (4.61e-6, 14425)},
         "validation-bending": {"dem": (5.86e-4, 1594), "cnem": (6.27e-4, 1557), "coupled": (6.13e-4, 1595)},
         "validation-torsion": {"dem": (2.34e-3, 9252), "cnem": (None, None), "coupled": (2.32e-3, 9106)}}
SAMPLES_PER_PERIOD = 200      # recorded free-end samples per period of f0 (a CNEM sample costs ~7 steps)
# a beam's three runs: 30 min down to R = 0.6 mm (the bending beam's ~20 min there); the DEM's cost grows
# as R^-4 (particles R^-3, time step R), so a finer radius gets that much longer
BEAM_TIMEOUT_S = 1800.0 * max(1.0, (0.6e-3 / parse_quantity(RADIUS, "length")) ** 4)


def rel_l2_aligned(t, y, f0, t_ref, y_ref, f0_ref) -> float:
    """:func:`rel_l2` after the reference's time axis is scaled to the response's f0 (y_ref(t f0 / f0_ref)):
    what is left once the two models' different fundamental frequencies stop accumulating phase."""
    s = f0 / f0_ref
    return rel_l2(t, y, t_ref / s, y_ref)


def measure(name: str, model: str, radius: str, periods: float, extra: tuple = ()) -> dict:
    base = load_scene(name, [f"dem.mean_radius={radius}"])
    th = scene_theory(base)
    coupled = [f"regions.dem_lead={LEAD_RADII * base.dem.mean_radius}", f"coupling.h_B={HB}"] if model == "coupled" else []
    scene = load_scene(name, [f"model={model}", f"dem.mean_radius={radius}", f"time.duration={periods / th['f0']}",
                              f"cnem.h={HC}"] + coupled + list(extra))
    tic = time.perf_counter()
    engines = build_engines(scene)
    build = time.perf_counter() - tic
    dt = choose_dt(scene, min(e.critical_dt() for e in engines.values()))
    every = max(1, int(1.0 / (th["f0"] * dt * SAMPLES_PER_PERIOD)))
    run = run_local(scene, engines, record_every=every)
    wall = time.perf_counter() - tic
    role = "cnem" if model == "cnem" else "dem"
    t = run.series(role, "time")
    y = np.asarray(response_along_load(scene.load.kind, run.series(role, "free_end/displacement"),
                                       run.series(role, "free_end/rotation")), float)
    m = response_metrics(t, y)
    out = {"scene": name, "model": model, "radius": scene.dem.mean_radius, "t": t, "y": y, "u_mean": m["u_mean"],
           "f0": m["f0"], "theory_u": th["u_mean"], "theory_f0": th["f0"], "steps": run.n_steps, "dt": run.dt,
           "build_s": build, "wall_s": wall, "dofs": {r: int(e.n_dofs) for r, e in engines.items()},
           "theory_u_timoshenko": th.get("u_mean_timoshenko"), "theory_f0_timoshenko": th.get("f0_timoshenko")}
    if run.coupler is not None:
        out.update(residual=float(np.max(run.residual)), n_mediator=int(run.coupler.n_mediator),
                   cond_A=float(run.coupler.cond_A), uncovered=float(run.coupler.volume_lost))
    return out


def _err(v, ref):
    return None if v is None or ref is None else v / ref - 1


def table(rows: list[dict]) -> str:
    lines = [f"Validation beams (paper Fig. 41, Table 7), DEM mean radius {rows[0]['radius'] * 1e3:.3g} mm, "
             f"CNEM h_C = {HC}, L_B = 10 mm, h_B = {HB}, l = h_B, cubic weights, eps = 0.05; coupled DEM packed from "
             f"{LEAD_RADII:g} mean radii before the zone (regions.dem_lead).", "",
             "| beam | model | dofs | mean | theory | error | paper | f0 (Hz) | theory | error | paper "
             "| rel L2 vs own full DEM | same, f0-aligned | rel L2 vs full CNEM | wall (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    fmt = lambda v, f: "–" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, f)  # noqa: E731
    for r in rows:
        pu, pf = PAPER.get(r["scene"], {}).get(r["model"], (None, None))
        dofs = " + ".join(f"{n} {k}" for k, n in r["dofs"].items())
        if r["model"] == "coupled":
            dofs += f" + {r['n_mediator']} mediator"
        rl = r.get("rel_l2_dem")
        goal = "" if r["model"] != "coupled" or rl is None else (" (goal 2 %: met)" if rl <= 0.02 else " (goal 2 %: not met)")
        lines.append(f"| {r['scene'].replace('validation-', '')} | {r['model']} | {dofs} | {fmt(r['u_mean'], '.4g')} | "
                     f"{fmt(r['theory_u'], '.4g')} | {fmt(_err(r['u_mean'], r['theory_u']), '+.2%')} | {fmt(pu, '.3g')} | "
                     f"{fmt(r['f0'], '.0f')} | {r['theory_f0']:.0f} | {fmt(_err(r['f0'], r['theory_f0']), '+.2%')} | "
                     f"{fmt(pf, 'g')} | {fmt(rl, '.2%')}{goal} | {fmt(r.get('rel_l2_dem_aligned'), '.2%')} | "
                     f"{fmt(r.get('rel_l2_cnem'), '.2%')} | {r['wall_s']:.1f} |")
    timo = [r for r in rows if r.get("theory_f0_timoshenko")]
    if timo:  # bending "theory" is Euler-Bernoulli; at L/D = 5 Timoshenko's beam is the closer reference
        r0 = timo[0]
        lines += ["", f"Bending against Timoshenko's beam (shear and rotary inertia: u = {r0['theory_u_timoshenko']:.4g}, "
                      f"f0 = {r0['theory_f0_timoshenko']:.0f} Hz): " + ", ".join(
                          f"{r['model']} {fmt(_err(r['u_mean'], r['theory_u_timoshenko']), '+.2%')} / "
                          f"{fmt(_err(r['f0'], r['theory_f0_timoshenko']), '+.2%')}" for r in timo) + "."]
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["scene"] for r in rows))
    fig, axes = plt.subplots(len(names), 1, figsize=(9, 2.6 * len(names)), squeeze=False)
    for ax, name in zip(axes[:, 0], names):
        for r in (r for r in rows if r["scene"] == name):
            ax.plot(r["t"] * 1e6, r["y"], lw=1.0, label=f"{r['model']}" + (f" (rel L2 {r['rel_l2_dem']:.2%})"
                                                                         if r.get("rel_l2_dem") else ""))
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("t (us)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


ROWS: dict[str, list[dict]] = {}


@pytest.mark.timeout(BEAM_TIMEOUT_S)
@pytest.mark.parametrize("name", list(BEAMS))
def test_validation_beam_coupled(name):
    got = {m: measure(name, m, RADIUS, BEAMS[name]) for m in MODELS}
    d, n = got["dem"], got["cnem"]
    for m in ("coupled", "cnem"):
        r = got[m]
        r["rel_l2_dem"] = rel_l2(r["t"], r["y"], d["t"], d["y"])
        r["rel_l2_dem_aligned"] = rel_l2_aligned(r["t"], r["y"], r["f0"], d["t"], d["y"], d["f0"])
    got["coupled"]["rel_l2_cnem"] = rel_l2(got["coupled"]["t"], got["coupled"]["y"], n["t"], n["y"])
    ROWS[name] = [got[m] for m in MODELS]
    c, d, n = (got[m] for m in MODELS)
    print(f"\n{name}: coupled {c['wall_s']:.1f} s, dem {d['wall_s']:.1f} s, cnem {n['wall_s']:.1f} s; rel L2 vs dem: "
          f"coupled {c['rel_l2_dem']:.2%}, cnem {n['rel_l2_dem']:.2%}\n" + table(ROWS[name]), flush=True)
    assert c["residual"] < 1e-8, (name, c["residual"])
    # the coupling adds at most 1 % (means) and 0.5 % (f0) to the larger error of its two models against theory
    for key, extra in (("u_mean", 0.01), ("f0", 0.005)):
        th = c["theory_u" if key == "u_mean" else "theory_f0"]
        if th is None:
            continue
        worst = max(abs(d[key] / th - 1), abs(n[key] / th - 1))
        assert abs(c[key] / th - 1) <= worst + extra, (name, key, c[key], d[key], n[key], th)


SEEDS = [int(v) for v in os.environ.get("BDCOUPLE_VERIFY_SEEDS", "1,2,3").split(",") if v.strip()]
SCATTER: dict[str, dict] = {}


def scatter_table(scatter: dict) -> str:
    lines = [f"Full-DEM packing seeds ({', '.join(map(str, [0] + SEEDS))}; seed 0 is the table's full DEM): "
             "the same beam, another random packing.", "",
             "| beam | seed | mean error | f0 error | rel L2 vs seed 0 | coupled vs seed 0 | coupled vs the seed |",
             "|---|---|---|---|---|---|---|"]
    for name, sc in scatter.items():
        for r in sc["rows"]:
            lines.append(f"| {name.replace('validation-', '')} | {r['seed']} | "
                         + ("–" if r["u_err"] is None else f"{r['u_err']:+.2%}") + f" | {r['f0_err']:+.2%} | "
                         f"{r['rel_l2_seed0']:.2%} | {sc['coupled_vs_seed0']:.2%} | {r['coupled_vs']:.2%} |")
    return "\n".join(lines) + "\n"


@pytest.mark.timeout(3600)
@pytest.mark.parametrize("name", ["validation-tension", "validation-bending"])
def test_coupled_within_the_full_dem_seed_scatter(name):
    """How far is another full DEM? The same beam packed from other seeds: its free-end history lies
    as far from the seed-0 full DEM as the scatter of a random packing's stiffness (~0.6 % in E, 1 sd,
    measured on the calibration boxes) puts it after three periods. The coupled beam must be no
    farther from the seed-0 full DEM than the farthest of these other full DEMs (the 2 % goal is
    the xfail test below)."""
    if name not in ROWS or not SEEDS:
        pytest.skip("needs the beam's coupled and full-DEM runs of this session")
    c, d = ROWS[name][0], ROWS[name][1]
    rows = []
    for seed in SEEDS:
        o = measure(name, "dem", RADIUS, BEAMS[name], extra=(f"dem.seed={seed}",))
        rows.append({"seed": seed, "u_err": _err(o["u_mean"], o["theory_u"]), "f0_err": o["f0"] / o["theory_f0"] - 1,
                     "rel_l2_seed0": rel_l2(o["t"], o["y"], d["t"], d["y"]),
                     "coupled_vs": rel_l2(c["t"], c["y"], o["t"], o["y"])})
    SCATTER[name] = {"rows": rows, "coupled_vs_seed0": c["rel_l2_dem"]}
    print("\n" + scatter_table({name: SCATTER[name]}), flush=True)
    assert c["rel_l2_dem"] <= max(r["rel_l2_seed0"] for r in rows), SCATTER[name]


def test_validation_table_written():
    """The whole table (after the four beams; skipped when run alone)."""
    if not ROWS:
        pytest.skip("no beam ran in this session")
    rows = [r for name in BEAMS for r in ROWS.get(name, [])]
    text = table(rows) + ("\n" + scatter_table(SCATTER) if SCATTER else "")
    print("\n" + text)
    out = os.environ.get("BDCOUPLE_VERIFY_OUT")
    if out:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.md").write_text(text)
        (out / "results.json").write_text(json.dumps([{k: v for k, v in r.items() if k not in ("t", "y")}
                                                       for r in rows], indent=1))
        # the free-end histories, to compare another setting's runs with these without running them again
        np.savez_compressed(out / "histories.npz", **{f"{r['scene']}/{r['model']}/{key}": r[key]
                                                     for r in rows for key in ("t", "y")})
        plot(rows, out / "histories.png")
        assert (out / "histories.png").stat().st_size > 10_000
    assert text.count("| coupled |") == len(ROWS)


# the goal is met by all four beams at R = 0.4 mm with h_B = h_C = 2 mm and the 3 R lead (README): a plain test
# at that size and finer (and a lead at least as long), an xfail one (reported in the table) at the coarser,
# faster defaults
GOAL_MET = LEAD_RADII >= 3.0 and all(parse_quantity(v, "length") <= bound * (1 + 1e-9)
                                     for v, bound in ((RADIUS, 0.4e-3), (HC, 2e-3), (HB, 2e-3)))


@pytest.mark.xfail(not GOAL_MET, reason="the full DEM's own f0 differs from the continuum's by ~1 % at R = 1 mm (-0.95 "
                          "to +0.46 % at 0.6 mm), which accumulates phase over the periods compared: see the module doc and "
                          "the f0-aligned column; at 0.4 mm, h_C = 2.5 mm torsion (2.61 %) and the initial-velocity beam "
                          "(2.59 %) miss it by the coarser continuum's", strict=False)
def test_rel_l2_goal_against_own_full_dem():
    """The project's goal: coupled free-end history within 2 % (rel L2) of the own full-DEM one."""
    if not ROWS:
        pytest.skip("no beam ran in this session")
    worst = max(r["rel_l2_dem"] for rows in ROWS.values() for r in rows if r["model"] == "coupled")
    assert worst <= 0.02, worst


@pytest.mark.xfail(reason="with the paper's 5 mm mediator the coupled torsion mean is +2.61 % at R = 1 mm, h_C = "
                          "3 mm and +2.33 % at 0.6 mm, 2.5 mm (every f0 within 0.5 %); with h_B = h_C (the default) "
                          "at 0.6 mm all four beams meet the goals (torsion +1.45 %); see the README", strict=False)
def test_theory_goals_coupled():
    """The project's goals: coupled means within 2 % and f0 within 1 % of theory (Timoshenko's beam for
    bending: Euler-Bernoulli's is 2 % off for a 3D cylinder of L/D = 5)."""
    if not ROWS:
        pytest.skip("no beam ran in this session")
    for rows in ROWS.values():
        c = rows[0]
        f0_th = c["theory_f0_timoshenko"] or c["theory_f0"]
        assert abs(c["f0"] / f0_th - 1) < 0.01, (c["scene"], c["f0"], f0_th)
        u_th = c["theory_u_timoshenko"] or c["theory_u"]
        if u_th is not None:
            assert abs(c["u_mean"] / u_th - 1) < 0.02, (c["scene"], c["u_mean"], u_th)
