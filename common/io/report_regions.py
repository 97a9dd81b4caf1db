"""The run's automatic DEM region (``regions.dem = "auto"``): its record, summary keys and ``regions.png``.

The resolver (``interface_server.auto_region``) writes the pre-run's record (JSON) and names it in
the scene's ``regions.auto_record``; ``bdcouple run`` copies it into the run folder as
:data:`RECORD_NAME` (:func:`store_record`), so the run keeps the criterion field (``nodes``: every
CNEM node's position and peak criterion ratio) and the choice (``layers_x``/``layers_peak``: the
profile along x, ``intervals`` over the threshold, ``regions`` widened, ``model``, ``dem_start``,
``notes``; ``section``: each layer's section-mean peak and first time at the strength).
:func:`region_metrics` gives the summary's ``auto_region_*`` keys, with the bonds the
run broke outside the regions when its DEM can break; :func:`plot_regions` draws the profile, the
threshold, the regions, the DEM's pure part and the broken bonds' x.
"""
from __future__ import annotations

import json
import logging
import math
import shutil
from pathlib import Path

import numpy as np

from common.numerics.weights import zones_of

log = logging.getLogger(__name__)

RECORD_NAME = "auto_region.json"


def store_record(run_dir, record: str) -> Path | None:
    """Copy the pre-run record ``record`` (a path) into ``run_dir``; None (logged) when it is not there."""
    src, dst = Path(record), Path(run_dir) / RECORD_NAME
    if not src.is_file():
        log.warning("regions.auto_record %s not found: the run folder goes without it", src)
        return None
    tmp = dst.with_suffix(".tmp")
    shutil.copyfile(src, tmp)
    tmp.replace(dst)
    return dst


def read_record(run_dir) -> dict | None:
    p = Path(run_dir) / RECORD_NAME
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except ValueError:
        log.warning("%s is not JSON: no auto-region metrics", p)
        return None


def _broken_x(run: dict | None) -> np.ndarray | None:
    """x (m) of the bonds the run's DEM broke, None without fracture data."""
    from common.io.report_data import role_data

    d = role_data(run, "dem") if run else None
    if d is None:
        return None
    mid, tf = d.get("fracture/bond_midpoint"), d.get("fracture/bond_t_fail")
    if mid is None or tf is None:
        return None
    last = np.asarray(tf)[-1] if np.ndim(tf) == 2 else np.asarray(tf)
    return np.asarray(mid)[np.isfinite(last), 0]


def _outside(x: np.ndarray, regions: list) -> int:
    inside = np.zeros(x.size, bool)
    for a, b in regions:
        inside |= (x >= a) & (x <= b)
    return int((~inside).sum())


def region_metrics(run_dir, run: dict | None = None) -> dict:
    """``auto_region_*`` summary keys (empty without a record): the model and ``dem_start`` it chose, the
    criterion's peak (fraction of the strength) and where, the threshold, the regions (m), and with a
    breaking DEM ``auto_region_broken_outside``, the broken bonds outside the regions."""
    rec = read_record(run_dir)
    if rec is None:
        return {}
    out = {"auto_region_model": rec.get("model"), "auto_region_dem_start": rec.get("dem_start"),
           "auto_region_dem_end": rec.get("dem_end"),
           "auto_region_peak": rec.get("peak"), "auto_region_peak_x": rec.get("peak_x"),
           "auto_region_threshold": rec.get("threshold"), "auto_regions": rec.get("regions"),
           "auto_region_margin": rec.get("margin"), "auto_region_notes": rec.get("notes")}
    bx = _broken_x(run)
    if bx is not None:
        out["auto_region_broken_outside"] = _outside(bx, rec.get("regions") or [])
    return out


def plot_regions(run_dir, out_dir, out: list, title: str = "", run: dict | None = None) -> None:
    """``regions.png``: the pre-run criterion's peak along x (largest node of each layer, and every node
    faint), the threshold, the intervals over it, the regions, the DEM's pure part and the broken bonds."""
    from common.io.figures import new_figure, save

    rec = read_record(run_dir)
    if rec is None:
        return
    fig = new_figure(9.0, 4.4)
    ax = fig.subplots()
    nodes = rec.get("nodes") or {}
    if nodes.get("x"):
        ax.scatter(np.asarray(nodes["x"])[:, 0] * 1e3, nodes["peak"], s=2, color="0.7", linewidths=0,
                   label="every node")
    ax.plot(np.asarray(rec["layers_x"]) * 1e3, rec["layers_peak"], color="C0", lw=1.4,
            label=f"peak of the criterion ({rec.get('kind')}) / strength, largest of each layer")
    ax.axhline(rec["threshold"], color="k", ls="--", lw=1, label=f"threshold {rec['threshold']:g}")
    for k, (a, b) in enumerate(rec.get("intervals") or []):
        ax.axvspan(a * 1e3, b * 1e3, color="C1", alpha=0.25, lw=0, label="over the threshold" if k == 0 else None)
    for k, (a, b) in enumerate(rec.get("regions") or []):
        ax.axvspan(a * 1e3, b * 1e3, ymax=0.06, color="C3", alpha=0.8, lw=0,
                   label="DEM regions (with the margin)" if k == 0 else None)
    if rec.get("dem_start") is not None:
        L_B, L = rec["L_B"], float(rec["layers_x"][-1]) if rec.get("layers_x") else math.inf
        regs = rec.get("dem_regions") or [[rec["dem_start"], L if rec.get("dem_end") is None else rec["dem_end"]]]
        zones = [z.extent for z in zones_of(regs, L_B, L)]
        for k, (b0, b1) in enumerate(zones):
            ax.axvspan(b0 * 1e3, b1 * 1e3, color="C2", alpha=0.3, lw=0, label="bridging zone" if k == 0 else None)
    bx = _broken_x(run)
    if bx is not None and bx.size:
        ax.plot(bx * 1e3, np.full(bx.size, rec["threshold"]), "|", color="C4", ms=8, alpha=0.5,
                label=f"{bx.size} broken bonds (x)")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("criterion / strength")
    ax.set_title(f"{title}\nregions.dem = auto: {rec.get('model')}"
                 + (f", dem_start = {rec['dem_start'] * 1e3:.4g} mm" if rec.get("dem_start") is not None else "")
                 + (f", dem_end = {rec['dem_end'] * 1e3:.4g} mm" if rec.get("dem_end") is not None else ""),
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=7, framealpha=0.9)
    save(fig, Path(out_dir) / "regions.png", out)
