"""``bdcouple study speed-accuracy --scene notched-fracture``: speed against accuracy for the notched box.

In one sitting, every run with ``dem.packing = "body"`` (the coupled DEM holds the full DEM's own particles):
the full DEM (the reference), the full CNEM (which cannot fracture) and the coupled box CNEM | DEM | CNEM at
several DEM-region lengths centred on the notch (:data:`NOTCHED_SETTINGS`, placed around the scene's
``geometry.notch_x`` so that a longer box given with ``--set`` keeps them there). Each run's wall time (x)
against its error (y), the largest of three errors against the full DEM:

* the first failure's time, relative;
* the first broken bond: 0 if its midpoint's x lies within one mean diameter (2 ``dem.mean_radius``) of the
  full DEM's, else 1 (another bond broke first: a wrong crack start);
* the count of broken bonds at the end (``time.duration``), relative.

A run that does not fracture (the full CNEM) has error 1 (100 %) on all three: drawn, not left out. A run
meets the accuracy (:func:`meets`) with its first failure within 5 %, the same first bond and its broken
bonds within 10 %. Coupled runs use ``coupling.on_crack_in_zone = "warn"``: a crack reaching a bridging zone
is counted in the table rather than stopping the study. The wall time is the whole run (``bdcouple run``'s
resolution, process start-up, set-up, stepping, output) with the packings and kernels cached by a warm-up
pass; beside it the cost model's estimate (:func:`common.numerics.cost.estimate`) of the same scene.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.errors import BdcoupleError
from common.io.results import read_run
from common.io.scene import Scene, load_scene
from interface_server.studies.spall_speed import WARN, _p, _start, worst
from interface_server.studies.speed import _outcome, _summary, pareto_front

log = logging.getLogger(__name__)

BODY = "dem.packing=body"  # the same particles in every model: the runs differ by the coupling alone
#: (half-length of the DEM region about the notch centre in m, extra overrides, the label's note): the coupled
#: runs (docs/studies.md 10 has what they measured). With the
#: scene's h_C = h_B = 5 mm the zones are L_B = 10 mm long (the loader's minimum, 2 h_C) and the notch
#: (4 mm wide) must lie in the region's pure part: the half-length is at least 12 mm. The zones' clearance
#: from the notch faces is (half-length - L_B - notch_width / 2): 8, 5, 3 mm for the first three; the last
#: region is shorter with a finer continuum and mediator (h_C = h_B = 2.5 mm, L_B = 5 mm: 3 mm clear). At
#: R = 0.5 mm the crack runs ~3 mm past a notch face: 3 mm of clearance lets it reach a zone there.
NOTCHED_SETTINGS = (
    (20e-3, [], ""),
    (17e-3, [], ""),
    (15e-3, [], ""),
    (10e-3, ["cnem.h=2.5mm", "coupling.h_B=2.5mm", "coupling.L_B=5mm"], "h_C = h_B = 2.5 mm, L_B 5 mm"),
)
#: the accuracy a coupled run must meet (issue 22: the notched box)
FIRST_FAILURE_TOL = 0.05
BROKEN_BONDS_TOL = 0.10
#: the speed-up the coupling must reach against the full DEM at that accuracy
SPEEDUP_GOAL = 8.0


@dataclass
class NotchedRow:
    label: str
    model: str
    overrides: list
    wall_s: float             # the whole run, measured here
    run_wall_s: float | None  # the run's own wall time (its summary's wall_time_s)
    estimate_s: float | None  # the cost model's estimate of the same scene (set-up + steps)
    steps: int | None
    particles: int | None
    cnem_nodes: int | None
    dem_fraction: float | None  # the DEM region's share of the box's length (1 for the full DEM)
    broken_bonds: int | None
    first_failure_time: float | None
    first_failure_x: float | None
    first_bond_distance: float | None   # 3D distance of its first broken bond's midpoint from the reference's
    crack_in_zone: bool
    errors: dict              # name -> error against the full DEM ({} for the reference itself)
    error: float              # the largest of them
    meets: bool | None        # the accuracy above (None for the reference)
    step_s: float | None = None       # the slowest process's step (its loop / steps), measured
    estimate_step_s: float | None = None  # the cost model's step
    split: dict = field(default_factory=dict)  # role -> its summary's time split (step_s, parts' shares)


def is_notched_scene(scene_name: str) -> bool:
    """A notched box whose DEM can break: its speed-accuracy study is this one's."""
    try:
        s = load_scene(scene_name)
    except BdcoupleError:
        return False
    return s.geometry.kind == "notched-box" and s.dem.failure != "none"


def coupled_settings(scene: Scene, settings=NOTCHED_SETTINGS) -> list[tuple[str, list[str], float]]:
    """(label, overrides, DEM fraction) of the coupled runs: each region centred on the scene's notch."""
    g = scene.geometry
    out = []
    for half, extra, note in settings:
        a, b = g.notch_x - half, g.notch_x + half
        ov = ["model=coupled", f"regions.dem_start={a * 1e3:.6g}mm", f"regions.dem_end={b * 1e3:.6g}mm", WARN]
        label = f"coupled, DEM on [{a * 1e3:.4g}, {b * 1e3:.4g}] mm"
        if note:
            label += f" ({note})"
        out.append((label, ov + list(extra), (b - a) / g.length))
    return out


def study_runs(scene_name: str, overrides: list[str] = (), radius: str | None = None,
               settings=NOTCHED_SETTINGS) -> list[tuple[str, list[str], float | None]]:
    """(label, overrides, DEM fraction) of every run: full DEM, full CNEM, the coupled settings. A setting the
    scene loader refuses (a zone over the notch, no pure DEM part) raises here, before any run."""
    base = [BODY] + list(overrides) + ([f"dem.mean_radius={radius}"] if radius else [])
    runs = [("full DEM", base + ["model=dem"], 1.0), ("full CNEM (cannot fracture)", base + ["model=cnem"], 0.0)]
    scene = load_scene(scene_name, base + ["model=dem"])  # the box (the scene's own region may not fit a new one)
    runs += [(label, base + ov, frac) for label, ov, frac in coupled_settings(scene, settings)]
    for label, ov, _ in runs:
        load_scene(scene_name, ov)  # refused settings fail here, naming the field
    return runs


def notched_errors(s: dict, ref: dict, diameter: float) -> dict:
    """The errors of module doc of a run's summary ``s`` against the reference's ``ref`` (both with
    ``first_failure_time``, ``first_failure_x``, ``broken_bonds``); ``diameter``: the mean particle diameter."""
    if ref.get("first_failure_time") is None or not ref.get("broken_bonds"):
        raise BdcoupleError("the full DEM did not fracture within time.duration: lengthen it (--set time.duration=...)")
    out = {}
    t, t_ref = s.get("first_failure_time"), float(ref["first_failure_time"])
    out["first_failure_time"] = 1.0 if t is None else abs(float(t) - t_ref) / t_ref
    x = s.get("first_failure_x")
    out["first_bond"] = 0.0 if x is not None and abs(float(x) - float(ref["first_failure_x"])) <= diameter else 1.0
    n = s.get("broken_bonds")
    n_ref = float(ref["broken_bonds"])  # |n - n_ref| / n_ref: 88 against 80 is 10 % exactly (counts are integers)
    out["broken_bonds"] = 1.0 if n is None else abs(float(n) - n_ref) / n_ref
    return out


def meets(errors: dict) -> bool:
    """First failure within 5 %, the same first bond, broken bonds within 10 % (the inclusive bounds)."""
    return (errors["first_failure_time"] <= FIRST_FAILURE_TOL and errors["first_bond"] == 0.0
            and errors["broken_bonds"] <= BROKEN_BONDS_TOL)


def best_coupled(rows: list[NotchedRow]) -> NotchedRow | None:
    """The fastest coupled run that meets the accuracy, or None."""
    ok = [r for r in rows if r.model == "coupled" and r.meets]
    return min(ok, key=lambda r: r.wall_s) if ok else None


def _first_bond(run_dir: Path) -> np.ndarray | None:
    """The first broken bond's midpoint (3D, m) of a run, or None."""
    d = read_run(run_dir).get("dem")
    if not isinstance(d, dict) or d.get("fracture/bond_midpoint") is None:
        return None
    tf = np.asarray(d["fracture/bond_t_fail"])
    last = tf[-1] if tf.ndim == 2 else tf
    broken = np.flatnonzero(np.isfinite(last))
    if not broken.size:
        return None
    return np.asarray(d["fracture/bond_midpoint"])[broken[np.argmin(last[broken])]]


def run_notched_speed(out_dir: Path, scene_name: str = "notched-fracture", radius: str | None = None,
                      overrides: list[str] = (), settings=NOTCHED_SETTINGS, progress: bool = False) -> list[NotchedRow]:
    """Run the study; write results.json, table.md and speed_accuracy.png into ``out_dir``."""
    from common.numerics.cost import estimate

    out_dir.mkdir(parents=True, exist_ok=True)
    runs = study_runs(scene_name, overrides, radius, settings)
    for i, (label, ov, _) in enumerate(runs):  # warm-up: the packing, the calibrations, the kernels
        code, d = _start(scene_name, ov + ["time.duration=1e-9"], out_dir / "warmup" / f"run{i}", False)
        if code:
            raise BdcoupleError(f"warm-up run of '{label}' failed ({d}): {_outcome(code, d)[1]}")
    done = []
    for i, (label, ov, _) in enumerate(runs):
        log.info("speed-accuracy (notched box): %s", label)
        t0 = time.perf_counter()
        code, d = _start(scene_name, ov, out_dir / f"run{i}", progress)
        wall = time.perf_counter() - t0
        if code:
            raise BdcoupleError(f"run '{label}' failed ({d}): {_outcome(code, d)[1]}")
        done.append((wall, d))
    ref_scene = load_scene(scene_name, runs[0][1])
    diameter = 2.0 * ref_scene.dem.mean_radius
    ref_s = _summary(done[0][1])
    ref_bond = _first_bond(done[0][1])
    rows = []
    for k, ((label, ov, frac), (wall, d)) in enumerate(zip(runs, done)):
        scene = load_scene(scene_name, ov)
        s = _summary(d)
        est = estimate(scene)
        bond = _first_bond(d)
        errs = {} if k == 0 else notched_errors(s, ref_s, diameter)
        rows.append(NotchedRow(
            label, scene.model, ov, wall, s.get("wall_time_s"), est.wall_s, s.get("steps"),
            est.particles if scene.model != "cnem" else None, est.cnem_nodes if scene.model != "dem" else None,
            frac, s.get("broken_bonds"), s.get("first_failure_time"), s.get("first_failure_x"),
            None if bond is None or ref_bond is None else float(np.linalg.norm(bond - ref_bond)),
            bool(s.get("crack_in_zone_time") is not None), errs, worst(errs), None if k == 0 else meets(errs)))
        ts = {role: v for role, v in (s.get("time_split") or {}).items() if isinstance(v, dict) and "step_s" in v}
        rows[-1].step_s = max((v["step_s"] for v in ts.values()), default=None)
        rows[-1].estimate_step_s, rows[-1].split = est.step_s, ts
    particles = _measured_particles(done)
    for r, n in zip(rows, particles):
        if n is not None:
            r.particles = n
    (out_dir / "results.json").write_text(json.dumps([asdict(r) for r in rows], indent=2))
    (out_dir / "table.md").write_text(format_table(rows, scene_name, overrides, radius))
    plot(rows, out_dir / "speed_accuracy.png", scene_name, _subtitle(ref_scene))
    return rows


def replot(out_dir: Path, scene_name: str = "notched-fracture", subtitle: str = "") -> list[NotchedRow]:
    """table.md and speed_accuracy.png again from a study's results.json (no run)."""
    rows = [NotchedRow(**r) for r in json.loads((Path(out_dir) / "results.json").read_text())]
    (Path(out_dir) / "table.md").write_text(format_table(rows, scene_name))
    plot(rows, Path(out_dir) / "speed_accuracy.png", scene_name, subtitle)
    return rows


def _measured_particles(done) -> list[int | None]:
    out = []
    for _, d in done:
        run = read_run(d)
        x = run["dem"].get("fields/x") if "dem" in run.get("roles", []) else None
        out.append(None if x is None else int(np.shape(x)[-2]))
    return out


def _subtitle(scene: Scene) -> str:
    g = scene.geometry
    return (f"L = {g.length * 1e3:g} mm, notch at {g.notch_x * 1e3:g} mm, R = {scene.dem.mean_radius * 1e3:g} mm, "
            f"{scene.time.duration * 1e6:g} us")


def format_table(rows: list[NotchedRow], scene_name: str, overrides=(), radius: str | None = None) -> str:
    ref = rows[0]
    front = set(pareto_front([r.wall_s for r in rows], [max(r.error, 1e-4) for r in rows]))
    given = " ".join(f"--set {o}" for o in overrides) + (f" --radius {radius}" if radius else "")
    lines = [f"# Speed against accuracy for fracture: {scene_name}" + (f" ({given.strip()})" if given.strip() else ""),
             "",
             "Every run with dem.packing = body (the full DEM's particles). Error: the largest, against the full DEM, "
             "of the first failure's relative time error, the first broken bond (0: its midpoint x within one mean "
             "diameter of the full DEM's, else 100 %) and the broken-bond count's relative error at the end; 100 % "
             "for a run that does not fracture. Meets: first failure within 5 %, the same first bond, broken bonds "
             "within 10 %. Wall: the whole run with the caches warm; estimate: the cost model's (bdcouple check).", "",
             "| run | DEM share | particles | CNEM nodes (cost model) | steps | step (ms), measured / estimate | wall (s) | "
             "estimate (s) | speed-up | broken bonds | first failure | first bond x | error: first / bond / count | "
             "error | meets | crack in a zone | Pareto |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(rows):
        e = r.errors
        errs = " / ".join(_p(e.get(k)) for k in ("first_failure_time", "first_bond", "broken_bonds")) if e else "reference"
        ff = "–" if r.first_failure_time is None else f"{r.first_failure_time * 1e6:.2f} us"
        fx = "–" if r.first_failure_x is None else f"{r.first_failure_x * 1e3:.2f} mm"
        share = "–" if r.dem_fraction is None else f"{100 * r.dem_fraction:.0f} %"
        est = "–" if r.estimate_s is None else f"{r.estimate_s:.1f}"
        step = " / ".join("–" if v is None else f"{1e3 * v:.2f}" for v in (r.step_s, r.estimate_step_s))
        lines.append(f"| {r.label} | {share} | {_n(r.particles)} | {_n(r.cnem_nodes)} | {_n(r.steps)} | {step} | "
                     f"{r.wall_s:.1f} | "
                     f"{est} | {ref.wall_s / r.wall_s:.2f}x | {_n(r.broken_bonds)} | {ff} | {fx} | {errs} | "
                     f"{_p(r.error) if e else '–'} | {'–' if r.meets is None else ('yes' if r.meets else 'no')} | "
                     f"{'yes' if r.crack_in_zone else ''} | {'yes' if i in front else ''} |")
    lines += ["", verdict(rows), "", "Time split per process (ms per step; share of its step loop):", ""]
    for r in rows:
        parts = []
        for role in ("dem", "cnem", "interface"):
            v = r.split.get(role)
            if v:
                fr = ", ".join(f"{k[:-9]} {100 * x:.0f} %" for k, x in sorted(v.items()) if k.endswith("_fraction"))
                parts.append(f"{role} {1e3 * v['step_s']:.2f} ms" + (f" ({fr})" if fr else ""))
        lines.append(f"- {r.label}: " + ("; ".join(parts) or "–"))
    return "\n".join(lines) + "\n"


def verdict(rows: list[NotchedRow]) -> str:
    """One sentence: the fastest coupled run at the accuracy and its speed-up against the goal."""
    ref = rows[0]
    best = best_coupled(rows)
    if best is None:
        return "No coupled run meets the accuracy."
    s = ref.wall_s / best.wall_s
    est = (f"; the cost model predicted {ref.estimate_s / best.estimate_s:.2f}x"
           if ref.estimate_s and best.estimate_s else "")
    goal = (f"the {SPEEDUP_GOAL:g}x goal is met" if s >= SPEEDUP_GOAL
            else f"the {SPEEDUP_GOAL:g}x goal is missed by a factor {SPEEDUP_GOAL / s:.2f}")
    return (f"Fastest coupled run at the accuracy: {best.label}, {best.wall_s:.1f} s against the full DEM's "
            f"{ref.wall_s:.1f} s: " + (f"{s:.2f}x faster" if s >= 1 else f"{1 / s:.2f}x slower (a speed-up of {s:.2f}x)")
            + f"{est}; {goal}.")


def _speed(s: float) -> str:
    return f"{s:.2f}x faster" if s >= 1 else f"{1 / s:.2f}x slower"


def _n(x) -> str:
    return "–" if x is None else f"{x}"


def plot(rows: list[NotchedRow], path: Path, scene_name: str, subtitle: str = "") -> Path:
    from matplotlib.ticker import FuncFormatter

    from common.io.figures import new_figure, save

    fig = new_figure(10, 8.5)
    ax = fig.subplots()
    floor = 1e-3  # the reference's zero error, drawn on the floor of the log axis
    x = [r.wall_s for r in rows]
    y = [max(r.error, floor) for r in rows]
    colours = {"dem": "C0", "cnem": "C1", "coupled": "C2"}
    for k, (r, xi, yi) in enumerate(zip(rows, x, y), start=1):
        c = colours.get(r.model, "k")
        hollow = r.meets is False
        ax.scatter([xi], [yi], s=55, zorder=3, marker="o" if r.model != "dem" else "s",
                   facecolors="none" if hollow else c, edgecolors=c, linewidths=1.5,
                   label=f"{k}: {r.label} ({xi:.1f} s, " + ("reference" if r.meets is None else
                                                              f"{_speed(x[0] / xi)}, error {100 * r.error:.1f} %")
                         + (", misses the accuracy" if hollow else "") + ")")
        ax.annotate(str(k), (xi, yi), textcoords="offset points", xytext=(6, 6 if k % 2 else -12), fontsize=9)
        if r.model == "coupled" and r.errors:  # the two numbers alone: shows what the first bond's site adds
            ax.scatter([xi], [max(r.errors["first_failure_time"], r.errors["broken_bonds"], floor)], marker="x",
                       color=c, s=40, zorder=3, label="first failure and broken bonds alone (the site left out)"
                       if k == next(i for i, q in enumerate(rows, 1) if q.model == "coupled" and q.errors) else None)
    front = pareto_front(x, y)
    ax.step([x[i] for i in front], [y[i] for i in front], where="post", color="k", lw=1, ls="--", label="Pareto front")
    ax.axhline(FIRST_FAILURE_TOL, color="C3", lw=0.8, ls=":", label="5 % (first failure's tolerance)")
    ax.axhline(BROKEN_BONDS_TOL, color="C4", lw=0.8, ls=":", label="10 % (broken bonds' tolerance)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(floor / 2, 2.0)
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))  # 3, 10, 40 s rather than 3 x 10^0
    ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:.0e}"[0] in "235" else ""))
    ax.set_xlabel("wall time (s), same machine, same invocation")
    ax.set_ylabel("largest error against the full DEM")
    ax.set_title(f"speed against accuracy for fracture: {scene_name}" + (f" ({subtitle})" if subtitle else "")
                 + f"\nfull DEM drawn at {floor:g}; no fracture = 1; hollow: misses the accuracy", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(0.0, -0.09), borderaxespad=0.0)
    save(fig, Path(path), [])
    return Path(path)
