"""``regions.dem = "auto"``: where the particles must be, from a continuum pre-run (SI in, SI out).

A full-CNEM run of the scene records, per node, the peak over the run of the DEM failure
criterion's continuum equivalent, as a fraction of its value at the tensile strength in uniaxial
tension (the test the DEM's strength is calibrated by, ``dem_solver.strength``):

* ``beam_stress`` (and an elastic scene with a ``material.tensile_strength``): the largest
  principal stress over sigma_t;
* ``hydrostatic``: the mean stress tr(sigma) / 3 over its uniaxial value sigma_t / 3.

The stress is the node's SCNI-smoothed strain times the material's isotropic stiffness,
sigma = lambda tr(eps) I + 2 mu eps (:func:`stress`). Along x the criterion profile is the
largest node value of each node layer (:func:`layer_profile`); the DEM region is every interval
where the profile, linearly interpolated between layers, exceeds ``threshold`` (exact crossings,
:func:`exceeding_intervals`), each widened on both sides by the margin (:func:`margin`):

    margin = max(MARGIN_DIAMETERS particle diameters, c_P t_load),

t_load the scene's shortest load time (a pulse's rise or decay, a step's rise; none: 0) and c_P
the P-wave speed, the fastest wave: a front smeared over t_load moves the place where it first
reaches the threshold by up to c_P t_load between the continuum and the DEM, and five diameters
keep a crack's first bonds (one particle's bonds span two diameters) and their neighbours'
redistribution off the region's faces. Widened intervals closer than two bridging zones are merged
(two zones and the pure CNEM between them would cost more than the particles they spare).

Why ``threshold`` = :data:`DEFAULT_THRESHOLD` = 0.5: in the strength calibration the first bond
fails at 69 % of the specimen's peak stress (docs/validation.md section 9.1) and the 3D bar's
free face overshoots the 1D stress by 6-8 % (section 9.2); the DEM's bonds carry the continuum's
stress with a local scatter the smoothed nodal stress does not have. At half the strength a bond
breaking below 69 % of it still lies in the region with a further factor 1.4 for that scatter.

The bridging zones lie outside the regions (a crack must not enter one: ``coupling.on_crack_in_zone``).
:func:`layout` places one DEM region over the regions, from the lowest region's start minus a zone
to the highest one's end plus a zone (``regions.dem_start``, ``regions.dem_end``: two zones, or one
where the DEM reaches an end of the body), and says what that costs over the regions themselves. Of the layouts that hold the regions, the coupled one
and the full DEM, :func:`cheapest` keeps the one the cost model estimates cheaper.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DEFAULT_THRESHOLD = 0.5
MARGIN_DIAMETERS = 5.0
CRITERIA = ("principal", "hydrostatic")


def criterion_kind(failure: str) -> str:
    """The continuum equivalent of a ``dem.failure`` mode: ``hydrostatic`` or ``principal``."""
    return "hydrostatic" if failure == "hydrostatic" else "principal"


def stress(grad: np.ndarray, lam: float, mu: float) -> np.ndarray:
    """Cauchy stress (n, 3, 3) Pa from displacement gradients (n, 3, 3) [c, alpha, i] = du_alpha/dx_i."""
    g = np.asarray(grad, float)
    eps = 0.5 * (g + np.transpose(g, (0, 2, 1)))
    tr = np.trace(eps, axis1=1, axis2=2)
    return lam * tr[:, None, None] * np.eye(3) + 2.0 * mu * eps


def criterion_ratio(sigma: np.ndarray, kind: str, tensile_strength: float) -> np.ndarray:
    """The criterion (n,) of stresses (n, 3, 3) Pa as a fraction of its value at ``tensile_strength`` (Pa)
    in uniaxial tension: sigma_1 / sigma_t (``principal``), tr(sigma) / sigma_t (``hydrostatic``)."""
    if kind not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}, got {kind!r}")
    if not tensile_strength > 0:
        raise ValueError(f"the tensile strength must be > 0, got {tensile_strength!r}")
    s = np.asarray(sigma, float)
    if kind == "hydrostatic":
        return np.trace(s, axis1=1, axis2=2) / tensile_strength
    return np.linalg.eigvalsh(0.5 * (s + np.transpose(s, (0, 2, 1))))[:, -1] / tensile_strength


def layer_ids(x: np.ndarray, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Node layers along x: runs of sorted x whose neighbours are within ``gap`` (m); each node's layer
    index (n,) and the layers' mean x (nl,), m."""
    x = np.asarray(x, float)
    order = np.argsort(x, kind="stable")
    new = np.concatenate([[0], (np.diff(x[order]) > gap).astype(np.int64)])
    ids = np.empty(x.size, np.int64)
    ids[order] = np.cumsum(new)
    nl = int(ids.max()) + 1 if x.size else 0
    return ids, np.bincount(ids, x, nl) / np.bincount(ids, minlength=nl)


def layer_profile(x: np.ndarray, value: np.ndarray, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """The largest ``value`` of each node layer along x: layers are runs of sorted x whose neighbours are
    within ``gap`` (m); returns their mean x (m) and the peak, both (nl,)."""
    x, value = np.asarray(x, float), np.asarray(value, float)
    order = np.argsort(x, kind="stable")
    xs, vs = x[order], value[order]
    starts = np.concatenate([[0], np.flatnonzero(np.diff(xs) > gap) + 1])
    return np.add.reduceat(xs, starts) / np.diff(np.append(starts, xs.size)), np.maximum.reduceat(vs, starts)


def exceeding_intervals(xs: np.ndarray, peak: np.ndarray, threshold: float) -> list[tuple[float, float]]:
    """Intervals [a, b] of x where the piecewise-linear profile (xs increasing, m) exceeds ``threshold``,
    ends at the exact crossings (a layer over the threshold at the body's first or last layer: that x)."""
    xs, p = np.asarray(xs, float), np.asarray(peak, float)
    over = p > threshold
    out = []
    i, n = 0, xs.size
    while i < n:
        if not over[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and over[j + 1]:
            j += 1

        def cross(k0, k1):   # the threshold's crossing between layers k0 (below) and k1 (over) or the reverse
            return float(xs[k0] + (threshold - p[k0]) * (xs[k1] - xs[k0]) / (p[k1] - p[k0]))

        a = float(xs[i]) if i == 0 else cross(i - 1, i)
        b = float(xs[j]) if j == n - 1 else cross(j, j + 1)
        out.append((a, b))
        i = j + 1
    return out


def margin(mean_radius: float, c_p: float, load_time: float) -> tuple[float, str]:
    """The region's margin (m) and why: MARGIN_DIAMETERS particle diameters or the distance c_P t_load."""
    dia = MARGIN_DIAMETERS * 2.0 * mean_radius
    wave = c_p * max(load_time, 0.0)
    if wave > dia:
        return wave, f"c_P t_load = {c_p:.4g} m/s x {load_time * 1e6:.4g} us (the shortest load time)"
    return dia, f"{MARGIN_DIAMETERS:g} particle diameters (2 R = {2e3 * mean_radius:.4g} mm)"


def widen_and_merge(intervals, widen: float, length: float, min_gap: float) -> list[tuple[float, float]]:
    """Each interval widened by ``widen`` both sides and clipped to [0, length]; neighbours whose gap is
    below ``min_gap`` merged (m)."""
    wide = sorted((max(0.0, a - widen), min(length, b + widen)) for a, b in intervals)
    out: list[list[float]] = []
    for a, b in wide:
        if out and a - out[-1][1] < min_gap:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


@dataclass(frozen=True)
class Layout:
    """The DEM placement: one DEM region [dem_start, dem_end] over every region the criterion asks for.

    ``model``: ``cnem`` (nothing exceeds: no DEM), ``dem`` (the region leaves no room for a zone and a
    pure CNEM part at either end: the whole body) or ``coupled`` with ``dem_start`` (m; 0: the DEM
    starts at the body's start) and ``dem_end`` (m; None: it reaches x = length), the zones
    [dem_start, dem_start + L_B] and [dem_end - L_B, dem_end] wholly outside the regions; ``dem_span``
    the DEM's pure part; ``regions`` the regions the criterion asks for; ``notes`` what the layout
    gave up."""

    model: str
    dem_start: float | None
    dem_span: tuple[float, float] | None
    regions: list
    notes: list = field(default_factory=list)
    dem_end: float | None = None
    length: float | None = None  # the body's, m
    dem_regions: tuple = ()      # several DEM regions [start, end] (zones included), m; () for one
    spans: tuple = ()            # the pure DEM part of each DEM region, m


    @property
    def dem_fraction(self) -> float | None:
        """Length of the DEM's pure part over the regions' (>= 1; None without regions)."""
        need = sum(b - a for a, b in self.regions)
        if not need or self.dem_span is None:
            return None
        spans = self.spans or (self.dem_span,)
        return sum(b - a for a, b in spans) / need


def layout(regions, length: float, L_B: float, min_cnem: float, dem_lead: float = 0.0) -> Layout:
    """Place DEM regions over ``regions`` (m): each group of regions gets one DEM region, a zone
    [start, start + L_B] ending where its lowest region starts and a zone [end - L_B, end] starting where
    its highest ends (CNEM | DEM | CNEM); regions closer than two zones and a pure CNEM part of
    ``min_cnem`` (2 h_C; twice ``dem_lead`` if more) share one DEM region, the gap filled. An end of the
    body without room for a zone, ``min_cnem`` and ``dem_lead`` takes the DEM to that end (dem_start = 0,
    dem_end = None = length); a single group without room at either end: the whole body is DEM."""
    regions = sorted((float(a), float(b)) for a, b in regions)
    if not regions:
        return Layout("cnem", None, None, [], ["no part of the body exceeds the threshold: no DEM"])
    notes = []
    room = max(min_cnem, dem_lead * (1 + 1e-9))
    apart = 2.0 * L_B + max(min_cnem, 2.0 * dem_lead * (1 + 1e-9))   # two zones and a pure CNEM part between
    groups = [[regions[0]]]
    for r in regions[1:]:
        if r[0] - groups[-1][-1][1] >= apart:
            groups.append([r])
        else:
            groups[-1].append(r)
    skipped = [(b, a2) for g in groups for (_, b), (a2, _) in zip(g, g[1:]) if a2 > b]
    if skipped:
        notes.append("regions closer than two zones and a pure CNEM part share a DEM region: the particles also "
                     "fill " + ", ".join(f"[{a * 1e3:.4g}, {b * 1e3:.4g}] mm" for a, b in skipped)
                     + " that the criterion leaves to the continuum")
    lo, hi = groups[0][0][0], groups[-1][-1][1]
    at_start, at_end = lo - L_B < room, hi + L_B > length - room
    if at_start and at_end and len(groups) == 1:
        notes.append(f"the regions span [{lo * 1e3:.4g}, {hi * 1e3:.4g}] mm: a zone of {L_B * 1e3:.4g} mm and a pure "
                     f"CNEM part of {min_cnem * 1e3:.4g} mm fit at neither end; the whole body is DEM")
        return Layout("dem", None, (0.0, length), regions, notes, None, length)
    if at_start and lo > 0:
        notes.append(f"the DEM from x = 0: a zone and a pure CNEM part do not fit below {lo * 1e3:.4g} mm")
    if at_end and hi < length:
        notes.append(f"the DEM to x = length: a zone and a pure CNEM part do not fit above {hi * 1e3:.4g} mm")
    dem = []
    for k, g in enumerate(groups):
        a = 0.0 if (k == 0 and at_start) else g[0][0] - L_B
        b = length if (k == len(groups) - 1 and at_end) else g[-1][1] + L_B
        dem.append((a, b))
    spans = [(a + L_B if a > 0 else 0.0, b - L_B if b < length else length) for a, b in dem]
    span = (spans[0][0], spans[-1][1]) if len(spans) == 1 else None
    return Layout("coupled", dem[0][0], span if span else (spans[0][0], spans[-1][1]), regions, notes,
                  None if dem[-1][1] >= length else dem[-1][1], length,
                  tuple(dem) if len(dem) > 1 else (), tuple(spans))


def cheapest(lay: Layout, wall_coupled: float, wall_dem: float) -> Layout:
    """The cheaper of two layouts that both hold the regions: the coupled ``lay`` and the full DEM, by their
    estimated wall times (s; :func:`common.numerics.cost.estimate`). A continuum as fine as the particles,
    or a run too short for the coupling's set-up and per-step overheads to pay, makes the full DEM the
    cheaper answer."""
    if lay.model != "coupled" or wall_coupled <= wall_dem:
        return lay
    return Layout("dem", None, (0.0, lay.length if lay.length is not None else lay.dem_span[1]), lay.regions, lay.notes + [
        f"the coupled layout (regions.dem_start = {lay.dem_start * 1e3:.4g} mm) is estimated at {wall_coupled:.3g} s, "
        f"{wall_coupled / wall_dem:.3g} times the full DEM's {wall_dem:.3g} s (the continuum, the coupling and their "
        f"set-up cost more than the particles they spare): the full DEM"])
