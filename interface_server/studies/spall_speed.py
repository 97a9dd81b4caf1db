"""``bdcouple study speed-accuracy --scene spall-bar``: speed against accuracy for fracture.

In one sitting: the full DEM (the reference), the full CNEM (which cannot fracture), the coupled bar
at several DEM-region lengths (the DEM at the free end, where the bar spalls) and ``regions.dem =
"auto"``. Each run's wall time (x) against its error (y), the largest of four relative errors against
the full DEM: the first failure's time, the spall plane's distance from the free face, the count of
broken bonds, and the free face's velocity history up to the reference's spall time (rel L2). A run
that does not fracture has error 1 (100 %): the full CNEM's missing fracture is drawn as an error,
not left out. Coupled runs use ``coupling.on_crack_in_zone = "warn"`` so that a crack in a bridging
zone is counted (``crack_in_zone_bonds`` in the table) rather than stopping the study.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from common.errors import BdcoupleError
from common.io.results import read_run
from common.io.report_data import run_scene
from common.io.scene import load_scene
from common.numerics.histories import rel_l2
from common.numerics.spall import free_face
from interface_server.studies.speed import _launch, _outcome, _summary, pareto_front

log = logging.getLogger(__name__)

WARN = "coupling.on_crack_in_zone=warn"
#: the coupled runs hold the full DEM's own particles (dem.packing = body) and every run is struck at x = 0
#: (the coupled bar's face, the CNEM's): the runs then differ by the model, not by the packing or the end met
BODY, FACE = "dem.packing=body", "load.face=start"
#: (label, overrides) of the runs after the two full models: the DEM region's lengths along the 40 mm bar
SPALL_SETTINGS = (
    ("coupled, DEM on [8, 40] mm (the scene's)", ["model=coupled", WARN, BODY]),
    ("coupled, DEM on [20, 40] mm", ["model=coupled", "regions.dem_start=20mm", WARN, BODY]),
    ("coupled, DEM on [28, 40] mm", ["model=coupled", "regions.dem_start=28mm", WARN, BODY]),
    ("coupled, DEM on [32, 40] mm", ["model=coupled", "regions.dem_start=32mm", WARN, BODY]),
    ("auto (regions.dem = auto)", ["model=coupled", "regions.dem=auto", WARN, BODY]),
)


@dataclass
class SpallRow:
    label: str
    model: str
    overrides: list
    wall_s: float
    particles: int | None
    broken_bonds: int | None
    first_failure_time: float | None
    spall_distance: float | None
    crack_in_zone: bool
    errors: dict            # name -> relative error against the full DEM (None: the reference)
    error: float            # the largest of them (1.0 for a run that does not fracture)


def _free_face(run_dir: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, v): the free face's velocity out of the bar (along its outward normal: the full models' free
    face is x = 0, a coupled bar's x = length), or None without a DEM."""
    run = read_run(run_dir)
    d = run.get("dem")
    scene = run_scene(run)
    if not isinstance(d, dict) or "rear_face/velocity" not in d or scene is None:
        return None
    _, outward = free_face(scene.geometry.length, scene.load.face)
    return np.asarray(d["time"], float), outward * np.asarray(d["rear_face/velocity"], float)


def _start(scene_name: str, overrides: list, run_dir: Path, progress: bool) -> tuple[int, Path]:
    """Resolve the scene as ``bdcouple run`` does (the automatic region's pre-run, the calibrations), then
    launch it."""
    from common.cli.resolve import resolve_scene

    scene, _ = resolve_scene(load_scene(scene_name, overrides))
    return _launch(scene, run_dir, progress)


def spall_errors(s: dict, ref: dict, face, face_ref) -> dict:
    """Relative errors of a run's fracture against the reference's (module doc); a missing quantity of a
    run that should have it (the reference has) is an error of 1."""
    out = {}
    for key in ("first_failure_time", "spall_distance", "broken_bonds"):
        v, r = s.get(key), ref.get(key)
        if r is None or not r:
            out[key] = None
        elif v is None:
            out[key] = 1.0
        else:
            out[key] = abs(float(v) / float(r) - 1.0)
    t_end = ref.get("spall_time")
    if face is None or face_ref is None or t_end is None:
        out["free_face_rel_l2"] = None if face_ref is None else 1.0
    else:
        keep = face_ref[0] <= t_end
        mine = face[0] <= t_end
        out["free_face_rel_l2"] = rel_l2(face[0][mine], face[1][mine], face_ref[0][keep], face_ref[1][keep])
    return out


def worst(errors: dict) -> float:
    vals = [v for v in errors.values() if v is not None]
    return max(vals) if vals else 0.0


def run_spall_speed(out_dir: Path, scene_name: str = "spall-bar", radius: str | None = None,
                    settings=SPALL_SETTINGS, progress: bool = False) -> list[SpallRow]:
    """Run the study; write results.json, table.md and speed_accuracy.png into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    base = [f"dem.mean_radius={radius}"] if radius else []
    runs = [("full DEM", base + ["model=dem", FACE]), ("full CNEM (no fracture)", base + ["model=cnem", FACE])]
    runs += [(label, base + list(ov)) for label, ov in settings]
    scenes = [(label, load_scene(scene_name, ov), ov) for label, ov in runs]
    for i, (label, _, ov) in enumerate(scenes):  # warm-up: packings, calibrations, the auto pre-run, kernels
        code, d = _start(scene_name, ov + ["time.duration=1e-9"], out_dir / "warmup" / f"run{i}", False)
        if code:
            raise BdcoupleError(f"warm-up run of '{label}' failed ({d}): {_outcome(code, d)[1]}")
    done = []
    for i, (label, scene, ov) in enumerate(scenes):
        log.info("speed-accuracy (fracture): %s", label)
        t0 = time.perf_counter()  # the resolution counts: the automatic region's pre-run (cached by the warm-up)
        code, d = _start(scene_name, ov, out_dir / f"run{i}", progress)
        wall = time.perf_counter() - t0
        if code:
            raise BdcoupleError(f"run '{label}' failed ({d}): {_outcome(code, d)[1]}")
        done.append((wall, d))
    ref_s = _summary(done[0][1])
    ref_face = _free_face(done[0][1])
    rows = []
    for (label, scene, ov), (wall, d) in zip(scenes, done):
        s = _summary(d)
        run = read_run(d)
        x_dem = run["dem"].get("fields/x") if "dem" in run.get("roles", []) else None
        errs = {} if d == done[0][1] else spall_errors(s, ref_s, _free_face(d), ref_face)
        rows.append(SpallRow(label, s.get("model") or scene.model, ov, wall,
                             None if x_dem is None else int(np.shape(x_dem)[0]), s.get("broken_bonds"),
                             s.get("first_failure_time"), s.get("spall_distance"),
                             bool(s.get("crack_in_zone_time") is not None), errs, worst(errs)))
    (out_dir / "results.json").write_text(json.dumps([asdict(r) for r in rows], indent=2))
    (out_dir / "table.md").write_text(format_table(rows, scene_name))
    plot(rows, out_dir / "speed_accuracy.png", scene_name)
    return rows


def _p(x) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def format_table(rows: list[SpallRow], scene_name: str) -> str:
    ref = rows[0]
    front = set(pareto_front([r.wall_s for r in rows], [max(r.error, 1e-4) for r in rows]))
    lines = [f"# Speed against accuracy for fracture: {scene_name}", "",
             "Error: the largest relative error against the full DEM of the first failure's time, the spall "
             "plane's distance, the broken bonds' count and the free face's velocity up to the spall (rel L2); "
             "1 (100 %) for a run that does not fracture. Wall: the whole run with the caches warm.", "",
             "| run | particles | wall (s) | speed-up | broken bonds | first failure | spall plane | "
             "error: first / plane / bonds / free face | error | crack in a zone | Pareto |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(rows):
        e = r.errors
        errs = " / ".join(_p(e.get(k)) for k in ("first_failure_time", "spall_distance", "broken_bonds",
                                                 "free_face_rel_l2")) if e else "reference"
        ff = "–" if r.first_failure_time is None else f"{r.first_failure_time * 1e6:.2f} us"
        sp = "–" if r.spall_distance is None else f"{r.spall_distance * 1e3:.2f} mm"
        lines.append(f"| {r.label} | {r.particles if r.particles is not None else '–'} | {r.wall_s:.1f} | "
                     f"{ref.wall_s / r.wall_s:.2f}x | {r.broken_bonds if r.broken_bonds is not None else '–'} | {ff} | "
                     f"{sp} | {errs} | {_p(r.error) if e else '–'} | {'yes' if r.crack_in_zone else ''} | "
                     f"{'yes' if i in front else ''} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[SpallRow], path: Path, scene_name: str) -> Path:
    from common.io.figures import new_figure, save

    fig = new_figure(10, 6)
    ax = fig.subplots()
    floor = 1e-3  # the reference's zero error, drawn on the floor of the log axis
    x = [r.wall_s for r in rows]
    y = [max(r.error, floor) for r in rows]
    colours = {"dem": "C0", "cnem": "C1", "coupled": "C2"}
    for k, (r, xi, yi) in enumerate(zip(rows, x, y), start=1):
        ax.scatter([xi], [yi], color=colours.get(r.model, "k"), s=40, zorder=3,
                   label=f"{k}: {r.label} ({xi:.1f} s, {100 * r.error:.1f} %)")
        ax.annotate(str(k), (xi, yi), textcoords="offset points", xytext=(5, 5 if k % 2 else -11), fontsize=8)
    front = pareto_front(x, y)
    ax.step([x[i] for i in front], [y[i] for i in front], where="post", color="k", lw=1, ls="--", label="Pareto front")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time (s), same machine, same invocation")
    ax.set_ylabel("largest relative error against the full DEM")
    ax.set_title(f"speed against accuracy for fracture: {scene_name} (full DEM drawn at {floor:g}; no fracture = 1)",
                 fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    save(fig, Path(path), [])
    return Path(path)


def is_fracture_scene(scene_name: str) -> bool:
    """A pulse-loaded scene: its speed-accuracy study is this one's."""
    try:
        return load_scene(scene_name).load.kind == "pulse"
    except BdcoupleError:
        return False
