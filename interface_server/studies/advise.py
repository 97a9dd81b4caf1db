"""``bdcouple advise SCENE``: the coupling parameters of paper section 4.3, chosen and explained.

The rules (:mod:`common.numerics.coupling_rules`) fix l = h_B, cubic weights, eps = 0.05, the
narrowest L_B holding enough CNEM nodes and particles, and a mediator spacing h_D <= h_B <= h_C.
It also recommends ``regions.dem_lead`` = 3 mean radii (the DEM packed from before the zone).
The advisor resolves the scene (``"auto"`` values by those rules), builds both engines and the
coupler exactly as a run does, and prints each value with its reason and the real counts: CNEM
nodes, particles and mediator nodes in the zone, the part of the zone the particle hull leaves
uncovered, Cond(A) at the chosen l and the l_opt minimising it.

``--check`` then does the paper's last step, which it leaves to trial and error: a short coupled
run (one fundamental period of the beam, so the wave crosses the interface on its way in and
back) against a reference run of the same scene (full CNEM by default: cheap and free of the
DEM's packing noise; ``--reference dem`` for the own full DEM). Its deviation sign is read from
the free-end response's swing about the reference's mean: a coupled swing smaller than the
reference's by more than ``tol`` is the paper's *inward* deviation (particles over-constrained:
h_B must grow), larger is *outward* (under-constrained: h_B must shrink). h_B is moved once by a
geometric half step towards h_C (inward) or h_D (outward), within L_B / 2, and the coupled run is
repeated; the advisor recommends whichever h_B left the smaller relative L2 deviation from the
reference, as a ``--set`` line.

Before the coupling parameters, the advisor says where the DEM must be (:func:`advise_regions`):
for a scene with ``material.tensile_strength`` the full-CNEM pre-run of ``regions.dem = "auto"``
(:mod:`interface_server.auto_region`) gives the regions, the particles they need and the cost of the
coupled run against the full DEM and the full CNEM (:func:`common.numerics.cost.estimate`); when
nothing reaches the threshold, or nothing in the scene can break (no strength, ``dem.failure =
none``), it says the continuum alone answers the scene and how many times cheaper ``--set
model=cnem`` is.

The command line is :mod:`interface_server.studies.advise_command`.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from common.errors import BdcoupleError, SceneError
from common.io.scene import Scene, load_scene
from common.numerics.beam_theory import response_along_load, scene_theory
from common.numerics.coupling_rules import (DEM_LEAD_RADII, RECOMMENDED_EPS, RECOMMENDED_WEIGHT,
                                             bridging_width, mediator_spacing)

log = logging.getLogger(__name__)

MIN_PARTICLES_PER_MEDIATOR_NODE = 1.0   # fewer bridge particles than mediator nodes: c_D has a null space
MAX_UNCOVERED = 0.3                     # zone volume the particle hull may leave uncovered
CHECK_TOL = 0.005                       # swing ratio within 1 +- tol: no deviation


@dataclass
class Advice:
    """What ``advise`` found (SI); ``lines`` is the printed explanation."""

    scene: Scene
    values: dict                       # h_B, L_B, l, weight, eps
    counts: dict = field(default_factory=dict)
    cond_A: float | None = None
    l_opt: float | None = None
    warnings: list = field(default_factory=list)
    check: dict | None = None
    lines: list = field(default_factory=list)
    regions: dict | None = None        # advise_regions's findings

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def _coupled_scene(name: str, overrides: list[str]) -> Scene:
    scene = load_scene(name, ["model=coupled"] + list(overrides))
    if scene.model != "coupled":
        raise SceneError("model", scene.model, "coupled (the advisor chooses coupling parameters)")
    if scene.dim != 3:
        raise SceneError("dim", scene.dim, "3 (the advisor works on the 3D beams)")
    return scene


def _mm(v: float) -> str:
    return f"{v * 1e3:.4g} mm"


def _wall(scene: Scene, overrides: list[str]) -> tuple[float, object]:
    from common.numerics.cost import estimate

    est = estimate(_reload(scene, overrides))
    return est.wall_s, est


def _times(other: float, this: float) -> str:
    """"N times cheaper than" (other / this >= 1) or "N times dearer than"."""
    return f"{other / this:.3g} times cheaper than" if other >= this else f"{this / other:.3g} times dearer than"


def advise_regions(scene: Scene) -> dict:
    """Where the DEM must be (module doc): ``lines`` to print and what they say (``model``: what the scene
    needs, ``cnem``, ``coupled`` or ``dem``; the estimates' wall times, s; the choice when a pre-run ran)."""
    from common.numerics.cost import format_duration as fd

    out: dict = {"lines": []}
    L = out["lines"]
    w_dem, e_dem = _wall(scene, ["model=dem"])
    w_cnem, e_cnem = _wall(scene, ["model=cnem"])
    w_given, e_given = _wall(scene, [])
    out.update(wall_dem=w_dem, wall_cnem=w_cnem, wall_given=w_given, particles_dem=e_dem.particles)
    costs = (f"full DEM ~{fd(w_dem)} ({e_dem.particles:,} particles), full CNEM ~{fd(w_cnem)} "
             f"({e_cnem.cnem_nodes:,} nodes), this coupled scene (DEM from {_mm(scene.regions.dem_start)}) "
             f"~{fd(w_given)} ({e_given.particles:,} particles)")
    cheaper = (f"run `--set model=cnem`, {_times(w_dem, w_cnem)} the full DEM "
               f"({_times(w_given, w_cnem)} this coupled scene; the cost model's estimates)")
    if scene.material.tensile_strength is None:
        if scene.dem.failure == "none":
            out["model"] = "cnem"
            L.append("regions: nothing in this scene can break (dem.failure = none, no material.tensile_strength): "
                     f"no DEM is needed, the continuum alone answers it; {cheaper}")
        else:
            out["model"] = None
            L.append("regions: no material.tensile_strength, so no automatic region (its threshold is a fraction of "
                     "it); give it to have one")
        L.append(f"  estimates: {costs}")
        return out
    from interface_server.auto_region import choose

    ch, path = choose(scene)
    out.update(model=ch.model, choice=ch, record=str(path) if path else None)
    pct = f"{100 * ch.peak:.3g} %"
    L.append(f"regions (full-CNEM pre-run, {ch.prerun['nodes']:,} nodes, {ch.prerun['steps']:,} steps, "
             f"{ch.prerun['wall_s']:.1f} s): the criterion ({ch.kind}) peaks at {pct} of the strength "
             f"{scene.material.tensile_strength / 1e6:.4g} MPa at x = {_mm(ch.peak_x)}; threshold "
             f"{100 * ch.threshold:.3g} %")
    if ch.model == "cnem":
        L.append(f"  the criterion peaks at {pct} of the strength: the continuum alone answers this scene; {cheaper}")
        L.append(f"  estimates: {costs}")
        return out
    iv = ", ".join(f"[{_mm(a)}, {_mm(b)}]" for a, b in ch.intervals)
    rg = ", ".join(f"[{_mm(a)}, {_mm(b)}]" for a, b in ch.regions)
    L.append(f"  over the threshold on {iv}; with the margin {_mm(ch.margin)} ({ch.margin_reason}): DEM regions {rg}")
    gaps = zone_clearances(scene.zones, ch.intervals)
    out["zone_clearance"] = [[z.b0, z.b1, g] for z, g in zip(scene.zones, gaps)]
    if gaps:
        L.append("  the scene's zones from the expected cracks (need >= the margin " + _mm(ch.margin) + "): " + ", ".join(
            f"[{_mm(z.b0)}, {_mm(z.b1)}] " + ("inside them" if g <= 0 else _mm(g) + (" ok" if g >= ch.margin else
                                                                                     " too near"))
            for z, g in zip(scene.zones, gaps)))
    for note in ch.notes:
        L.append(f"  {note}")
    if ch.model == "dem":
        L.append(f"  the answer is the full DEM (`--set model=dem`, ~{fd(w_dem)}, {e_dem.particles:,} particles)"
                 + ("" if not _holds(scene, ch.regions) else
                    f"; the coupled scene as given (DEM from {_mm(scene.regions.dem_start)}) holds the regions too, "
                    f"at ~{fd(w_given)}"))
        if not _holds(scene, ch.regions):
            L.append(f"  the coupled scene as given (zone {_zones_text(scene)}) leaves part "
                     f"of the regions to the zone or the continuum")
        out["wall_auto"] = w_dem
        L.append(f"  estimates: {costs}")
        return out
    from interface_server.auto_region import placement_overrides

    at = placement_overrides(ch.dem_start, ch.dem_end, ch.dem_regions)
    w_auto, e_auto = _wall(scene, at)
    out.update(wall_auto=w_auto, particles_auto=e_auto.particles, dem_start=ch.dem_start, dem_end=ch.dem_end,
               dem_regions=ch.dem_regions)
    L.append(f"  {ch.placement()}: "
             f"{e_auto.particles:,} particles, ~{fd(w_auto)}: {_times(w_dem, w_auto)} the full DEM, "
             f"{w_auto / w_cnem:.3g} times the full CNEM (which cannot break)")
    L.append(f"  estimates: {costs}")
    pins = " ".join(f"--set '{o}'" for o in at)
    L.append(f"  scene lines: --set regions.dem=auto (or {pins})")
    return out


def explain_rules(scene: Scene) -> tuple[dict, list[str], list[str]]:
    """The chosen values with the reason for each (no engines built): values, lines, warnings."""
    cp, h_C, h_D = scene.coupling, scene.cnem.h, scene.dem.mean_radius
    lines, warns = [], []
    lb_rule = bridging_width(h_C, h_D, None if "h_B" in cp.auto else cp.h_B)
    hb_rule = mediator_spacing(h_C, h_D, cp.L_B)
    if "L_B" in cp.auto:
        lines.append(f"L_B = {_mm(cp.L_B)}: {lb_rule.reason}")
    else:
        lines.append(f"L_B = {_mm(cp.L_B)}: given (the rule would choose {_mm(lb_rule.value)})")
        if cp.L_B < lb_rule.value - h_D * (1 - 1e-9):        # the rule rounds up to whole radii
            warns.append(f"L_B = {_mm(cp.L_B)} is narrower than the rule's {_mm(lb_rule.value)} ({lb_rule.reason})")
    if "h_B" in cp.auto:
        lines.append(f"h_B = {_mm(cp.h_B)}: {hb_rule.reason}")
    else:
        lines.append(f"h_B = {_mm(cp.h_B)}: given (the rule would choose {_mm(hb_rule.value)})")
    if not (h_D * (1 - 1e-9) <= cp.h_B <= h_C * (1 + 1e-9)):
        warns.append(f"h_B = {_mm(cp.h_B)} lies outside h_D = {_mm(h_D)} .. h_C = {_mm(h_C)} (paper 4.3)")
    l = cp.junction_length
    lines.append(f"l = {_mm(l)} = {l / cp.h_B:.3g} h_B: " + ("l = h_B (paper 4.2.1, Table 5)" if cp.l is None
                                                             else "given"))
    lines.append(f"weight = {cp.weight}, eps = {cp.eps:g}: paper 4.2.2 recommends C1 (cubic) weights, eps = 0.05")
    if cp.weight != RECOMMENDED_WEIGHT:
        warns.append(f"weight = {cp.weight}: constant weights reflect the high frequencies, linear ones less "
                     f"smoothly than cubic (paper 4.2.2)")
    if cp.eps < RECOMMENDED_EPS:
        warns.append(f"eps = {cp.eps:g} < 0.05 raises Cond(A) without changing the response (paper Table 6)")
    lead, lead_rule = scene.regions.dem_lead, DEM_LEAD_RADII * h_D
    lines.append(f"regions.dem_lead = {_mm(lead)}: " + (
        "given" if lead > 0 else f"none; {DEM_LEAD_RADII:g} mean radii ({_mm(lead_rule)}) recommended: the particles "
                                 f"at the zone face are then interior ones, not the packing's end layer"))
    if lead < 0.5 * lead_rule:
        warns.append(f"regions.dem_lead = {_mm(lead)}: the DEM's end layer lies in the zone; set it to {_mm(lead_rule)}")
    values = {"h_B": cp.h_B, "L_B": cp.L_B, "l": l, "weight": cp.weight, "eps": cp.eps,
              "dem_lead": lead if lead > 0 else lead_rule}
    return values, lines, warns


def zone_clearances(zones, intervals) -> list[float]:
    """Each zone's distance (m) from the nearest interval where the criterion exceeds the threshold (the
    expected cracks); 0 when it overlaps one, inf without intervals."""
    out = []
    for z in zones:
        d = [max(a - z.b1, z.b0 - b, 0.0) for a, b in intervals]
        out.append(min(d) if d else float("inf"))
    return out


def _zones_text(scene: Scene) -> str:
    return ", ".join(f"[{_mm(z.b0)}, {_mm(z.b1)}]" for z in scene.zones)


def _holds(scene: Scene, regions) -> bool:
    """Whether the scene's pure DEM part (between its zones) holds every region (a, b) m."""
    lo = max([z.b1 for z in scene.zones if z.dem_side > 0], default=0.0)
    hi = min([z.b0 for z in scene.zones if z.dem_side < 0], default=scene.geometry.length)
    return all(lo < a and b <= hi for a, b in regions)


def inspect(scene: Scene) -> tuple[dict, object]:
    """Build both engines and the coupler as a run does; counts (and the coupler)."""
    from common.numerics.timestep import choose_dt
    from interface_server.coupling import SideData
    from interface_server.local import build_engines
    from interface_server.server import build_coupler

    engines = build_engines(scene)
    d, c = engines["dem"], engines["cnem"]
    sides = {r: SideData.from_message(r, e.bridge_description()) for r, e in engines.items()}
    dt = choose_dt(scene, min(e.critical_dt() for e in engines.values()))
    coupler = build_coupler(scene, sides["cnem"], sides["dem"], dt)
    detached = detached_particles(d)
    counts = {"detached": detached, "detached_x": [float(d.x0[i, 0]) for i in detached], "cnem_in_zone": int(np.sum(c.in_zone)), "cnem_bridge": int(c.bridge.size),
              "particles_in_zone": int(np.sum(d.in_zone)), "particles_bridge": int(d.bridge.size),
              "mediator": int(coupler.n_mediator), "uncovered": float(coupler.volume_lost),
              "dt": float(dt), "particles": int(d.n_dofs), "cnem_nodes": int(c.n_dofs)}
    return counts, coupler


def detached_particles(dem) -> list[int]:
    """Particles of a DEM engine in bonded clusters detached from the body (its largest connected
    component of the bond graph): they fly off under a load or a correction."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    n, pairs = dem.state.n, np.asarray(dem.bonds.pairs)
    g = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(g, directed=False)
    return np.flatnonzero(label != np.argmax(np.bincount(label))).tolist()


def advise(name: str, overrides: list[str] | None = None, *, check: bool = False, reference: str = "cnem",
           l_curve: bool = True, regions: bool = True, coupling: bool = True) -> Advice:
    """Where the DEM must be (``regions``), then resolve, explain, count and (``check``) test the coupling
    parameters of a scene (``coupling = False``: the regions alone, no engine built)."""
    from interface_server.coupling3d import cond_vs_l

    scene = _coupled_scene(name, overrides or [])
    reg = advise_regions(scene) if regions else None
    if reg and reg.get("dem_start") is not None and scene.regions.dem == "auto":
        from interface_server.auto_region import placement_overrides

        scene = _reload(scene, placement_overrides(reg["dem_start"], reg.get("dem_end"),   # where the run puts it
                                                   reg.get("dem_regions") or ()))
    values, lines, warns = explain_rules(scene)
    adv = Advice(scene, values, warnings=warns, regions=reg)
    if reg:
        adv.lines += reg["lines"]
    if not coupling:
        return adv
    if reg and reg.get("model") in ("cnem", "dem"):
        adv.lines.append(f"the coupling parameters of the coupled scene as given (regions.dem = auto would run the "
                         f"full {reg['model'].upper()}):")
    adv.lines.append(f"coupling parameters for {scene.name} (h_D = mean radius {_mm(scene.dem.mean_radius)}, "
                     f"h_C = {_mm(scene.cnem.h)}, zone {_zones_text(scene)}):")
    adv.lines += ["  " + s for s in lines]
    counts, coupler = inspect(scene)
    adv.counts = counts
    adv.cond_A = float(coupler.cond_A)
    adv.lines.append(f"  zone: {counts['cnem_in_zone']} CNEM nodes ({counts['cnem_bridge']} bridge nodes), "
                     f"{counts['particles_in_zone']} particles ({counts['particles_bridge']} bridge particles), "
                     f"{counts['mediator']} mediator nodes; the particle hull leaves "
                     f"{100 * counts['uncovered']:.1f} % of the zone uncovered")
    l = values["l"]
    msg = f"  Cond(A) = {adv.cond_A:.4g} at l = {_mm(l)} ({l / values['h_B']:.3g} h_B)"
    if l_curve:
        curve = cond_vs_l(coupler, values["h_B"] * np.concatenate([[0.0], np.geomspace(0.05, 5.0, 21)]))
        adv.l_opt = curve.l_opt
        cond_l2 = float(curve.cond[0])
        msg += (f"; minimum {curve.cond_opt:.4g} at l_opt = {_mm(curve.l_opt)} = {curve.l_opt / values['h_B']:.3g} h_B, "
                f"L2 (l = 0) {cond_l2:.4g}")
    adv.lines.append(msg)
    if counts["particles_bridge"] < MIN_PARTICLES_PER_MEDIATOR_NODE * counts["mediator"]:
        warns.append(f"{counts['particles_bridge']} bridge particles for {counts['mediator']} mediator nodes: the "
                     f"mediator is finer than the DEM can carry (c_D has a null space); raise h_B")
    if counts["detached"]:
        xs = ", ".join(f"{v * 1e3:.4g}" for v in counts["detached_x"][:6])
        warns.append(f"{len(counts['detached'])} DEM particles form bonded clusters detached from the body "
                     f"(x = {xs} mm): they fly off under a load; change dem.seed")
    if counts["uncovered"] > MAX_UNCOVERED:
        warns.append(f"the particle hull leaves {100 * counts['uncovered']:.0f} % of the zone uncovered (particles "
                     f"stop ~R inside its faces): widen L_B or use smaller particles")
    if check:
        adv.check = check_run(scene, reference=reference)
        adv.lines += ["  " + s for s in adv.check["lines"]]
    for w in warns:
        adv.lines.append(f"  warning: {w}")
    sets = [f"--set coupling.{k}=\"{v * 1e3:.4g} mm\"" for k, v in
            (("L_B", values["L_B"]), ("h_B", adv.check["recommended_h_B"] if adv.check else values["h_B"]))]
    sets.append(f"--set regions.dem_lead=\"{values['dem_lead'] * 1e3:.4g} mm\"")
    adv.lines.append("  scene lines: " + " ".join(sets) + " --set coupling.l=auto --set coupling.weight=cubic "
                     "--set coupling.eps=0.05")
    return adv


# ----------------------------------------------------------------------------- the test run
def _response(scene: Scene, overrides: list[str], model: str, duration: float) -> tuple[np.ndarray, np.ndarray, float]:
    from interface_server.local import build_engines, run_local

    sc = _reload(scene, [f"model={model}", f"time.duration={duration}"] + overrides)
    tic = time.perf_counter()
    engines = build_engines(sc)
    run = run_local(sc, engines, record_every=2)
    role = "cnem" if model == "cnem" else "dem"
    y = response_along_load(sc.load.kind, run.series(role, "free_end/displacement"),
                            run.series(role, "free_end/rotation"))
    return run.series(role, "time"), np.asarray(y, float), time.perf_counter() - tic


def _reload(scene: Scene, overrides: list[str]) -> Scene:
    """The scene (its resolved text) with more overrides."""
    from common.io.scene import apply_overrides, build_scene, dumps_toml, tomllib

    raw = apply_overrides(tomllib.loads(scene.text), overrides)
    return build_scene(raw, text=dumps_toml(raw))


def deviation(t: np.ndarray, y: np.ndarray, t_ref: np.ndarray, y_ref: np.ndarray, tol: float = CHECK_TOL) -> dict:
    """Deviation of a response from a reference on their common time span.

    ``swing`` = rms(y - m) / rms(y_ref - m), m the reference's mean; ``sign`` -1 (inward: swing below
    1 - tol), +1 (outward: above 1 + tol) or 0; ``rel_l2`` = ||y - y_ref|| / ||y_ref||.
    """
    T = min(t[-1], t_ref[-1])
    g = np.linspace(max(t[0], t_ref[0]), T, 2000)
    a, b = np.interp(g, t, y), np.interp(g, t_ref, y_ref)
    m = float(b.mean())
    den = float(np.sqrt(np.mean((b - m) ** 2)))
    swing = float(np.sqrt(np.mean((a - m) ** 2))) / den if den > 0 else math.nan
    sign = 0 if abs(swing - 1) <= tol else (1 if swing > 1 else -1)
    return {"swing": swing, "sign": sign, "rel_l2": float(np.linalg.norm(a - b) / np.linalg.norm(b))}


def adjusted_h_B(scene: Scene, sign: int) -> float:
    """One geometric half step of h_B towards h_C (sign -1, inward) or h_D (sign +1, outward), <= L_B / 2."""
    cp, h_C, h_D = scene.coupling, scene.cnem.h, scene.dem.mean_radius
    if sign == 0:
        return cp.h_B
    target = h_C if sign < 0 else h_D
    return float(f"{min(math.sqrt(cp.h_B * target), 0.5 * cp.L_B):.4g}")


def check_run(scene: Scene, reference: str = "cnem", periods: float = 1.0) -> dict:
    """The --check test run (module doc): reference, coupled at h_B, coupled at the adjusted h_B."""
    if reference not in ("cnem", "dem"):
        raise BdcoupleError(f"--reference must be cnem or dem, got {reference!r}")
    th = scene_theory(scene)
    if not th.get("f0"):
        raise SceneError("load.kind", scene.load.kind, "step, transverse, torque or velocity for the test run")
    duration = periods / th["f0"]
    h0 = scene.coupling.h_B
    t_r, y_r, wall_r = _response(scene, [], reference, duration)
    t0, y0, wall0 = _response(scene, [f"coupling.h_B={h0}"], "coupled", duration)
    d0 = deviation(t0, y0, t_r, y_r)
    word = {-1: "inward (particles over-constrained: h_B must grow)",
            1: "outward (particles under-constrained: h_B must shrink)", 0: "none beyond the tolerance"}
    lines = [f"check: {periods:g} period(s) = {duration * 1e6:.4g} us against the full {reference.upper()} "
             f"({wall_r:.1f} s): h_B = {_mm(h0)} swing {d0['swing']:.4f}, rel L2 {d0['rel_l2']:.4f} "
             f"({wall0:.1f} s); deviation {word[d0['sign']]}"]
    out = {"reference": reference, "duration": duration, "h_B": h0, "first": d0, "recommended_h_B": h0}
    h1 = adjusted_h_B(scene, d0["sign"])
    if h1 != h0:
        t1, y1, wall1 = _response(scene, [f"coupling.h_B={h1}"], "coupled", duration)
        d1 = deviation(t1, y1, t_r, y_r)
        better = d1["rel_l2"] < d0["rel_l2"]
        lines.append(f"check: adjusted h_B = {_mm(h1)}: swing {d1['swing']:.4f}, rel L2 {d1['rel_l2']:.4f} "
                     f"({wall1:.1f} s) -> keep {_mm(h1 if better else h0)}")
        out.update(adjusted_h_B=h1, second=d1, recommended_h_B=h1 if better else h0)
    out["lines"] = lines
    return out

