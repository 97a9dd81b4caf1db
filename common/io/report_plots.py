"""The run report's figures (:func:`make_plots`): check points, energies, the constraint residual, the
free end against theory, the 1D space-time diagram, and the cracks and free face of a fracturing DEM."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from common.io.figures import new_figure as _new_figure
from common.io.figures import save as _save
from common.io.figures import time_unit as _time_unit
from common.io.report_beam import _beam_metrics
from common.io.report_coefficients import _bridge_centre, _checkpoint_names, _find_checkpoint
from common.io.report_data import SOLVER_ROLES
from common.io.report_data import array as _array
from common.io.report_data import finite_float as _finite_float
from common.io.report_data import jsonable as _jsonable
from common.io.report_data import role_data as _role_data
from common.io.report_data import run_label as _run_label
from common.io.report_data import run_scene
from common.io.report_energy import _energy
from common.io.results import read_run

log = logging.getLogger("common.io.report")

PLOTS_DIR_NAME = "report"

_MODEL_COLOURS = {"dem": "tab:blue", "cnem": "tab:orange", "interface": "tab:green"}


def _all_times(run: dict, roles) -> float:
    tm = 0.0
    for r in roles:
        t = _array(_role_data(run, r), "time")
        if t is not None and np.isfinite(t).any():
            tm = max(tm, float(np.nanmax(np.abs(t))))
    return tm


_ROLE_NAMES = {"dem": "DEM", "cnem": "CNEM"}


def _legend_outside(ax) -> None:
    """The legend beside the axes, off the data."""
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def scale(values: list[np.ndarray], unit: str) -> tuple[float, str]:
    """(factor, unit) with the SI prefix that reads best for the largest magnitude (m/s -> mm/s, m -> um)."""
    peak = max((float(np.nanmax(np.abs(v))) for v in values if v.size and np.isfinite(v).any()), default=0.0)
    for factor, prefix in ((1.0, ""), (1e-3, "m"), (1e-6, "µ"), (1e-9, "n")):
        if peak >= factor:
            return factor, prefix + unit
    return 1.0, unit


def checkpoint_panels(run: dict, roles: list[str], quantity: str) -> list[tuple[str, list]]:
    """The check points grouped by place: one panel per x (sorted), each model's slab there overlaid
    (two names of one model at one x, the overlap's pair in a full model, are one slab: kept once).
    Returns [(title, [checkpoint, ...])]; titles such as "x = 85 mm, DEM and CNEM"."""
    by_x: dict[object, list] = {}
    for r in roles:
        for nm in _checkpoint_names(_role_data(run, r)):
            cp = _find_checkpoint(run, nm, [r], quantity)
            if cp is None or not cp.time.size:
                continue
            key = round(cp.position, 9) if cp.position is not None else nm
            if any(c.role == r for c in by_x.get(key, [])):
                continue
            by_x.setdefault(key, []).append(cp)
    keys = sorted(by_x, key=lambda k: (isinstance(k, str), k if not isinstance(k, str) else 0.0, str(k)))
    panels = []
    for k in keys:
        cps = sorted(by_x[k], key=lambda c: roles.index(c.role))
        models = " and ".join(_ROLE_NAMES.get(c.role, c.role) for c in cps)
        where = f"x = {1e3 * k:.4g} mm" if not isinstance(k, str) else f"check point {k}"
        panels.append((f"{where}, {models}", cps))
    return panels


_LOAD_QUANTITIES = {  # the check points' record of what each load drives: (dataset, SI unit, axis label)
    "transverse": (("transverse_velocity", "m/s", "transverse velocity"),
                   ("transverse_displacement", "m", "transverse displacement")),
    "torque": (("rotation_rate", "rad/s", "rotation rate about x"), ("rotation", "rad", "rotation about x")),
}
AXIAL = (("velocity", "m/s", "axial velocity"), ("displacement", "m", "axial displacement"))


def checkpoint_quantities(run: dict, roles: list[str]):
    """The two check-point quantities to plot: along the load where the files hold them, else axial."""
    scene = run_scene(run)
    q = _LOAD_QUANTITIES.get(scene.load.kind) if scene is not None else None
    if q and all(f"checkpoints/{q[0][0]}" in (_role_data(run, r) or {}) for r in roles):
        return q
    return AXIAL


def _plot_checkpoints(run: dict, roles: list[str], quantity: str, unit: str, label: str,
                      title: str, tf: tuple[float, str], path: Path, out: list[Path], max_panels: int = 16) -> None:
    curves = checkpoint_panels(run, roles, quantity)
    if not curves:
        log.info("no checkpoint %s histories: %s skipped", quantity, path.name)
        return
    if len(curves) > max_panels:
        log.info("%d checkpoints: plotting the first %d", len(curves), max_panels)
        curves = curves[:max_panels]
    fig = _new_figure(9.5, 1.0 + 2.1 * len(curves))
    axes = fig.subplots(len(curves), 1, sharex=True, squeeze=False)[:, 0]
    factor, tunit = tf
    vf, vunit = scale([cp.values for _, cps in curves for cp in cps], unit)
    for ax, (panel, cps) in zip(axes, curves):
        for cp in cps:
            ax.plot(cp.time / factor, cp.values / vf, color=_MODEL_COLOURS.get(cp.role), lw=1.1,
                    label=_ROLE_NAMES.get(cp.role, cp.role), alpha=0.85 if len(cps) > 1 else 1.0)
        ax.set_title(panel, fontsize=10)
        ax.set_ylabel(f"{label} ({vunit})")
        ax.grid(alpha=0.3)
        _legend_outside(ax)
    axes[-1].set_xlabel(f"time ({tunit})")
    fig.suptitle(title)
    _save(fig, path, out)


def _model_curves(ax, t, en, parts) -> None:
    """Each model's energy parts (key, line style, label) in its colour."""
    for r, e in en.models.items():
        for key, ls, label in parts:
            if e[key] is not None:
                ax.plot(t, e[key], color=_MODEL_COLOURS.get(r), lw=1.2, ls=ls, label=f"{r} {label}")


def _energy_axes(ax, title: str) -> None:
    ax.set_ylabel("energy (J)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    _legend_outside(ax)


def _plot_energy(run: dict, roles: list[str], title: str, tf: tuple[float, str], path: Path, out: list[Path]) -> None:
    en = _energy(run, roles) if roles else None
    if en is None:
        log.info("no energy series: %s skipped", path.name)
        return
    factor, tunit = tf
    t = en.time / factor
    has_parts = any(e["pure"] is not None or e["overlap"] is not None for e in en.models.values())
    nrows = 3 if has_parts else 2
    fig = _new_figure(9, 2.6 * nrows + 0.8)
    axes = fig.subplots(nrows, 1, sharex=True, squeeze=False)[:, 0]
    ax = axes[0]
    _model_curves(ax, t, en, (("kinetic", "-", "kinetic"), ("internal", "--", "internal")))
    mech = en.total_mechanical()
    work = en.external_work()
    if mech is not None:
        ax.plot(t, mech, color="black", lw=1.6, label="total kinetic + internal")
    if np.any(work != 0):
        ax.plot(t, work, color="grey", lw=1.2, ls=":", label="external work")
    _energy_axes(ax, "energy budget (weighted model totals)")
    if has_parts:
        _model_curves(axes[1], t, en, (("pure", "-", "outside bridging zone"),
                                       ("overlap", "-.", "in bridging zone (weighted)")))
        _energy_axes(axes[1], "kinetic + internal energy by region")
    ax = axes[-1]
    if mech is not None:
        total = mech - work
        scale = max(abs(total[0]), float(np.max(mech)))
        if scale > 0:
            ax.plot(t, (total - total[0]) / scale, color="black", lw=1.2)
    ax.set_ylabel("(E(t) − E(0)) / E_scale")
    ax.set_title("drift: E = Σ (kinetic + internal − external work), E_scale = max(|E(0)|, max kinetic + internal)",
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.set_xlabel(f"time ({tunit})")
    fig.suptitle(title)
    _save(fig, path, out)


def _plot_residual(run: dict, title: str, tf: tuple[float, str], path: Path, out: list[Path]) -> None:
    itf = _role_data(run, "interface")
    t = _array(itf, "time")
    res = _array(itf, "residual")
    if t is None or res is None:
        log.info("no interface residual: %s skipped", path.name)
        return
    factor, tunit = tf
    fig = _new_figure(9, 4.2)
    ax = fig.subplots()
    plotted = False
    for name, style, lab in (("residual_before", ":", "before correction"), ("residual", "-", "after correction")):
        y = _array(itf, name)
        if y is None:
            continue
        n = min(len(t), len(y))
        y = np.where(y[:n] > 0, y[:n], np.nan)
        if np.isfinite(y).any():
            ax.plot(t[:n] / factor, y, ls=style, lw=1.2, label=lab)
            plotted = True
    if plotted:
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "residual identically zero", transform=ax.transAxes, ha="center")
    cond = _finite_float(itf["attrs"].get("cond_A"))
    ax.set_title("bridging constraint residual" + (f" (cond(A) = {cond:.3g})" if cond is not None else ""),
                 fontsize=10)
    ax.set_xlabel(f"time ({tunit})")
    ax.set_ylabel("max |constraint residual| (m/s)")
    ax.grid(alpha=0.3, which="both")
    if plotted:
        _legend_outside(ax)
    fig.suptitle(title)
    _save(fig, path, out)


def _plot_free_end(run: dict, roles: list[str], title: str, tf: tuple[float, str], path: Path,
                   out: list[Path]) -> None:
    """Free-end response along the load vs time (3D beams), its time mean, and the static theory value."""
    m = _beam_metrics(run, roles)
    if not m or (m.get("theory_u_mean") is None and m.get("estimate_u_mean") is None):
        log.info("not a 3D beam run: %s skipped", path.name)
        return
    from common.io.scene import loads_scene
    from common.numerics.beam_theory import response_along_load

    text = run.get("scene") or next((run[r]["attrs"].get("scene") for r in roles if run[r]["attrs"].get("scene")), "")
    kind = loads_scene(text).load.kind
    factor, tunit = tf
    curves = []
    for r in roles:
        d = _role_data(run, r)
        t = _array(d, "time")
        y = response_along_load(kind, _array(d, "free_end/displacement"), _array(d, "free_end/rotation"))
        if t is not None and y is not None:
            n = min(len(t), len(y))
            curves.append((r, t[:n], y[:n]))
    if not curves:
        log.info("no free-end history: %s skipped", path.name)
        return
    unit = "rad" if m.get("response") == "rotation" else "m"
    vf, vunit = scale([y for _, _, y in curves], unit)
    fig = _new_figure(9.5, 4.2)
    ax = fig.subplots()
    for r, t, y in curves:
        ax.plot(t / factor, y / vf, lw=1.2, color=_MODEL_COLOURS.get(r), label=f"{_ROLE_NAMES.get(r, r)} free end")
    refs = []
    if m.get("theory_u_mean_timoshenko") is not None:
        refs.append((m["theory_u_mean_timoshenko"], "Timoshenko, static", "k", "--"))
    if m.get("theory_u_mean") is not None:
        refs.append((m["theory_u_mean"], "Euler-Bernoulli, static" if refs else "theory, static", "0.45", "--"))
    elif m.get("estimate_u_mean") is not None:
        refs.append((m["estimate_u_mean"], "1D estimate", "k", "--"))
    if m.get("u_mean") is not None:
        refs.append((m["u_mean"], "time mean", "C3", ":"))
    for v, lab, colour, ls in refs:
        ax.axhline(v / vf, color=colour, ls=ls, lw=1.1, label=f"{lab} {v / vf:.4g} {vunit}")
    f0 = m.get("f0")
    th_f0 = m.get("theory_f0_timoshenko") or m.get("theory_f0")
    ax.set_title(f"free-end {m.get('response', 'response')} along the load" +
                 (f" (f0 = {f0:.5g} Hz" + (f", theory {th_f0:.5g} Hz)" if th_f0 else ")") if f0 else ""), fontsize=10)
    ax.set_xlabel(f"time ({tunit})")
    ax.set_ylabel(f"{m.get('response', 'response')} ({vunit})")
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    fig.suptitle(title)
    _save(fig, path, out)


def _plot_spacetime(run: dict, roles: list[str], title: str, path: Path, out: list[Path],
                    max_x: int = 1500, max_t: int = 1000) -> None:
    fields = []
    for r in roles:
        d = _role_data(run, r)
        dim = d["attrs"].get("dim") if d is not None else None
        x, tf_, v = _array(d, "fields/x"), _array(d, "fields/time"), _array(d, "fields/v")
        if x is None or tf_ is None or v is None or v.ndim != 2 or x.ndim != 1:
            continue
        if dim is not None and int(dim) != 1:
            continue
        n = min(len(tf_), v.shape[0])
        if n == 0 or v.shape[1] != x.size:
            continue
        order = np.argsort(x)
        fields.append((r, x[order], tf_[:n], v[:n][:, order]))
    if not fields:
        log.info("no 1D velocity fields: %s skipped", path.name)
        return
    vmax = max(float(np.nanmax(np.abs(v))) if np.isfinite(v).any() else 0.0 for _, _, _, v in fields) or 1.0
    factor, tunit = _time_unit(max(float(np.nanmax(np.abs(tt))) for _, _, tt, _ in fields))
    fig = _new_figure(9, 6)
    ax = fig.subplots()
    mesh = None
    for r, x, tt, v in fields:
        sx = max(1, x.size // max_x)
        st = max(1, tt.size // max_t)
        mesh = ax.pcolormesh(x[::sx], tt[::st] / factor, v[::st, ::sx], shading="nearest", cmap="RdBu_r",
                             vmin=-vmax, vmax=vmax, rasterized=True)
        ax.annotate(r, xy=(float(np.mean(x)), 0.98), xycoords=("data", "axes fraction"), ha="center",
                    va="top", fontsize=9, color=_MODEL_COLOURS.get(r),
                    bbox={"boxstyle": "round", "fc": "white", "ec": _MODEL_COLOURS.get(r, "black"), "alpha": 0.8})
    attrs = run.get("attrs", {})
    for key in ("bridge_x0", "bridge_x1"):
        xb = _finite_float(attrs.get(key))
        if xb is not None:
            ax.axvline(xb, color="black", ls="--", lw=1.0)
    fig.colorbar(mesh, ax=ax, label="velocity (m/s)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel(f"time ({tunit})")
    ax.set_title("space–time diagram of the velocity field" +
                 (" (dashed: bridging zone)" if _bridge_centre(run) is not None else ""), fontsize=10)
    fig.suptitle(title)
    _save(fig, path, out)


def make_plots(run_dir, out_dir=None) -> list[Path]:
    """Write the PNG plots of a run folder into ``out_dir`` (default ``run_dir/report``); return their paths.

    * ``checkpoint_velocity.png`` and ``checkpoint_displacement.png``: the check
      points' motion along the load vs time (axial; y for a transverse load, the rotation
      about x for a torque), one panel per place
      (sorted by x, named "x = 85 mm, DEM and CNEM"), every model's slab there
      overlaid, engineering units (:func:`checkpoint_panels`);
    * ``energy.png``: kinetic and internal energy per model, their total and
      the external work (J); energy outside/inside the bridging zone per
      model (J); total E = sum (kinetic + internal - external work) relative
      to its initial value, divided by the energy_drift scale (-);
    * ``constraint_residual.png``: interface residual before/after the
      correction (m/s, log scale) vs time;
    * ``free_end.png`` (3D beams): the free-end response along the load
      (m, or rad for torsion) vs time per model, with its time mean and the
      static theory value;
    * ``spacetime_velocity.png`` (1D runs with fields): velocity field with x
      (m) horizontal and t vertical, all models on one axis and one colour
      scale (a model drawn later covers the earlier one in the bridging zone),
      bridging zone dashed when run.h5 has ``bridge_x0``/``bridge_x1``;
    * ``crack.png`` (a DEM whose bonds can break): the broken bonds on two planes by time of
      failure; ``free_face.png`` (pulse loads): the free face's velocity (pull-back);
    * ``regions.png`` (``regions.dem = "auto"``): the pre-run criterion's peak along x, the threshold,
      the regions and the broken bonds (:mod:`common.io.report_regions`).

    Plots whose data are absent are skipped (logged).  Uses the Agg canvas
    directly, so the global pyplot backend is left alone.
    """
    run_dir = Path(run_dir)
    run = read_run(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / PLOTS_DIR_NAME
    out_dir.mkdir(parents=True, exist_ok=True)
    title = _run_label(run, run_dir)
    roles = [r for r in SOLVER_ROLES if _role_data(run, r) is not None]
    tf = _time_unit(_all_times(run, roles + ["interface"]))
    out: list[Path] = []
    # the check points' motion along the load: axial for an axial load, y for a transverse one, the rotation
    # about x for a torque (the axial record of those is the coupling's noise floor); older files: axial
    (rate, rate_unit, rate_label), (value, value_unit, value_label) = checkpoint_quantities(run, roles)
    _plot_checkpoints(run, roles, rate, rate_unit, rate_label, title, tf, out_dir / "checkpoint_velocity.png", out)
    _plot_checkpoints(run, roles, value, value_unit, value_label, title, tf,
                      out_dir / "checkpoint_displacement.png", out)
    _plot_energy(run, roles, title, tf, out_dir / "energy.png", out)
    _plot_residual(run, title, tf, out_dir / "constraint_residual.png", out)
    _plot_free_end(run, roles, title, tf, out_dir / "free_end.png", out)
    _plot_spacetime(run, roles, title, out_dir / "spacetime_velocity.png", out)
    _plot_fracture(run, run_dir, title, out_dir, out)
    from common.io.report_regions import plot_regions

    plot_regions(run_dir, out_dir, out, title, run)   # regions.dem = "auto": regions.png
    return out


def _plot_fracture(run: dict, run_dir: Path, title: str, out_dir: Path, out: list[Path]) -> None:
    """``crack.png`` and (pulse loads) ``free_face.png`` of a DEM whose bonds can break."""
    from common.io.fracture import plot_crack, plot_free_face

    d = _role_data(run, "dem")
    if d is None or _array(d, "fracture/bond_midpoint") is None:
        return
    s = _jsonable(_beam_metrics(run, [r for r in SOLVER_ROLES if _role_data(run, r) is not None]))
    peak, x_free, outward = None, 0.0, -1.0
    text = run.get("scene")
    if text:
        from common.io.scene import loads_scene
        from common.numerics.spall import free_face

        sc = loads_scene(text)
        if sc.load.kind == "pulse":
            peak = 2.0 * sc.load.magnitude / (sc.material.rho * sc.material.bar_speed)
            x_free, outward = free_face(sc.geometry.length, sc.load.face)  # the face not struck (load.face)
    plot_crack(_array(d, "fracture/bond_midpoint"), _array(d, "fracture/bond_t_fail"), title, out_dir / "crack.png",
               out, x_free=x_free, spall_distance=s.get("spall_distance"), theory_distance=s.get("theory_spall_distance"),
               inward=-outward)
    plot_free_face(_array(d, "time"), _array(d, "rear_face/velocity"), title, out_dir / "free_face.png", out,
                   peak=peak, spall_time=s.get("spall_time"), outward=outward)
