"""``regions.dem = "auto"``: the full-CNEM pre-run and the DEM region it asks for.

:func:`prerun` runs the scene as a full CNEM (``model = cnem``, the struck face the coupled run's:
``load.face`` as resolved for it), in process, and keeps per node the peak over the run of the
failure criterion's continuum equivalent (:mod:`common.numerics.auto_region`: the SCNI nodal
strain times the material's stiffness, as a fraction of its value at ``material.tensile_strength``
in uniaxial tension) and the first time it reached 1, and per node layer the same of the
layer's volume-mean ratio (the section mean, what the 1D spall theory speaks of). The struck
face's nodes are left out: they carry the traction as point forces, and their smoothed strain is
not the material's (spall-bar: 1.2 sigma_t of tension at the struck face's axis node within 4 us
of the compressive pulse, where the interior nodes reach 0.03). :func:`choose` turns that into the regions,
margins, zone and today's layout (:func:`common.numerics.auto_region.layout`).
:func:`scene_overrides` is the ``bdcouple.scene_resolvers`` entry (:mod:`common.cli.resolve`):
``--set`` lines pinning ``regions.dem_start`` (or ``model = cnem`` / ``dem``) and
``regions.auto_record``, the pre-run's record (JSON) that the run copies into its folder as
``auto_region.json`` and the report draws as ``regions.png``. Records are cached by the pre-run
scene's text (``$BDCOUPLE_CACHE/auto-region``), so ``bdcouple advise`` and the run share one
pre-run.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import SceneError
from common.io.scene import Scene
from common.numerics import auto_region as ar
from common.numerics.weights import zones_of

log = logging.getLogger(__name__)

RECORD_VERSION = "auto-region-5"   # bump when the pre-run or the record changes: part of the cache key


@dataclass
class PreRun:
    """Per-node peaks of the criterion ratio over a full-CNEM run (SI)."""

    x: np.ndarray              # (n, 3) node positions, m
    peak: np.ndarray           # (n,) largest criterion ratio over the run
    first: np.ndarray          # (n,) first time the ratio reached 1, s (nan: never)
    kind: str                  # principal or hydrostatic
    strength: float            # Pa
    dt: float
    steps: int
    wall_s: float
    spacing: float             # the CNEM's layer spacing, m
    mean_x: np.ndarray = None          # (nl,) node layers' x, m
    mean_peak: np.ndarray = None       # (nl,) peak over the run of the layer's volume-mean ratio
    mean_first: np.ndarray = None      # (nl,) first time the layer's mean ratio reached 1, s (nan: never)


def prerun_scene(scene: Scene) -> Scene:
    """The scene as a full CNEM, struck on the face the coupled run is (its resolved ``load.face``)."""
    from common.io.scene import apply_overrides, build_scene, dumps_toml, tomllib

    raw = apply_overrides(tomllib.loads(scene.text), ["model=cnem", f"load.face={scene.load.face}"])
    return build_scene(raw, text=dumps_toml(raw))


def strength_of(scene: Scene) -> float:
    """``material.tensile_strength`` (Pa) of a 3D scene; a SceneError naming what is missing."""
    if scene.dim != 3:
        raise SceneError("regions.dem", "auto", "given in 1D (the pre-run is the 3D CNEM's)")
    s = scene.material.tensile_strength
    if s is None:
        raise SceneError("material.tensile_strength", "auto", "a tensile strength (e.g. \"50 MPa\") for "
                         "regions.dem = \"auto\" (its threshold is a fraction of it)")
    return float(s)


def prerun(scene: Scene) -> PreRun:
    """The full-CNEM pre-run of ``scene`` (module doc), every step sampled."""
    from cnem_solver.beam3d import build_beam
    from common.numerics.scni import lame
    from common.numerics.timestep import choose_dt, n_steps_for

    sigma_t = strength_of(scene)
    kind = ar.criterion_kind(scene.dem.failure)
    sc = prerun_scene(scene)
    tic = time.perf_counter()
    eng = build_beam(sc, stabilisation=sc.cnem.stabilisation, mass=sc.cnem.mass)
    dt = choose_dt(sc, eng.critical_dt())
    n = n_steps_for(sc, dt)
    lam, mu = lame(sc.material.E, sc.material.nu)
    G = eng.ni.G
    keep = np.ones(eng.n_nodes, bool)
    keep[eng.loaded] = False            # the struck face's nodes (module doc)
    if eng.loaded.size:
        # and the DEM's platen: its bonds within LOAD_GRIP diameters of the loaded face never break
        # (dem_solver.beam3d), so the continuum's stress concentration under the point loads there asks
        # for no particles
        from dem_solver.beam3d import LOAD_GRIP

        x_face = float(eng.x0[eng.loaded, 0].mean())
        keep &= np.abs(eng.x0[:, 0] - x_face) >= LOAD_GRIP * 2.0 * sc.dem.mean_radius
    peak = np.full(eng.n_nodes, -np.inf)
    first = np.full(eng.n_nodes, np.nan)
    lid, xl = ar.layer_ids(eng.x0[:, 0], 0.25 * float(eng.nodes.h))
    vol = eng.ni.volumes * keep
    vl = np.maximum(np.bincount(lid, vol, xl.size), 1e-300)
    mean_peak = np.full(xl.size, -np.inf)
    mean_first = np.full(xl.size, np.nan)
    eng.start(dt)
    for _ in range(n):
        eng.predict()
        eng.correct(None)
        grad = np.stack([g @ eng.u for g in G], axis=2)
        r = ar.criterion_ratio(ar.stress(grad, lam, mu), kind, sigma_t)
        np.maximum(peak, r, out=peak)
        new = (r >= 1.0) & np.isnan(first)
        first[new] = eng.t
        rm = np.bincount(lid, vol * r, xl.size) / vl
        np.maximum(mean_peak, rm, out=mean_peak)
        new = (rm >= 1.0) & np.isnan(mean_first)
        mean_first[new] = eng.t
    has = np.bincount(lid, keep, xl.size) > 0
    return PreRun(eng.x0[keep].copy(), peak[keep], first[keep], kind, sigma_t, dt, n, time.perf_counter() - tic,
                  float(eng.nodes.h), xl[has], mean_peak[has], mean_first[has])


def load_time(scene: Scene) -> float:
    """The scene's shortest load time, s: a pulse's rise or decay, a step's rise (0 for the others)."""
    ld = scene.load
    if ld.kind == "pulse":
        return min(t for t in (ld.rise_time, ld.pulse_duration - ld.rise_time) if t > 0)
    if ld.kind in ("step", "transverse", "torque"):
        return ld.rise_time
    return 0.0


def p_wave_speed(scene: Scene) -> float:
    m = scene.material
    return math.sqrt(m.E / m.rho * (1 - m.nu) / ((1 + m.nu) * (1 - 2 * m.nu)))


@dataclass
class Choice:
    """What the pre-run asks for (SI): the layer profile, the regions and today's layout."""

    scene: str
    kind: str
    strength: float
    threshold: float
    layers_x: list
    layers_peak: list
    layers_first: list
    peak: float                # the largest ratio anywhere
    peak_x: float              # where, m
    intervals: list            # [a, b] over the threshold, m
    margin: float
    margin_reason: str
    L_B: float
    regions: list              # widened and merged, m
    model: str                 # coupled, cnem or dem
    dem_start: float | None
    dem_span: list | None
    notes: list = field(default_factory=list)
    first_time: float | None = None   # first time the ratio reached 1 anywhere, s
    first_x: float | None = None      # where, m
    prerun: dict = field(default_factory=dict)
    nodes: dict = field(default_factory=dict)   # per-node x, peak (the criterion field)
    section: dict = field(default_factory=dict)  # per layer x, peak and first time >= 1 of the section mean
    dem_end: float | None = None                 # m; None: the DEM reaches x = length
    dem_regions: list = field(default_factory=list)  # several DEM regions [start, end], m ([] for one)

    def statement(self) -> str:
        pct = f"{100 * self.peak:.3g} %"
        if self.model == "cnem":
            return (f"regions.dem = auto: the criterion ({self.kind}) peaks at {pct} of the strength, under the "
                    f"threshold {100 * self.threshold:.3g} %: the continuum alone answers this scene; it runs as a "
                    f"full CNEM")
        regs = ", ".join(f"[{a * 1e3:.4g}, {b * 1e3:.4g}] mm" for a, b in self.regions)
        if self.model == "dem":
            return f"regions.dem = auto: DEM regions {regs}; " + "; ".join(self.notes)
        return (f"regions.dem = auto: the criterion ({self.kind}) peaks at {pct} of the strength at x = "
                f"{self.peak_x * 1e3:.4g} mm; DEM regions {regs} (margin {self.margin * 1e3:.4g} mm: "
                f"{self.margin_reason}); {self.placement()}"
                + ("; " + "; ".join(self.notes) if self.notes else ""))

    def placement(self) -> str:
        """``regions.dem_start = ... mm[, regions.dem_end = ... mm], zone(s) [...]`` of a coupled choice."""
        L_B, L = self.L_B, self.length()
        regs = self.dem_regions or [[self.dem_start, L if self.dem_end is None else self.dem_end]]
        zones = [z.extent for z in zones_of(regs, L_B, L)]
        zs = (", zone " if len(zones) == 1 else ", zones ") + ", ".join(f"[{z0 * 1e3:.4g}, {z1 * 1e3:.4g}] mm"
                                                                        for z0, z1 in zones)
        if self.dem_regions:
            return "regions.dem_regions = " + ", ".join(f"[{a * 1e3:.4g}, {b * 1e3:.4g}] mm" for a, b in regs) + zs
        b = self.dem_end
        return (f"regions.dem_start = {self.dem_start * 1e3:.4g} mm"
                + (f", regions.dem_end = {b * 1e3:.4g} mm" if b is not None else "") + zs)

    def length(self) -> float:
        """The body's length (the pre-run's profile ends there), m."""
        return float(self.layers_x[-1]) if self.layers_x else float("inf")

    def overrides(self, record: str = "", face: str = "end") -> list[str]:
        """``--set`` lines of the choice; a full model keeps the struck face of the pre-run (``face``), so that
        the record's x and the run's agree."""
        if self.model == "coupled":
            out = placement_overrides(self.dem_start, self.dem_end, self.dem_regions)
        else:
            out = [f"model={self.model}"] + ([f"load.face={face}"] if face != "end" else [])
        if record:
            out.append(f"regions.auto_record={json.dumps(record)}")
        return out

    def to_json(self) -> dict:
        return {"version": RECORD_VERSION, **{k: getattr(self, k) for k in self.__dataclass_fields__}}


def variant(scene: Scene, overrides: list[str]) -> Scene:
    """``scene`` (its resolved text) with more ``--set`` lines."""
    from common.io.scene import apply_overrides, build_scene, dumps_toml, tomllib

    raw = apply_overrides(tomllib.loads(scene.text), overrides)
    return build_scene(raw, text=dumps_toml(raw))


def placement_overrides(dem_start: float, dem_end: float | None, dem_regions=()) -> list[str]:
    """The ``--set`` lines of a DEM placement (SI numbers): one region from ``dem_start`` to ``dem_end`` (None:
    to the end), or ``dem_regions`` when there are several."""
    if dem_regions:
        return ["regions.dem_regions=[" + ", ".join(f"[{a!r}, {b!r}]" for a, b in dem_regions) + "]"]
    return [f"regions.dem_start={dem_start!r}"] + ([f"regions.dem_end={dem_end!r}"] if dem_end is not None else [])


def estimates(scene: Scene, dem_start: float | None, dem_end: float | None = None, dem_regions=()) -> dict:
    """The cost model's wall times (s) of the full DEM, the full CNEM and (``dem_start`` given) the coupled run
    with the DEM from there (to ``dem_end``, or to the end; or ``dem_regions``) (:func:`common.numerics.cost.estimate`)."""
    from common.numerics.cost import estimate

    out = {m: estimate(variant(scene, [f"model={m}"])).wall_s for m in ("dem", "cnem")}
    at = placement_overrides(dem_start, dem_end, dem_regions) if dem_start is not None else None
    out["coupled"] = estimate(variant(scene, at)).wall_s if at else None
    return out


def choose_from(pre: PreRun, scene: Scene) -> Choice:
    """The regions and layout of ``scene`` from its pre-run."""
    thr = scene.regions.auto_threshold
    xs, pk = ar.layer_profile(pre.x[:, 0], pre.peak, 0.25 * pre.spacing)
    first = np.where(np.isnan(pre.first), np.inf, pre.first)
    _, fl = ar.layer_profile(pre.x[:, 0], -first, 0.25 * pre.spacing)
    fl = -fl
    L = scene.geometry.length
    mg, why = ar.margin(scene.dem.mean_radius, p_wave_speed(scene), load_time(scene))
    iv = ar.exceeding_intervals(xs, pk, thr)
    regions = ar.widen_and_merge(iv, mg, L, 2.0 * scene.coupling.L_B)
    lay = ar.layout(regions, L, scene.coupling.L_B, 2.0 * scene.cnem.h, scene.regions.dem_lead)
    walls = estimates(scene, lay.dem_start, lay.dem_end, lay.dem_regions)
    if lay.model == "coupled":
        lay = ar.cheapest(lay, walls["coupled"], walls["dem"])
    k = int(np.argmax(pre.peak))
    fin = np.isfinite(first)
    j = int(np.argmin(first)) if fin.any() else None
    return Choice(scene.name, pre.kind, pre.strength, thr, xs.tolist(), pk.tolist(),
                  [None if not math.isfinite(v) else float(v) for v in fl], float(pre.peak[k]), float(pre.x[k, 0]),
                  [list(i) for i in iv], mg, why, scene.coupling.L_B, [list(r) for r in regions], lay.model,
                  lay.dem_start, list(lay.dem_span) if lay.dem_span else None, list(lay.notes),
                  float(first[j]) if j is not None else None, float(pre.x[j, 0]) if j is not None else None,
                  {"dt": pre.dt, "steps": pre.steps, "wall_s": pre.wall_s, "nodes": int(pre.x.shape[0]),
                   "estimated_wall_s": walls},
                  {"x": np.round(pre.x, 7).tolist(), "peak": [float(f"{v:.6g}") for v in pre.peak]},
                  {"x": pre.mean_x.tolist(), "peak": pre.mean_peak.tolist(),
                   "first": [None if math.isnan(v) else float(v) for v in pre.mean_first]}
                  if pre.mean_x is not None else {}, lay.dem_end, [list(r) for r in lay.dem_regions])


def cache_dir() -> Path:
    env = os.environ.get("BDCOUPLE_CACHE")
    return (Path(env) if env else Path.home() / ".cache" / "bdcouple" / "calibration") / "auto-region"


def _key(scene: Scene) -> str:
    """The cache key: the pre-run scene's text without what the pre-run does not read."""
    from common.io.scene import tomllib

    raw = tomllib.loads(prerun_scene(scene).text)
    for sec in ("outputs", "transport", "check"):
        raw.pop(sec, None)
    raw.get("regions", {}).pop("auto_record", None)
    raw.get("regions", {}).pop("dem_start", None)
    raw.get("regions", {}).pop("dem_end", None)
    raw.get("regions", {}).pop("dem_regions", None)
    return hashlib.sha256((RECORD_VERSION + json.dumps(raw, sort_keys=True)).encode()).hexdigest()[:16]


def choose(scene: Scene, *, cache: bool = True) -> tuple[Choice, Path | None]:
    """The pre-run's choice for ``scene`` (read from the cache when it holds this scene's) and its record."""
    path = cache_dir() / f"{scene.name}-{_key(scene)}.json" if cache else None
    if path is not None and path.is_file():
        try:
            d = json.loads(path.read_text())
            d.pop("version", None)
            return Choice(**d), path
        except (ValueError, TypeError):
            log.warning("auto region: unreadable cached record %s, running the pre-run again", path)
    ch = choose_from(prerun(scene), scene)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(ch.to_json()))
        tmp.replace(path)
    return ch, path


def scene_overrides(scene: Scene, *, progress: bool = False) -> list[str]:
    """The ``bdcouple.scene_resolvers`` entry: pin ``regions.dem = "auto"`` of a coupled scene (module doc);
    nothing for other scenes or one already pinned (``regions.auto_record`` set)."""
    if scene.model != "coupled" or scene.regions.dem != "auto" or scene.regions.auto_record:
        return []
    ch, path = choose(scene)
    log.warning(ch.statement())
    return ch.overrides(str(path) if path else "", face=scene.load.face)
