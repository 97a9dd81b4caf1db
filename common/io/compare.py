"""``bdcouple compare RUN_A RUN_B [...]``: did my change move the result?

The first run is the reference. For each run: its response history (3D beams: the free end's mean
displacement along the load, or its rotation for a torque, the DEM's where there is one; 1D and
pulse scenes: the first check point both runs have), u_mean and f0 of the report
(:func:`common.io.report.summarize`) and the wall time; against the reference: the history's
relative L2 distance on the common time span (:func:`common.numerics.histories.rel_l2`) and the
differences of u_mean and f0 in %. The PNG overlays the histories (and every check point the runs
share) in engineering units; ``--json`` prints the same table as data.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import BdcoupleError, UsageError
from common.io.figures import new_figure, save, time_unit
from common.io.report_data import array, jsonable, role_data, run_label, run_scene
from common.io.report_plots import AXIAL, checkpoint_panels, checkpoint_quantities, scale
from common.io.results import read_run
from common.io.summary_text import engineering
from common.numerics.histories import rel_l2

# roles whose free end / check points stand for the run, in order of preference (the DEM holds the
# free end in the coupled scenes; a full model has one of the two)
_ROLES = ("dem", "cnem")


def _checkpoints(run: dict, quantity: str) -> dict[str, tuple[float | None, np.ndarray, np.ndarray, str]]:
    """place -> (x, t, history of ``quantity``, role): the check points by place ("x = 25 mm"), the DEM's
    record where both models have one there (a check point is compared with the one at the same x)."""
    out: dict[str, tuple[float | None, np.ndarray, np.ndarray, str]] = {}
    for _, cps in checkpoint_panels(run, list(_ROLES), quantity):
        cp = cps[0]
        key = f"x = {1e3 * cp.position:.4g} mm" if cp.position is not None else cp.name
        out[key] = (cp.position, cp.time, cp.values, cp.role)
    return out


def free_end(run: dict, scene) -> tuple[np.ndarray, np.ndarray, str] | None:
    """(t, response, role) of a 3D beam's free end along the load (the DEM's where there is one), or None."""
    from common.numerics.beam_theory import response_along_load

    if scene is None or scene.dim != 3 or scene.load.kind == "pulse":
        return None
    for role in _ROLES:
        d = role_data(run, role)
        t = array(d, "time")
        y = response_along_load(scene.load.kind, array(d, "free_end/displacement"), array(d, "free_end/rotation"))
        if t is not None and y is not None:
            n = min(len(t), len(y))
            return t[:n], y[:n], role
    return None


def _load(run_dir: Path) -> dict[str, Any]:
    from common.io.report import summarize

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise UsageError(f"run folder not found: {run_dir}")
    run = read_run(run_dir)
    scene = run_scene(run)
    s = summarize(run_dir)
    fe = free_end(run, scene)
    roles = [r for r in _ROLES if role_data(run, r) is not None]
    return {"dir": run_dir, "label": run_label(run, run_dir), "summary": s, "scene": scene, "free_end": fe,
            "run": run, "quantity": checkpoint_quantities(run, roles)[0],
            "response": (s.get("response") or "response") if fe is not None else None}


def _pct(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0 or not (math.isfinite(a) and math.isfinite(b)):
        return None
    return 100.0 * (a / b - 1.0)


def _history(r: dict, name: str | None) -> tuple[np.ndarray, np.ndarray] | None:
    if name is None:
        return None if r["free_end"] is None else r["free_end"][:2]
    cp = r["checkpoints"].get(name)
    return None if cp is None else cp[1:3]


def compare(run_dirs: list[Path]) -> dict[str, Any]:
    """The comparison of runs against the first (module doc), as a JSON-able dict."""
    if len(run_dirs) < 2:
        raise UsageError("compare needs at least two run folders (the first is the reference)")
    runs = [_load(p) for p in run_dirs]
    ref = runs[0]
    # the check points' quantity along the load where every run records it, else their axial velocity
    quantity = ref["quantity"] if all(r["quantity"] == ref["quantity"] for r in runs) else AXIAL[0]
    for r in runs:
        r["checkpoints"] = _checkpoints(r.pop("run"), quantity[0])
    shared = [n for n in ref["checkpoints"] if all(n in r["checkpoints"] for r in runs[1:])]
    use_free_end = all(r["free_end"] is not None for r in runs)
    if use_free_end:
        basis, basis_name = None, f"free-end {ref['response']}"
    elif shared:
        basis, basis_name = shared[0], f"check point at {shared[0][4:]} ({quantity[2]})"
    else:
        raise UsageError("the runs share neither a free-end history nor a check point: nothing to compare")
    rows = []
    for r in runs:
        s = r["summary"]
        h, h_ref = _history(r, basis), _history(ref, basis)
        rows.append({
            "run": str(r["dir"]), "label": r["label"], "model": s.get("model"), "run_status": s.get("run_status"),
            "steps": s.get("steps"), "wall_time_s": s.get("wall_time_s"),
            "u_mean": s.get("u_mean"), "f0": s.get("f0"),
            "rel_l2": 0.0 if r is ref else rel_l2(h[0], h[1], h_ref[0], h_ref[1]),
            "u_mean_diff_pct": _pct(s.get("u_mean"), ref["summary"].get("u_mean")),
            "f0_diff_pct": _pct(s.get("f0"), ref["summary"].get("f0")),
            "wall_time_ratio": (s["wall_time_s"] / ref["summary"]["wall_time_s"]
                                if s.get("wall_time_s") and ref["summary"].get("wall_time_s") else None),
            "checkpoint_rel_l2": {n: (0.0 if r is ref else rel_l2(*r["checkpoints"][n][1:3], *ref["checkpoints"][n][1:3]))
                                  for n in shared},
        })
    result = jsonable({"reference": str(ref["dir"]), "basis": basis_name, "shared_checkpoints": shared, "rows": rows,
                       "checkpoint_quantity": quantity[0], "checkpoint_unit": quantity[1]})
    result["_runs"] = runs  # for plot(); public() leaves it out
    return result


def _fmt(v: float | None, spec: str, unit: str = "") -> str:
    return "–" if v is None else f"{v:{spec}}{unit}"


def format_table(result: dict) -> str:
    """The comparison as a plain-text table (the first run is the reference)."""
    lines = [f"reference: {result['reference']}", f"history: {result['basis']}", ""]
    head = f"{'run':<38} {'model':<8} {'u_mean':>12} {'f0 (Hz)':>10} {'rel L2':>9} {'d u_mean':>9} {'d f0':>8} {'wall':>8}"
    lines += [head, "-" * len(head)]
    for row in result["rows"]:
        name = Path(row["run"]).name[:38]
        u = "–" if row["u_mean"] is None else engineering(row["u_mean"], "rad" if "rotation" in result["basis"] else "m")
        lines.append(f"{name:<38} {str(row['model'] or '–'):<8} {u:>12} "
                     f"{_fmt(row['f0'], '.2f'):>10} {_fmt(None if row['rel_l2'] is None else 100 * row['rel_l2'], '.3f', ' %'):>9} "
                     f"{_fmt(row['u_mean_diff_pct'], '+.3f', ' %'):>9} {_fmt(row['f0_diff_pct'], '+.3f', ' %'):>8} "
                     f"{_fmt(row['wall_time_s'], '.1f', ' s'):>8}")
    return "\n".join(lines) + "\n"


def plot(result: dict, path: Path) -> Path:
    """One PNG: the histories of every run overlaid (the basis first, then each shared check point)."""
    runs = result["_runs"]
    panels: list[tuple[str | None, str]] = []
    if runs[0]["free_end"] is not None and all(r["free_end"] is not None for r in runs):
        panels.append((None, f"free end, {runs[0]['response']} along the load"))
    for name in result["shared_checkpoints"]:  # one panel per place
        role = runs[0]["checkpoints"][name][3]
        panels.append((name, f"{name}, {result['checkpoint_quantity'].replace('_', ' ')} ({role} of the reference)"))
    t_max = max(float(np.max(_history(r, panels[0][0])[0])) for r in runs)
    tf, tunit = time_unit(t_max)
    fig = new_figure(9, 2.6 + 2.4 * len(panels))
    axes = fig.subplots(len(panels), 1, squeeze=False)[:, 0]
    for ax, (name, title) in zip(axes, panels):
        hs = [_history(r, name) for r in runs]
        rotation = name is None and runs[0]["response"] == "rotation"
        vf, vunit = scale([h[1] for h in hs], ("rad" if rotation else "m") if name is None
                          else result["checkpoint_unit"])
        for i, (r, h) in enumerate(zip(runs, hs)):
            lab = Path(r["dir"]).name + (" (reference)" if i == 0 else f", rel L2 {100 * rel_l2(*h, *hs[0]):.2f} %")
            ax.plot(h[0] / tf, h[1] / vf, lw=1.6 if i == 0 else 1.1, ls="-" if i == 0 else "--", label=lab)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(f"time ({tunit})")
        ax.set_ylabel(vunit)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.suptitle(f"compared with {Path(result['reference']).name}")
    save(fig, Path(path), [])
    return Path(path)


def public(result: dict) -> dict:
    """The result without its in-memory run data (what ``--json`` prints)."""
    return {k: v for k, v in result.items() if k != "_runs"}


def main(run_dirs: list[Path], out: Path | None, as_json: bool) -> str:
    """Compare, write the PNG (``out``, default compare.png in the first run's folder) and return the text."""
    result = compare(run_dirs)
    png = plot(result, out if out is not None else Path(run_dirs[0]) / "compare.png")
    if as_json:
        return json.dumps(public(result) | {"png": str(png)}, indent=2) + "\n"
    return format_table(result) + f"\nwrote {png}\n"
