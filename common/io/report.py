"""Run report: turn a run folder into a JSON summary of metrics and PNG plots.

Input is a run folder as written by :mod:`common.io.results` (``run.h5`` +
one results file per process, read with :func:`common.io.results.read_run`);
this module never touches HDF5 itself.  Data layout relied upon (missing
optional pieces give ``None`` metrics or skipped plots, never an exception):

* solver files (role ``dem`` / ``cnem``): ``time`` (n,) s, ``step`` (n,),
  ``checkpoints/names`` (k,) str, ``checkpoints/position`` (k,) m,
  ``checkpoints/velocity`` (n, k) m/s, ``checkpoints/displacement`` (n, k) m,
  ``energy/kinetic``, ``energy/internal``, ``energy/external_work`` (n,) J
  (weighted model totals), ``energy/pure`` (n,) J (kinetic + internal outside
  the bridging zone), ``energy/overlap`` (n,) J (weighted, inside it),
  ``free_end/displacement`` (n,) m; 1D fields ``fields/x`` (N,) m,
  ``fields/time`` (nf,) s, ``fields/u`` (nf, N) m, ``fields/v`` (nf, N) m/s;
* interface file: ``time``, ``step``, ``residual`` (n,) m/s (max abs
  constraint residual after correction), ``residual_before`` (n,) m/s,
  ``lambda_norm`` (n,); root attributes ``cond_A``, ``n_mediator``, ...;
* run.h5 attributes: ``model``, ``source_side``, ``load_kind``,
  ``wall_time_s``, ``steps``, ``dt`` (the last three fall back to the
  process files' ``wall_time_s``, ``n_steps``, ``dt``) and optionally
  ``incident_checkpoint``, ``transmitted_checkpoint``, ``bridge_x0``,
  ``bridge_x1`` (m), ``scene_name``, ``status``, ``failed_role``.

Summary written by :func:`write_summary` to ``run_dir/summary.json``; plots
by :func:`make_plots` to ``run_dir/report/`` (the folder the CLI announces).

Entry points: :func:`summarize`, :func:`write_summary`, :func:`make_plots`,
:func:`make_report`. The parts: :mod:`.report_data` (reading the run's dict),
:mod:`.report_energy`, :mod:`.report_coefficients`, :mod:`.report_beam` (the metrics) and
:mod:`.report_plots` (the figures).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from common.io.report_beam import _beam_metrics
from common.io.report_coefficients import _coefficient_metrics
from common.io.report_data import SOLVER_ROLES
from common.io.report_data import array as _array
from common.io.report_data import finite_float as _finite_float
from common.io.report_data import jsonable as _jsonable
from common.io.report_data import role_data as _role_data
from common.io.report_data import run_attr as _run_attr
from common.io.report_data import scene_name as _scene_name
from common.io.report_energy import _energy_metrics
from common.io.report_plots import PLOTS_DIR_NAME, make_plots
from common.io.results import read_run, run_outcome
from common.io.fracture import crack_zone_metrics, fracture_metrics
from common.io.report_regions import region_metrics

log = logging.getLogger(__name__)

__all__ = ["summarize", "write_summary", "make_plots", "make_report", "SUMMARY_NAME", "PLOTS_DIR_NAME"]

SUMMARY_NAME = "summary.json"


# =========================================================================== summary


def summarize(run_dir) -> dict:
    """Metrics of a run folder, as a JSON-able dict.

    Keys (``None`` where a quantity cannot be defined from the data present):

    * ``model``, ``steps``, ``dt`` (s), ``wall_time_s`` (s), ``source_side``,
      ``load_kind``, ``scene``, ``roles``, ``missing_roles``, ``run_status``
      and ``failed_role`` (run.h5) and ``status`` (per role: the file's final
      ``status`` attribute, or "incomplete" for a file closed without one,
      e.g. after a kill); run.h5 attributes win, process-file attributes
      (``n_steps``, ``dt``, ``wall_time_s``) fill in;
    * ``energy_drift`` (-): with total(t) = sum over the models present of
      (kinetic + internal - external_work) -- i.e. the energy E0 at the first
      sample plus the external work done since -- it is
      ``max_t |total(t) - total(0)| / max(|total(0)|, max_t sum_models (kinetic + internal))``;
    * ``reflected_energy_fraction``, ``transmitted_energy_fraction``,
      ``trapped_energy_fraction`` (-), coupled runs only: with
      source_side = "dem", reflected = dem ``energy/pure`` at the last sample
      / E_ref, transmitted = cnem ``energy/pure`` last / E_ref, trapped =
      (dem + cnem ``energy/overlap``) last / E_ref (roles swapped for
      source_side = "cnem"), where E_ref (``energy_reference_J``) is the initial
      kinetic + internal energy (more than 1e-9 of the largest total: a packet);
    * ``final_energy_fractions`` ({dem, cnem, overlap}, -), coupled step loads
      instead (no initial energy): the same three quantities over E_ref = the
      total external work at the end. The load keeps working on its side, so
      they say where the energy sits at the end, not what was reflected (the
      plateaus' ``reflection_coefficient`` does);
    * ``transmission_coefficient`` t and ``reflection_coefficient`` r (-):
      signed amplitude ratios of the main pulse from the velocity histories
      at the incident checkpoint I (run.h5 attr ``incident_checkpoint``,
      default "DemCheckPoint"/"CnemCheckPoint" of the source model) and the
      transmitted checkpoint T (``transmitted_checkpoint``, default the other
      model's).  Packet loads: t = <v_T(t + tau), v_inc> / <v_inc, v_inc> at
      the lag where |xcorr| is largest (tau >= 0), r_v the same with the
      reflected part of v_I.  Windows: the incident pulse v_inc is v_I from
      the start of the record to the end of its first arrival -- where |v_I|,
      after the peak, has fallen below 5 % of the peak and stays there for
      one carrier period (3 x FWHM for a one-signed pulse); the transmitted
      pulse is T's first arrival cut the same way; the reflected part is
      the next arrival at I after v_inc, or, when checkpoint positions and
      ``bridge_x0``/``bridge_x1`` are known, what arrives at I when the
      geometry says the reflection should (details in
      :func:`.report_coefficients._coefficients_xcorr`).  Step loads
      (load_kind = "step"): plateau means (:func:`.report_coefficients._coefficients_plateau`),
      falling back to the cross-correlation of dv/dt.  Convention:
      ``reflection_coefficient = -r_v``, the ratio of reflected to incident
      *stress* (sigma = -Z v for a wave running towards +x, +Z v towards -x),
      while t is the velocity ratio; velocity continuity
      v_inc + v_ref = v_tr then gives t + r = 1 at a weight/impedance jump.
      ``coefficient_method``, the checkpoints used, the lags (s),
      ``coefficient_sum`` = t + r and ``energy_fraction_sum`` are reported
      too; all None for a 3D scene (a beam's or a bar's), where they mean nothing;
    * ``max_constraint_residual`` (m/s): max of the interface ``residual``;
      ``cond_A`` (-) from the interface attributes.

    Raises FileNotFoundError if the folder or its run.h5 does not exist.
    """
    run_dir = Path(run_dir)
    run = read_run(run_dir)
    attrs = run.get("attrs", {})
    solver_roles = [r for r in SOLVER_ROLES if _role_data(run, r) is not None]
    model = _run_attr(run, "model")
    source = attrs.get("source_side")
    load_kind = attrs.get("load_kind")
    steps = _run_attr(run, "steps", "n_steps")
    if steps is None:
        for r in solver_roles:
            st = _array(_role_data(run, r), "step")
            if st is not None:
                steps = int(np.nanmax(st))
                break
    wall = attrs.get("wall_time_s")
    if wall is None:
        walls = [_finite_float(run[r]["attrs"].get("wall_time_s")) for r in run.get("roles", [])]
        walls = [w for w in walls if w is not None]
        wall = max(walls) if walls else None
    summary: dict[str, Any] = {
        "run": run_dir.resolve().name,
        "scene": _scene_name(run, run_dir),
        "model": model,
        "source_side": source,
        "load_kind": load_kind,
        "steps": steps,
        "dt": _run_attr(run, "dt"),
        "wall_time_s": wall,
        "roles": list(run.get("roles", [])),
        "missing_roles": list(run.get("missing_roles", [])),
        **run_outcome(run),  # status, run_status (never ok for a failed run), failed_role, failure, where it stopped
    }
    summary.update(_energy_metrics(run, solver_roles, model, source))
    fr = [summary[k] for k in ("reflected_energy_fraction", "transmitted_energy_fraction", "trapped_energy_fraction")]
    summary["energy_fraction_sum"] = sum(fr) if all(v is not None for v in fr) else None
    beam = _beam_metrics(run, solver_roles)  # a 3D scene: a beam's free end, or a bar's spall
    coefficients = _coefficient_metrics(run, source, load_kind)
    if beam:  # the 1D wave's reflection and transmission at the zone mean nothing for a 3D body: undefined
        coefficients = {k: None for k in coefficients}
    summary.update(coefficients)
    t, r = summary["transmission_coefficient"], summary["reflection_coefficient"]
    summary["coefficient_sum"] = t + r if t is not None and r is not None else None
    itf = _role_data(run, "interface")
    res = _array(itf, "residual")
    summary["max_constraint_residual"] = (float(np.nanmax(res)) if res is not None and np.isfinite(res).any()
                                          else None)
    summary["cond_A"] = _finite_float(itf["attrs"].get("cond_A")) if itf is not None else None
    summary.update(beam)
    summary.update(crack_zone_metrics(run))  # coupled fracture: bonds broken in the bridging zone
    summary.update(fracture_metrics(run))     # a breaking DEM that is not a spall bar: broken bonds, first failure
    summary.update(region_metrics(run_dir, run))  # regions.dem = "auto": the pre-run's choice (report_regions)
    summary["time_split"] = _time_split(run)
    return _jsonable(summary)


def _time_split(run: dict) -> dict | None:
    """Where each process spent its step loop, per step (s), from the ``time_*_s`` attributes.

    Per role: ``step_s`` (loop wall time / steps) and each part's share of it
    (solvers: compute, overlap, exchange, output; interface: wait, solve,
    publish, output).  A solver's ``overlap`` is the compute it does after
    publishing its predicted velocities (the DEM's bonds away from the
    bridge), its ``exchange`` the time it then still waits for the
    correction: messaging, the interface solve and the other solver, less
    what the overlap hid; ``round_trip_s`` is the two together per step (the
    time from publishing to holding the correction).  The slower solver
    waits for no one, so for a coupled run ``coupling_overhead_fraction`` =
    min over the solvers of exchange / loop is the share of the coupled step
    still spent waiting for the interface and the messages (the project's 15 %
    budget; the round trip itself is longer where an overlap hides it), and
    ``interface_solve_fraction`` the interface's solve time over its loop; ``signing_share`` per role:
    the time spent signing and checking messages with the run key (within the parts) over the loop.
    None when no process file carries the attributes (older runs).
    """
    out: dict[str, Any] = {}
    for role in run.get("roles", []):
        a = run[role]["attrs"]
        loop, steps = _finite_float(a.get("time_loop_s")), a.get("time_steps")
        if loop is None or not steps:
            continue
        parts = {k[len("time_"):-len("_s")]: float(v) for k, v in a.items()
                 if k.startswith("time_") and k.endswith("_s") and k != "time_loop_s"}
        out[role] = {"step_s": loop / int(steps), "loop_s": loop,
                     **{f"{k}_fraction": v / loop for k, v in parts.items() if loop > 0}}
        if "exchange" in parts:  # publish -> correction in hand, hidden (overlap) or not
            out[role]["round_trip_s"] = (parts["exchange"] + parts.get("overlap", 0.0)) / int(steps)
        signing = _finite_float(a.get("signing_s"))  # inside the parts above: a share, not a part
        if signing is not None and loop > 0:
            out[role]["signing_share"] = signing / loop
    if not out:
        return None
    solvers = [r for r in SOLVER_ROLES if r in out and "exchange_fraction" in out[r]]
    if len(solvers) == 2:
        out["coupling_overhead_fraction"] = min(out[r]["exchange_fraction"] for r in solvers)
        out["slowest_solver"] = min(solvers, key=lambda r: out[r]["exchange_fraction"])
    if "interface" in out and "solve_fraction" in out["interface"]:
        out["interface_solve_fraction"] = out["interface"]["solve_fraction"]
    return out


def write_summary(run_dir, path=None) -> Path:
    """Write :func:`summarize` as JSON to ``path`` (default ``run_dir/summary.json``); return the path."""
    run_dir = Path(run_dir)
    summary = summarize(run_dir)
    path = Path(path) if path is not None else run_dir / SUMMARY_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    log.info("wrote %s", path)
    return path


def make_report(run_dir, out_dir=None) -> dict[str, Any]:
    """Summary JSON (in ``out_dir`` or the run folder) and plots; returns ``{"summary": Path, "plots": [Path]}``."""
    run_dir = Path(run_dir)
    summary_path = write_summary(run_dir, (Path(out_dir) / SUMMARY_NAME) if out_dir is not None else None)
    return {"summary": summary_path, "plots": make_plots(run_dir, out_dir)}
