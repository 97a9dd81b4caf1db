"""``bdcouple study speed-accuracy`` and ``bdcouple study stability`` (3D beams, real processes).

*speed-accuracy* runs, on one validation beam and in one sitting, the full
DEM, the full CNEM and several coupled settings, and plots each run's wall
time (x) against its error (y): the relative L2 error of the free-end
response history against the full-DEM run's, over the common record.  The
Pareto front (no other run both faster and more accurate) is marked.  Every
point is measured on this machine in the same invocation: a warm-up pass
first builds and caches every packing, so the timed pass measures what a user
waits for with the caches warm (process start-up, set-up, stepping, output).

*stability* measures, for the full DEM, the full CNEM and the coupled beam,
the largest stable time step against the predicted critical one (runs at
dt = f dt_crit with ``time.allow_unstable``), the coupled run's
conditioning and behaviour as eps -> 0 and for L2 coupling (l = 0) with a
fine mediator, what a scene outside the allowed range gets, and a 1D packet
above the CNEM cutoff.  Every run's outcome is read back from the run folder
as the project reports it (status, failing process, its message), so the
table shows how each failure is reported, not only where it happens.
"""
from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.errors import BdcoupleError
from common.io.results import read_run
from common.io.scene import Scene, load_scene
from common.numerics.histories import rel_l2 as history_rel_l2  # the distance of the tables (one definition)
from interface_server.studies.waves1d import packet_scene

log = logging.getLogger(__name__)

SPEED_SCENE = "validation-tension"
# (label, overrides) of the coupled settings; the references are added in front
LEAD_3R = "regions.dem_lead=auto"  # three mean radii of the run (the advisor's lead)
NO_LEAD = "regions.dem_lead=0"      # the paper's settings: the DEM packed from the zone's face
COUPLED_SETTINGS = (
    ("coupled, DEM on 1/5 (paper: L_B 10 mm, h_B 5 mm)", ["regions.dem_start=80mm", "coupling.L_B=10mm",
                                                          "coupling.h_B=5mm", NO_LEAD]),
    ("coupled, DEM on 1/5, lead 3 R", ["regions.dem_start=80mm", "coupling.L_B=10mm", "coupling.h_B=5mm",
                                       LEAD_3R]),
    ("coupled, DEM on 1/5, h_B 2.5 mm", ["regions.dem_start=80mm", "coupling.L_B=10mm", "coupling.h_B=2.5mm",
                                         NO_LEAD]),
    # the setting where all four validation beams meet the 2 % goal at R = 0.4 mm (verify coupled, README)
    ("coupled, DEM on 1/5, h_B = h_C = 2 mm, lead 3 R", ["regions.dem_start=80mm", "coupling.L_B=10mm", "cnem.h=2mm",
                                                         "coupling.h_B=2mm", LEAD_3R]),
    ("coupled, DEM on 3/25, L_B 8 mm", ["regions.dem_start=88mm", "coupling.L_B=8mm", "coupling.h_B=4mm", NO_LEAD]),
    ("coupled, DEM on 2/5, L_B 10 mm", ["regions.dem_start=60mm", "coupling.L_B=10mm", "coupling.h_B=5mm", NO_LEAD]),
)
# The paper beam (L = 20 mm, D = 2 mm, R = 0.05 mm: ~75 000 particles in full): its coupled DEM holds 20 000
# particles in the paper, ~26 000 of ours on [13, 20] mm (CNEM on [0, 15] mm, ~690 nodes against its 626)
PAPER_BEAM_SETTINGS = (
    ("coupled, DEM on [13, 20] mm (paper's ~20 000 particles), L_B 2 mm", ["regions.dem_start=13mm",
                                                                        "coupling.L_B=2mm"]),
    ("coupled, DEM on [13, 20] mm, lead 3 R", ["regions.dem_start=13mm", "coupling.L_B=2mm", LEAD_3R]),
    ("coupled, DEM on [10, 20] mm, L_B 2 mm", ["regions.dem_start=10mm", "coupling.L_B=2mm"]),
)
SCENE_SETTINGS = {"validation-tension": COUPLED_SETTINGS, "paper-beam": PAPER_BEAM_SETTINGS}
# Overrides of every run of a scene (the full CNEM's and the coupled runs' continuum). The validation
# beam's 4 mm CNEM disperses the step's higher modes: full CNEM against the R = 0.4 mm full DEM 2.48 /
# 1.69 / 1.40 / 1.04 % rel L2 at h_C = 4 / 3 / 2.5 / 2 mm (u_mean -0.10 / -0.67 / -0.66 / -0.51 %), the
# paper's coupled setting 2.93 / 2.23 / 1.99 % at 4 / 3 / 2.5 mm; its CNEM at 2.5 mm (2 368 nodes, ~7 ms
# a step) still steps beside the coupled DEM (~14 ms) on the other core.
SCENE_BASE = {"validation-tension": ["cnem.h=2.5mm"], "paper-beam": []}
# the continuum of the finer coupled setting, run alone as well
FINER_CNEM = {"validation-tension": ("2mm",)}


# ----------------------------------------------------------------------------- shared helpers
def free_end_history(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t, y): the free-end response along the load of a 3D beam run (:func:`common.io.compare.free_end`)."""
    from common.io.compare import free_end
    from common.io.report_data import run_scene

    run = read_run(run_dir)
    fe = free_end(run, run_scene(run))
    if fe is not None:
        return fe[0], fe[1]
    raise BdcoupleError(f"{run_dir}: no free-end history")


def pareto_front(times: list[float], errors: list[float]) -> list[int]:
    """Indices of the points no other point beats in both wall time and error (ties kept), by time."""
    idx = sorted(range(len(times)), key=lambda i: (times[i], errors[i]))
    front, best = [], float("inf")
    for i in idx:
        if errors[i] < best:
            front.append(i)
            best = errors[i]
    return front


def _launch(scene: Scene, run_dir: Path, progress: bool) -> tuple[int, Path]:
    from common.cli.launcher import launch

    return launch(scene, run_dir.parent, progress=progress, run_dir=run_dir)


def _summary(run_dir: Path) -> dict:
    from common.io.report import summarize

    return summarize(run_dir)


def _outcome(code: int, run_dir: Path) -> tuple[str, str]:
    """(status, message) as the project reported the run: ok, or the failing process and its error."""
    if code == 0:
        return "ok", ""
    try:
        run = read_run(run_dir)
    except (FileNotFoundError, BdcoupleError) as exc:
        return f"exit {code}", str(exc)
    failed = run.get("attrs", {}).get("failed_role")
    msgs = [f"{r}: {run[r]['attrs'].get('error')}" for r in run.get("roles", [])
            if run[r]["attrs"].get("status") == "error" and run[r]["attrs"].get("error")]
    first = next((m for m in msgs if failed and m.startswith(failed)), msgs[0] if msgs else "")
    if not first and failed:  # failed before its results file existed (set-up): its log names the cause
        log_path = run_dir / "logs" / f"{failed}.log"
        lines = log_path.read_text(errors="replace").splitlines() if log_path.exists() else []
        errors = [ln.split("bdcouple: ", 1)[-1] for ln in lines if " ERROR " in ln]
        first = f"{failed}: {errors[-1]}" if errors else ""
    return f"exit {code}" + (f" ({failed})" if failed else ""), first


# ----------------------------------------------------------------------------- speed against accuracy
@dataclass
class SpeedRow:
    label: str
    model: str
    overrides: list
    wall_s: float
    loop_s: float
    steps: int
    particles: int | None
    rel_l2: float | None
    u_mean_err: float | None
    f0_err: float | None
    overhead: float | None
    split: dict = field(default_factory=dict)
    walls: list = field(default_factory=list)      # s, one per timed pass (wall_s is their median)
    speedups: list = field(default_factory=list)   # full-DEM wall / this wall, within each pass
    # rel L2 of each later pass's free-end history against the first pass's (0: the run reproduced bit for bit)
    repeat_l2: list = field(default_factory=list)

    @property
    def speedup(self) -> float | None:
        return float(np.median(self.speedups)) if self.speedups else None


def speed_accuracy_runs(radius: str | None, scene_name: str = SPEED_SCENE) -> list[tuple[str, list[str]]]:
    """(label, overrides) of the study's runs on ``scene_name``: full DEM, full CNEM, its coupled settings."""
    if scene_name not in SCENE_SETTINGS:
        raise BdcoupleError(f"speed-accuracy has coupled settings for {sorted(SCENE_SETTINGS)}, not '{scene_name}'")
    base = list(SCENE_BASE[scene_name]) + ([f"dem.mean_radius={radius}"] if radius else [])
    runs = [("full DEM", base + ["model=dem"]), ("full CNEM", base + ["model=cnem"])]
    runs += [(f"full CNEM (h_C = {h.replace('mm', ' mm')})", base + ["model=cnem", f"cnem.h={h}"])
             for h in FINER_CNEM.get(scene_name, ())]
    runs += [(label, base + ["model=coupled"] + list(ov)) for label, ov in SCENE_SETTINGS[scene_name]]
    return runs


def run_speed_accuracy(out_dir: Path, scene_name: str = SPEED_SCENE, radius: str | None = None,
                       duration: str | None = None, settings=None, progress: bool = False,
                       repeats: int = 1) -> list[SpeedRow]:
    """Run the study; write results.json, table.md and speed_accuracy.png into ``out_dir``.

    ``repeats`` timed passes over all the runs, one pass after the other (interleaved, so that a drift of
    the machine's speed reaches every setting alike): the wall is the median of the passes, the speed-up
    the median of the ratios within each pass, both with their range; the errors are the first pass's,
    and every later pass's history is compared with it (a deterministic run reproduces it exactly)."""
    if repeats < 1:
        raise BdcoupleError(f"repeats must be at least 1, not {repeats}")
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = settings if settings is not None else speed_accuracy_runs(radius, scene_name)
    if duration:
        runs = [(label, ov + [f"time.duration={duration}"]) for label, ov in runs]
    scenes = [(label, load_scene(scene_name, ov), ov) for label, ov in runs]
    # warm-up: one short run per setting builds and caches its packing (and the numba kernels)
    for i, (label, scene, ov) in enumerate(scenes):
        # a cold packing of 10^4-10^5 spheres takes minutes before the DEM's hello (transport.setup_timeout)
        warm = load_scene(scene_name, ov + ["time.duration=1e-9"])
        code, d = _launch(warm, out_dir / "warmup" / f"run{i}", False)
        if code:
            raise BdcoupleError(f"warm-up run of '{label}' failed ({d}): {_outcome(code, d)[1]}")
    passes: list[list[tuple[float, Path]]] = []   # [pass][run] -> (wall, run folder)
    for rep in range(repeats):
        done = []
        for i, (label, scene, ov) in enumerate(scenes):
            log.info("speed-accuracy: %s%s", label, f" (pass {rep + 1} of {repeats})" if repeats > 1 else "")
            t0 = time.perf_counter()
            code, d = _launch(scene, out_dir / (f"run{i}" if repeats == 1 else f"run{i}-pass{rep + 1}"), progress)
            wall = time.perf_counter() - t0
            if code:
                raise BdcoupleError(f"run '{label}' failed ({d}): {_outcome(code, d)[1]}")
            done.append((wall, d))
        passes.append(done)
    ref = next(i for i, (_, sc, _) in enumerate(scenes) if sc.model == "dem")
    rows: list[SpeedRow] = []
    for i, (label, scene, ov) in enumerate(scenes):
        walls = [p[i][0] for p in passes]
        # the time split of the pass nearest the median wall (a representative step)
        k = int(np.argmin(np.abs(np.asarray(walls) - np.median(walls))))
        s = _summary(passes[k][i][1])
        ts = s.get("time_split") or {}
        loop = max((v["loop_s"] for v in ts.values() if isinstance(v, dict) and "loop_s" in v), default=None)
        run = read_run(passes[0][i][1])
        x_dem = run["dem"].get("fields/x") if "dem" in run.get("roles", []) else None
        n_part = None if x_dem is None else int(np.shape(x_dem)[0])
        s0 = _summary(passes[0][i][1]) if k else s
        rows.append(SpeedRow(label, scene.model, ov, float(np.median(walls)), loop, int(s0["steps"]), n_part, None,
                             _rel(s0.get("u_mean"), s0.get("theory_u_mean")), _rel(s0.get("f0"), s0.get("theory_f0")),
                             ts.get("coupling_overhead_fraction"),
                             {key: v for key, v in ts.items() if isinstance(v, dict)}, walls,
                             [p[ref][0] / p[i][0] for p in passes]))
    t_ref, y_ref = free_end_history(passes[0][ref][1])
    for i, r in enumerate(rows):
        t, y = free_end_history(passes[0][i][1])
        r.rel_l2 = history_rel_l2(t, y, t_ref, y_ref)
        for p in passes[1:]:
            r.repeat_l2.append(history_rel_l2(*free_end_history(p[i][1]), t, y))
    (out_dir / "results.json").write_text(json.dumps([{**asdict(r), "speedup": r.speedup} for r in rows], indent=2))
    (out_dir / "table.md").write_text(format_speed_table(rows, scene_name))
    plot_speed_accuracy(rows, out_dir / "speed_accuracy.png", scene_name)
    return rows


def _rel(value, ref):
    return None if value is None or not ref else float(value / ref - 1.0)


def _pct(x, digits=2):
    return "–" if x is None else f"{100 * x:+.{digits}f} %"


def format_speed_table(rows: list[SpeedRow], scene_name: str) -> str:
    ref = next(r for r in rows if r.model == "dem")
    front = set(pareto_front([r.wall_s for r in rows], [max(r.rel_l2, 1e-6) for r in rows]))
    lines = [f"# Speed against accuracy: {scene_name}", "",
             "Error: relative L2 of the free-end history against the full-DEM run; wall: the whole run "
             "(process start-up, set-up, stepping, output) with the packings cached; speed-up: full-DEM wall / wall; "
             "overhead: the share of the coupled step the interface and the messaging take (the slower solver's wait).",
             "",
             "| run | particles | steps | wall (s) | speed-up | rel L2 vs full DEM | u_mean vs theory | f0 vs theory "
             "| overhead | Pareto |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    n_pass = max(len(r.walls) for r in rows)
    for i, r in enumerate(rows):
        ovh = "–" if r.overhead is None else f"{100 * r.overhead:.1f} %"
        wall, speedup = f"{r.wall_s:.1f}", f"{ref.wall_s / r.wall_s:.2f}x"
        if len(r.walls) > 1:  # the range over the passes
            wall += f" ({min(r.walls):.1f}-{max(r.walls):.1f})"
            speedup = f"{r.speedup:.2f}x ({min(r.speedups):.2f}-{max(r.speedups):.2f})"
        lines.append(f"| {r.label} | {r.particles if r.particles is not None else '–'} | {r.steps} | {wall} | "
                     f"{speedup} | {100 * r.rel_l2:.2f} % | {_pct(r.u_mean_err)} | "
                     f"{_pct(r.f0_err)} | {ovh} | {'yes' if i in front else ''} |")
    if n_pass > 1:
        worst = max((x for r in rows for x in r.repeat_l2), default=0.0)
        lines += ["", f"{n_pass} timed passes, one after the other: wall = the median (range), speed-up = the median "
                      f"(range) of the full-DEM wall over the run's within each pass. The later passes' free-end "
                      f"histories lie at most {100 * worst:.2g} % (rel L2) from the first pass's"
                      + (" (every run reproduced exactly)." if worst == 0 else ".")]
    lines += ["", "Time split per process (ms per step; share of the step loop):", ""]
    for r in rows:
        parts = []
        for role in ("dem", "cnem", "interface"):
            v = r.split.get(role)
            if v:
                fr = ", ".join(f"{k[:-9]} {100 * x:.0f} %" for k, x in sorted(v.items()) if k.endswith("_fraction"))
                parts.append(f"{role} {1e3 * v['step_s']:.2f} ms ({fr})")
        lines.append(f"- {r.label}: " + "; ".join(parts))
    return "\n".join(lines) + "\n"


def plot_speed_accuracy(rows: list[SpeedRow], path: Path, scene_name: str) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 6.5))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    floor = 1e-4  # the full-DEM reference has zero error: drawn on the floor of the log axis
    x = [r.wall_s for r in rows]
    y = [max(r.rel_l2, floor) for r in rows]
    colours = {"dem": "C0", "cnem": "C1", "coupled": "C2"}
    for k, (r, xi, yi) in enumerate(zip(rows, x, y), start=1):  # numbered points, labels in the legend
        ax.scatter([xi], [yi], color=colours.get(r.model, "k"), s=40, zorder=3,
                   label=f"{k}: {r.label} ({xi:.1f} s, {100 * r.rel_l2:.2f} %)")
        ax.annotate(str(k), (xi, yi), textcoords="offset points", xytext=(5, 5 if k % 2 else -11), fontsize=8)
        if len(r.walls) > 1:  # the walls' range over the timed passes
            ax.errorbar([xi], [yi], xerr=[[xi - min(r.walls)], [max(r.walls) - xi]], color=colours.get(r.model, "k"),
                        lw=1, capsize=3, zorder=2)
    front = pareto_front(x, y)
    ax.step([x[i] for i in front], [y[i] for i in front], where="post", color="k", lw=1, ls="--",
            label="Pareto front")
    ax.axhline(0.02, color="C3", lw=0.8, ls=":", label="2 % (the coupled goal)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time [s] (same machine, same invocation)")
    ax.set_ylabel("relative L2 error of the free-end history vs full DEM")
    ax.set_title(f"speed against accuracy: {scene_name} (full DEM drawn at {floor:g})", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="center left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


# ----------------------------------------------------------------------------- stability
STABILITY_SCENE = "validation-tension"
DT_FACTORS = (0.95, 0.99, 1.01, 1.05, 1.2)
STABILITY_STEPS = 800  # an unstable mode at 1.01 dt_crit grows ~1.2x a step: 800 steps lift round-off past blow-up
EPSILONS = (0.05, 0.005, 0.0005, 5e-5)
COUPLED_DURATION = "150us"  # two periods of the validation beam's f0: enough for u_mean, Cond and the residual
MAX_FACTOR = 3.0  # stop looking for the failing step above 3 dt_crit


@dataclass
class StabilityRow:
    method: str
    parameter: str
    value: str
    outcome: str
    message: str
    cond_A: float | None = None
    residual: float | None = None
    detail: str = ""


def _critical_steps(scene_name: str, base: list[str], out_dir: Path) -> dict[str, float]:
    """Predicted critical steps (s) per model: from a one-step run of each (dt = safety dt_crit)."""
    crit = {}
    for model in ("dem", "cnem", "coupled"):
        sc = load_scene(scene_name, base + [f"model={model}", "time.duration=1e-9"])
        code, d = _launch(sc, out_dir / f"crit-{model}", False)
        if code:
            raise BdcoupleError(f"critical-step run of {model} failed: {_outcome(code, d)[1]}")
        run = read_run(d)
        if model == "coupled":
            a = run["interface"]["attrs"]
            crit["coupled"] = min(float(a["dt_crit_dem"]), float(a["dt_crit_cnem"]))
            crit["coupled_dem"], crit["coupled_cnem"] = float(a["dt_crit_dem"]), float(a["dt_crit_cnem"])
        else:
            crit[model] = float(run[model]["attrs"]["dt"]) / sc.time.safety
    return crit


def run_stability(out_dir: Path, scene_name: str = STABILITY_SCENE, radius: str | None = None,
                  factors=DT_FACTORS, epsilons=EPSILONS, junction: bool = True,
                  progress: bool = False) -> list[StabilityRow]:
    """Run the stability study; write results.json and table.md into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    base = [f"dem.mean_radius={radius}"] if radius else []
    crit = _critical_steps(scene_name, base, out_dir)
    rows: list[StabilityRow] = []
    for model in ("dem", "cnem", "coupled"):
        largest = None
        todo = list(factors)
        while todo:
            f = todo.pop(0)
            dt = f * crit[model]
            ov = base + [f"model={model}", f"time.dt={dt!r}", "time.allow_unstable=true",
                         f"time.duration={STABILITY_STEPS * dt!r}"]
            code, d = _launch(load_scene(scene_name, ov), out_dir / f"dt-{model}-{f}", progress)
            outcome, msg = _outcome(code, d)
            if code == 0:
                largest = f if largest is None or f > largest else largest
                if not todo and f < MAX_FACTOR:  # still stable at the last factor: find where it fails
                    todo.append(round(f * 1.25, 4))
            rows.append(StabilityRow(model, "dt / dt_crit (predicted)", f"{f:g}", outcome, msg,
                                     detail=f"dt_crit {crit[model]:.4g} s"))
        rows.append(StabilityRow(model, "largest stable dt / dt_crit", "–",
                                 "–" if largest is None else f"{largest:g}", "",
                                 detail=("coupled: dt_crit = min(dem %.4g s, cnem %.4g s)"
                                         % (crit["coupled_dem"], crit["coupled_cnem"])) if model == "coupled" else ""))
    # eps -> 0 (the weights' floor): conditioning and behaviour
    short = [f"time.duration={COUPLED_DURATION}"]
    for eps in epsilons:
        ov = base + short + ["model=coupled", f"coupling.eps={eps}"]
        rows.append(_coupled_row(scene_name, ov, "coupling.eps", f"{eps:g}", out_dir / f"eps-{eps}", progress))
    # eps = 0 is outside the scene's range: refused before anything starts
    rows.append(_scene_error_row(scene_name, base + ["model=coupled", "coupling.eps=0"], "coupling.eps", "0"))
    # L2 coupling (l = 0) with a fine mediator against H1 (l = h_B)
    fine = load_scene(scene_name, base).dem.mean_radius * 2
    for l_val, name in (("0", "L2 (l = 0)"), ("auto", "H1 (l = h_B)")) if junction else ():
        ov = base + short + ["model=coupled", f"coupling.h_B={fine!r}", f"coupling.l={l_val}"]
        rows.append(_coupled_row(scene_name, ov, f"{name}, fine mediator h_B = 2 R", f"{fine * 1e3:g} mm",
                                 out_dir / f"l-{l_val}", progress))
    # a mediator finer than the particles: A singular, refused by the interface before any step
    ov = base + short + ["model=coupled", f"coupling.h_B={fine / 4!r}"]
    rows.append(_coupled_row(scene_name, ov, "mediator finer than the particles h_B = R / 2", f"{fine / 4 * 1e3:g} mm",
                             out_dir / "hB-too-fine", progress))
    # above the CNEM cutoff (1D packet, k h_C = 4 > pi)
    rows.append(_cutoff_row(out_dir / "cutoff", progress))
    (out_dir / "results.json").write_text(json.dumps([asdict(r) for r in rows], indent=2))
    (out_dir / "table.md").write_text(format_stability_table(rows, scene_name, crit))
    return rows


def _coupled_row(scene_name, ov, parameter, value, run_dir, progress) -> StabilityRow:
    code, d = _launch(load_scene(scene_name, ov), run_dir, progress)
    outcome, msg = _outcome(code, d)
    cond = res = None
    detail = ""
    try:
        s = _summary(d)
        cond, res = s.get("cond_A"), s.get("max_constraint_residual")
        if s.get("u_mean") is not None and s.get("theory_u_mean"):
            detail = f"u_mean {_pct(_rel(s['u_mean'], s['theory_u_mean']))}, drift {s.get('energy_drift', 0):.2g}"
        if s.get("dt"):
            detail += f", dt {s['dt']:.3g} s ({s.get('steps')} steps)"
    except Exception as exc:  # a failed run may not have a summary
        detail = f"no summary: {exc}"
    return StabilityRow("coupled", parameter, value, outcome, msg, cond, res, detail)


def _scene_error_row(scene_name, ov, parameter, value) -> StabilityRow:
    cmd = [sys.executable, "-m", "common.cli.main", "check", scene_name] + [x for o in ov for x in ("--set", o)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    msg = (p.stderr.strip().splitlines() or [""])[-1].split("bdcouple: ", 1)[-1]  # without the log prefix
    return StabilityRow("coupled", parameter, value, f"exit {p.returncode} (scene refused)", msg)


def _cutoff_row(run_dir, progress) -> StabilityRow:
    code, d = _launch(packet_scene(4.0, "cubic"), run_dir, progress)
    outcome, msg = _outcome(code, d)
    s = _summary(d) if code == 0 else {}
    detail = (f"reflected {100 * s['reflected_energy_fraction']:.2f} %, transmitted "
              f"{100 * s['transmitted_energy_fraction']:.2f} % of the packet energy") if s else ""
    return StabilityRow("coupled 1D", "packet above the CNEM cutoff", "k h_C = 4", outcome, msg,
                        s.get("cond_A"), s.get("max_constraint_residual"), detail)


def format_stability_table(rows: list[StabilityRow], scene_name: str, crit: dict) -> str:
    lines = [f"# Stability: {scene_name}", "",
             "Predicted critical steps: " + ", ".join(f"{k} {v:.4g} s" for k, v in crit.items()) + ". "
             f"Each dt run: {STABILITY_STEPS} steps at dt = f dt_crit with time.allow_unstable = true.", "",
             "| method | parameter | value | outcome | how it is reported | Cond(A) | residual (m/s) | detail |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cond = "–" if r.cond_A is None else f"{r.cond_A:.3g}"
        res = "–" if r.residual is None else f"{r.residual:.2g}"
        msg = r.message.replace("|", "/") or ("ran to the end" if r.outcome == "ok" else "")
        lines.append(f"| {r.method} | {r.parameter} | {r.value} | {r.outcome} | {msg} | {cond} | {res} | "
                     f"{r.detail} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- bdcouple.studies entry points
def speed_accuracy(out_dir: Path, *, scene: str | None = None, radius: str | None = None, duration: str | None = None,
                   repeats: int = 1, progress: bool = False, overrides: list | None = None, **_) -> None:
    """``bdcouple study speed-accuracy`` (a pulse-loaded scene: the fracture study, :mod:`.spall_speed`; a notched
    box that can break: :mod:`.notched_speed`, the only one that takes ``overrides``)."""
    from interface_server.studies.notched_speed import is_notched_scene, run_notched_speed
    from interface_server.studies.spall_speed import is_fracture_scene, run_spall_speed

    if scene and is_notched_scene(scene):
        run_notched_speed(out_dir, scene, radius=radius, progress=progress,
                          overrides=list(overrides or []) + ([f"time.duration={duration}"] if duration else []))
        return
    if overrides:
        raise BdcoupleError("study speed-accuracy: --set is taken by the notched box's study only (--scene notched-fracture)")
    if scene and is_fracture_scene(scene):
        run_spall_speed(out_dir, scene, radius=radius, progress=progress)
        return
    run_speed_accuracy(out_dir, duration=duration, repeats=repeats, radius=radius, progress=progress,
                       **({"scene_name": scene} if scene else {}))


def stability(out_dir: Path, *, scene: str | None = None, radius: str | None = None, progress: bool = False,
              **_) -> None:
    """``bdcouple study stability``."""
    run_stability(out_dir, radius=radius, progress=progress, **({"scene_name": scene} if scene else {}))
