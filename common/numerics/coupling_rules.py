"""The coupling-parameter rules of paper section 4.3, as formulas (SI in, SI out).

Paper section 4.3 recommends: the H1 junction with l ~ l_opt ~ h_B; C1 (cubic) weights with
eps = 0.05; the bridging width L_B "as narrow as possible, containing a sufficient number of CNEM
nodes and DEM particles"; then a mediator spacing h_D <= h_B <= h_C, adjusted by the sign of the
deviation a test run shows. It gives no formula; these are the ones the project uses, each
anchored on the paper's own numbers:

* ``L_B``: the smallest width holding ``LB_CNEM_SPACINGS`` = 2.5 CNEM spacings (so the cubic
  weight changes by at most ~0.6 between adjacent CNEM nodes, and the zone holds three node
  layers) and ``LB_PARTICLE_DIAMETERS`` = 5 mean particle diameters (so that the particle hull,
  which stops ~R inside the zone, still covers ~90 % of its length), and at least two mediator
  cells when h_B is given; rounded up to a whole number of mean radii. For the validation beam
  (h_C = 4 mm, R = 1 mm) this gives the paper's L_B = 10 mm (Fig. 41).
* ``h_B``: the geometric mean sqrt(h_D h_C), widened in proportion to L_B beyond the reference
  width ``LB_REF_OVER_HC`` h_C, clipped to [h_D, min(h_C, L_B / 2)]; h_D is the mean particle
  radius (the paper's h_D = r). This reproduces the optimal spacings of paper section 4.2.5:
  h_C = 5 h_D, L_B = 2 mm -> 2.2 h_D (paper: 2 h_D, Fig. 38); h_C = 10 h_D, L_B = 2 mm -> 3.2
  h_D (paper: 3 h_D, Fig. 39); h_C = 10 h_D, L_B = 6 mm -> 9.5 h_D (paper: 9 h_D, Fig. 40).
* ``l``: h_B (paper section 4.2.1; Table 5: l_opt = 230 um for h_B = 320 um).
* ``regions.dem_lead`` (not in the paper): ``DEM_LEAD_RADII`` = 3 mean radii, so that the
  particles at the zone's face x = dem_start are interior ones rather than the packing's end
  layer (validation tension beam, R = 1 mm: coupled mean error +2.1 % -> +0.8 %).

:func:`resolve` is what the scene loader calls for ``"auto"`` values; ``bdcouple advise``
explains the result with the real counts and Cond(A), and can adjust h_B by a test run.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

LB_CNEM_SPACINGS = 2.5
LB_PARTICLE_DIAMETERS = 5.0
LB_REF_OVER_HC = 2.0e-3 / 0.47e-3     # the paper beam's narrowest zone (2 mm) over its h_C (0.47 mm)
DEM_LEAD_RADII = 3.0                  # regions.dem_lead: the DEM packed this many mean radii before the zone
RECOMMENDED_WEIGHT = "cubic"
RECOMMENDED_EPS = 0.05


@dataclass(frozen=True)
class Choice:
    """One resolved parameter: ``value`` (SI), whether the rule chose it, and why."""

    name: str
    value: float
    auto: bool
    reason: str


def _round_up(x: float, unit: float) -> float:
    """x rounded up to a whole number of ``unit`` (guarding against 1e-12 round-off)."""
    return float(f"{unit * math.ceil(x / unit - 1e-9):.12g}")


def bridging_width(h_C: float, h_D: float, h_B: float | None = None) -> Choice:
    """The rule's L_B (m) from the CNEM spacing h_C, the mean particle radius h_D and, if given, h_B."""
    if not (h_C > 0 and h_D > 0):
        raise ValueError(f"need h_C > 0 and h_D > 0, got {h_C!r}, {h_D!r}")
    terms = {"CNEM": LB_CNEM_SPACINGS * h_C, "DEM": LB_PARTICLE_DIAMETERS * 2.0 * h_D}
    if h_B is not None:
        terms["mediator"] = 2.0 * h_B
    which = max(terms, key=terms.get)
    value = _round_up(terms[which], h_D)
    why = {"CNEM": f"{LB_CNEM_SPACINGS:g} CNEM spacings h_C = {h_C:.4g} m",
           "DEM": f"{LB_PARTICLE_DIAMETERS:g} particle diameters 2 h_D = {2 * h_D:.4g} m",
           "mediator": f"two mediator cells 2 h_B = {2 * h_B:.4g} m" if h_B is not None else ""}[which]
    others = ", ".join(f"{k} {v:.4g} m" for k, v in terms.items() if k != which)
    return Choice("L_B", value, True, f"narrowest zone holding {why} (the largest need; {others}), "
                                      f"rounded up to whole mean radii")


def mediator_spacing(h_C: float, h_D: float, L_B: float) -> Choice:
    """The rule's h_B (m) for CNEM spacing h_C, mean particle radius h_D and bridging width L_B."""
    if not (h_C > 0 and h_D > 0 and L_B > 0):
        raise ValueError(f"need h_C, h_D, L_B > 0, got {h_C!r}, {h_D!r}, {L_B!r}")
    base = math.sqrt(h_D * h_C)
    widen = max(1.0, L_B / (LB_REF_OVER_HC * h_C))
    raw = base * widen
    hi = min(h_C, 0.5 * L_B)
    lo = min(h_D, hi)
    value = min(max(raw, lo), hi)
    note = ""
    if value != raw:
        note = f", clipped to [{lo:.4g}, {hi:.4g}] m (h_D .. min(h_C, L_B/2))"
    w = f" x L_B/({LB_REF_OVER_HC:.3g} h_C) = {widen:.3g}" if widen > 1 else ""
    return Choice("h_B", value, True, f"sqrt(h_D h_C) = {base:.4g} m{w}{note} (paper 4.2.5: h_B = 2-3 h_D for "
                                      f"L_B = 2 mm, 9 h_D for 6 mm; h_D = mean radius {h_D:.4g} m, h_C = {h_C:.4g} m)")


def resolve(h_B: float | None, L_B: float | None, l: float | None, *, h_C: float, h_D: float) -> dict[str, Choice]:
    """Resolve the ``None`` (``"auto"``) ones among h_B, L_B, l (m) by the rules; given values are kept.

    L_B is resolved first (from h_C, h_D and a given h_B), then h_B from it, then l = h_B.
    """
    out: dict[str, Choice] = {}
    if L_B is None:
        out["L_B"] = bridging_width(h_C, h_D, h_B)
    else:
        out["L_B"] = Choice("L_B", float(L_B), False, "given")
    if h_B is None:
        out["h_B"] = mediator_spacing(h_C, h_D, out["L_B"].value)
    else:
        out["h_B"] = Choice("h_B", float(h_B), False, "given")
    if l is None:
        out["l"] = Choice("l", out["h_B"].value, True, "l = h_B (paper 4.2.1, Table 5: l_opt ~ h_B for a coarse "
                                                       "mediator; 230 um for h_B = 320 um)")
    else:
        out["l"] = Choice("l", float(l), False, "given")
    return out
