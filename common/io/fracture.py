"""What a fracturing run's results say: broken bonds, the first failure, the spall plane.

Reads the arrays a breakable DEM writes (docs/results-format.md): ``fracture/bond_midpoint``
(m, 3) m, the bonds' reference midpoints; ``fracture/bond_t_fail`` (nf, m) s, each bond's time
of failure at every field snapshot (nan while bonded; the last row is the run's end).

The spall plane is the first cross-section that opens: the bonds binned by their distance from
the free end x = x_free in slabs of ``bin_width`` (one mean particle diameter), the plane is the
slab in which a fraction ``SPALL_FRACTION`` of the bonds has broken first (a macroscopic crack,
not the scattered single failures that precede it). ``spall_distance`` is the mean distance of
its bonds broken by then, ``spall_time`` the onset, when ``ONSET_FRACTION`` of them had broken
(robust to one early bond, unlike the first failure in the slab).
"""
from __future__ import annotations

import numpy as np

SPALL_FRACTION = 0.2    # of a slab's bonds broken: the slab has opened
ONSET_FRACTION = 0.02   # of a slab's bonds broken: its failure has begun


def broken_bonds(t_fail: np.ndarray | None) -> np.ndarray:
    """Boolean mask (m,) of the bonds broken by the end of the run (last snapshot row)."""
    if t_fail is None or np.size(t_fail) == 0:
        return np.zeros(0, bool)
    last = np.asarray(t_fail)[-1] if np.ndim(t_fail) == 2 else np.asarray(t_fail)
    return np.isfinite(last)


def spall_plane(midpoints: np.ndarray, t_fail: np.ndarray, *, x_free: float, bin_width: float,
                fraction: float = SPALL_FRACTION, onset: float = ONSET_FRACTION) -> dict:
    """``broken_bonds``, ``first_failure_time`` (s), ``spall_distance`` (m from x_free), ``spall_time`` (s),
    ``spall_plane_bonds`` (the plane's broken bonds at the end); None where no bond broke or no slab
    reached ``fraction`` (module doc).

    midpoints (m, 3) m of every bond, t_fail (nf, m) or (m,) s (nan: bonded)."""
    last = np.asarray(t_fail)[-1] if np.ndim(t_fail) == 2 else np.asarray(t_fail)
    broken = np.isfinite(last)
    out = {"broken_bonds": int(broken.sum()), "first_failure_time": None, "spall_distance": None,
           "spall_time": None, "spall_plane_bonds": 0}
    if not broken.any():
        return out
    out["first_failure_time"] = float(last[broken].min())
    d = np.abs(np.asarray(midpoints)[:, 0] - x_free)
    k = np.floor(d / bin_width).astype(np.int64)
    total = np.bincount(k)
    best, t_best = None, np.inf
    for b in np.flatnonzero(total):
        t = np.sort(last[(k == b) & broken])
        need = max(1, int(np.ceil(fraction * total[b])))
        if t.size >= need and t[need - 1] < t_best:
            best, t_best = int(b), float(t[need - 1])
    if best is None:
        return out
    sel = (k == best) & broken
    t = np.sort(last[sel])
    first = sel & (last <= t_best)
    out.update(spall_distance=float(d[first].mean()), spall_time=float(t[max(1, int(np.ceil(onset * total[best]))) - 1]),
               spall_plane_bonds=int(sel.sum()))
    return out


def crack_in_zone(midpoints: np.ndarray | None, t_fail: np.ndarray | None, zone) -> dict:
    """``crack_in_zone_time`` (s), ``crack_in_zone_x`` (m) and ``crack_in_zone_bonds``: the first failure among
    the bonds whose midpoint lies in the bridging zone ``zone`` = (b0, b1) m (DEM weight < 1; or in any of
    several, a list of (b0, b1)), the largest midpoint x of those broken then, and how many broke by the
    end; None / 0 when none did (or nothing was recorded)."""
    out = {"crack_in_zone_time": None, "crack_in_zone_x": None, "crack_in_zone_bonds": 0}
    if midpoints is None or t_fail is None or np.size(t_fail) == 0:
        return out
    last = np.asarray(t_fail)[-1] if np.ndim(t_fail) == 2 else np.asarray(t_fail)
    x = np.asarray(midpoints)[:, 0]
    zones = [zone] if np.ndim(zone) == 1 else list(zone)
    hit = np.isfinite(last) & np.any([(x >= z[0]) & (x <= z[1]) for z in zones], axis=0)
    if not hit.any():
        return out
    t0 = float(last[hit].min())
    out.update(crack_in_zone_time=t0, crack_in_zone_x=float(x[hit & (last <= t0)].max()),
               crack_in_zone_bonds=int(hit.sum()))
    return out


def fracture_metrics(run: dict) -> dict:
    """The summary's ``broken_bonds``, ``first_failure_time`` (s) and ``first_failure_x`` (m, the first broken
    bond's midpoint) and ``broken_x_range`` ([min, max] of the broken bonds' midpoints along x, m) of a 3D
    scene whose DEM can break and that is not a spall bar (whose own metrics give these); a full CNEM of
    such a scene gets ``fracture_note`` saying it cannot fracture. {} for other runs."""
    from common.io.scene import loads_scene

    d = run.get("dem") if isinstance(run.get("dem"), dict) else None
    text = run.get("scene") or next((run[r]["attrs"].get("scene") for r in ("dem", "cnem")
                                     if isinstance(run.get(r), dict) and run[r].get("attrs", {}).get("scene")), None)
    if not text:
        return {}
    try:
        scene = loads_scene(text)
    except Exception:  # a scene this build cannot read
        return {}
    if scene.dim != 3 or scene.load.kind == "pulse" or scene.dem.failure == "none":
        return {}
    out = {"broken_bonds": None, "first_failure_time": None, "first_failure_x": None, "broken_x_range": None,
           "fracture_note": None}
    if d is None:
        out["fracture_note"] = "a linear-elastic continuum cannot fracture: no crack is computed"
        return out
    mid, tf = d.get("fracture/bond_midpoint"), d.get("fracture/bond_t_fail")
    if mid is None or tf is None or np.size(tf) == 0:
        return out
    last = np.asarray(tf)[-1] if np.ndim(tf) == 2 else np.asarray(tf)
    broken = np.isfinite(last)
    out["broken_bonds"] = int(broken.sum())
    if broken.any():
        x = np.asarray(mid)[:, 0]
        k = int(np.flatnonzero(broken)[np.argmin(last[broken])])
        out.update(first_failure_time=float(last[k]), first_failure_x=float(x[k]),
                   broken_x_range=[float(x[broken].min()), float(x[broken].max())])
    return out


def crack_zone_metrics(run: dict) -> dict:
    """The summary's ``crack_in_zone_*`` keys (:func:`crack_in_zone`) of a coupled run whose DEM can break, read
    from a run dict (:func:`common.io.results.read_run`), with ``crack_in_zone_note`` saying what a crack there
    means; {} for other runs."""
    from common.io.scene import loads_scene

    d = run.get("dem") if isinstance(run.get("dem"), dict) else None
    text = run.get("scene") or (d or {}).get("attrs", {}).get("scene")
    if d is None or not text:
        return {}
    try:
        scene = loads_scene(text)
    except Exception:  # a scene this build cannot read
        return {}
    if scene.model != "coupled" or scene.dem.failure == "none":
        return {}
    out = crack_in_zone(d.get("fracture/bond_midpoint"), d.get("fracture/bond_t_fail"),
                        [z.extent for z in scene.zones])
    out["crack_in_zone_note"] = None if out["crack_in_zone_time"] is None else (
        f"bonds broke in the bridging zone (coupling.on_crack_in_zone = {scene.coupling.on_crack_in_zone}): the "
        "continuum holds the particles there, the fracture in the zone is not the DEM's")
    return out


def plot_crack(midpoints: np.ndarray | None, t_fail: np.ndarray | None, title: str, path, out: list,
               x_free: float | None = None, spall_distance: float | None = None,
               theory_distance: float | None = None, inward: float = 1.0) -> None:
    """``crack.png``: the broken bonds' midpoints projected on the x-y and x-z planes (mm), coloured by
    time of failure (us), with the measured and predicted spall planes where given (at x_free + inward d:
    ``inward`` -1 for a free face at x = L)."""
    from common.io.figures import new_figure, save

    if midpoints is None or t_fail is None:
        return
    last = np.asarray(t_fail)[-1] if np.ndim(t_fail) == 2 else np.asarray(t_fail)
    broken = np.isfinite(last)
    if not broken.any():
        return
    p = np.asarray(midpoints)[broken] * 1e3
    t = last[broken] * 1e6
    order = np.argsort(-t)                   # the first failures drawn last, on top
    fig = new_figure(9.0, 5.2)
    axes = fig.subplots(2, 1, sharex=True)
    for ax, k, name in zip(axes, (1, 2), ("y", "z")):
        sc = ax.scatter(p[order, 0], p[order, k], c=t[order], s=6, cmap="viridis", linewidths=0)
        ax.set_ylabel(f"{name} (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        for d, style, label in ((spall_distance, "-", "measured spall plane"),
                                (theory_distance, "--", "1D theory")):
            if d is not None and x_free is not None:
                ax.axvline(1e3 * (x_free + inward * d), color="tab:red", ls=style, lw=1.0, label=label)
    axes[0].set_title(f"{title}\n{int(broken.sum())} broken bonds, by time of failure")
    axes[1].set_xlabel("x (mm)")
    if spall_distance is not None or theory_distance is not None:
        axes[0].legend(loc="upper right", fontsize=8, framealpha=0.9)
    fig.colorbar(sc, ax=axes, label="time of failure (µs)")
    save(fig, path, out)


def plot_free_face(time: np.ndarray | None, velocity: np.ndarray | None, title: str, path, out: list,
                   peak: float | None = None, spall_time: float | None = None, outward: float = -1.0) -> None:
    """``free_face.png``: the free face's mean velocity out of the bar (m/s; ``velocity`` the axial one times
    ``outward``, the face's normal: -1 at x = 0, +1 at x = L) against time (us), the pull-back signal an
    interferometer records, with the 1D peak 2 sigma0 / (rho c) and the spall time where given."""
    from common.io.figures import new_figure, save

    if time is None or velocity is None:
        return
    fig = new_figure(8.0, 4.0)
    ax = fig.subplots()
    ax.plot(np.asarray(time) * 1e6, outward * np.asarray(velocity), color="tab:blue", lw=1.3, label="DEM, free face")
    if peak is not None:
        ax.axhline(peak, color="0.4", ls="--", lw=1.0, label="1D peak 2 σ0 / (ρ c)")
    if spall_time is not None:
        ax.axvline(spall_time * 1e6, color="tab:red", lw=1.0, label="first spall plane opens")
    ax.set_xlabel("time (µs)")
    ax.set_ylabel("free-face velocity, out of the bar (m/s)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    save(fig, path, out)


def plot_cracks_side_by_side(runs: list[tuple[str, np.ndarray, np.ndarray]], path, out: list,
                             zones: list | None = None, x_range: tuple[float, float] | None = None) -> None:
    """Two or more runs' crack patterns side by side: for each (label, midpoints (m, 3) m, t_fail (nf, m) or (m,)
    s) its broken bonds on the x-z plane (mm), coloured by time of failure on one shared scale, the bridging
    ``zones`` [(b0, b1), ...] m shaded; ``x_range`` (m) the window shown."""
    from common.io.figures import new_figure, save

    sets = []
    for label, mid, tf in runs:
        last = np.asarray(tf)[-1] if np.ndim(tf) == 2 else np.asarray(tf)
        b = np.isfinite(last)
        sets.append((label, np.asarray(mid)[b] * 1e3, last[b] * 1e6))
    times = np.concatenate([s[2] for s in sets]) if sets else np.zeros(0)
    if not times.size:
        return
    fig = new_figure(4.6 * len(sets), 4.4)
    axes = np.atleast_1d(fig.subplots(1, len(sets), sharey=True))
    sc = None
    for ax, (label, p, t) in zip(axes, sets):
        for k, (b0, b1) in enumerate(zones or []):
            ax.axvspan(b0 * 1e3, b1 * 1e3, color="C2", alpha=0.15, lw=0, label="bridging zone" if k == 0 else None)
        order = np.argsort(-t)
        sc = ax.scatter(p[order, 0], p[order, 2], c=t[order], s=9, cmap="viridis", linewidths=0,
                        vmin=float(times.min()), vmax=float(times.max()))
        ax.set_title(f"{label}: {t.size} broken bonds\nfirst at {t.min():.4g} µs" if t.size else f"{label}: none",
                     fontsize=9)
        ax.set_xlabel("x (mm)")
        if x_range is not None:
            ax.set_xlim(x_range[0] * 1e3, x_range[1] * 1e3)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("z (mm)")
    if zones:
        axes[0].legend(loc="lower left", fontsize=8, framealpha=0.9)
    fig.colorbar(sc, ax=list(axes), label="time of failure (µs)")
    save(fig, path, out)
