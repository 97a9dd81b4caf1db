"""Energy-partition weights of the bridging-domain method (paper eqs. 46, 54).

The continuum weight alpha is 1 in the pure continuum part, 0 in the pure
discrete part and, across the bridging zone, a function of the normalised
coordinate s in [0, 1] (s = 0 on the continuum side of the zone):

- ``constant``: alpha = alpha0
- ``linear``:   alpha = 1 - s
- ``cubic``:    alpha = 1 - 3 s^2 + 2 s^3   (C1: zero slope at both edges)

Inside the closed zone alpha is clipped to [eps, 1 - eps] so that both
weighted mass matrices stay invertible (paper eq. 54). The discrete weight is
alpha_D = 1 - alpha. The same weight multiplies kinetic energy, internal
energy and external work (alpha = beta = gamma, paper section 4.1).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import SceneError


def continuum_weight(s: np.ndarray, kind: str, eps: float, alpha0: float = 0.5) -> np.ndarray:
    """Continuum weight alpha(s), shape of ``s``; s < 0 is pure continuum, s > 1 pure discrete.

    Parameters
    ----------
    s : array
        Normalised position across the bridging zone (0 continuum edge, 1 discrete edge).
    kind : {"constant", "linear", "cubic"}
    eps : float
        Clipping inside the zone, 0 < eps < 0.5.
    alpha0 : float
        The constant's value (``kind="constant"``).
    """
    s = np.asarray(s, dtype=float)
    inside = (s >= 0.0) & (s <= 1.0)
    sc = np.clip(s, 0.0, 1.0)
    if kind == "constant":
        a = np.full_like(sc, alpha0)
    elif kind == "linear":
        a = 1.0 - sc
    elif kind == "cubic":
        a = 1.0 - 3.0 * sc**2 + 2.0 * sc**3
    else:
        raise SceneError("coupling.weight", kind, "one of constant, linear, cubic")
    a = np.clip(a, eps, 1.0 - eps)
    return np.where(inside, a, np.where(s < 0.0, 1.0, 0.0))


def discrete_weight(s: np.ndarray, kind: str, eps: float, alpha0: float = 0.5) -> np.ndarray:
    """Discrete weight alpha_D = 1 - alpha(s)."""
    return 1.0 - continuum_weight(s, kind, eps, alpha0)


def side_weight(role: str, x: np.ndarray, zone: tuple[float, float], kind: str, eps: float,
                alpha0: float = 0.5, snap: float = 0.0) -> np.ndarray:
    """A model's weight at positions x (m) along the axis: the CNEM's alpha(s) with s clipped above at 1
    (it ends at b1), the DEM's 1 - alpha(s) with s clipped below at 0 (it starts at b0; a centre on b0
    by round-off keeps the zone's clipped value), s = (x - b0) / (b1 - b0). The law every engine
    weighs its bridge dofs by, and the interface checks a ``hello``'s ``bridge.weights`` against.
    ``snap`` (m): a position within it of a zone end is on that end (the 1D models' rule)."""
    return zones_weight(role, x, (Zone(float(zone[0]), float(zone[1]), 1),), kind, eps, alpha0, snap)


@dataclass(frozen=True)
class Zone:
    """One bridging zone [b0, b1] along x (m); ``dem_side`` +1 when the DEM lies beyond b1 (the zone
    at a DEM region's start, continuum on the left), -1 when it lies before b0 (at a region's end).
    The normalised coordinate s runs from the continuum's edge (0) to the DEM's (1)."""

    b0: float
    b1: float
    dem_side: int = 1

    def s(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return (x - self.b0) / (self.b1 - self.b0) if self.dem_side > 0 else (self.b1 - x) / (self.b1 - self.b0)

    def distance(self, x: np.ndarray) -> np.ndarray:
        """Distance of x from the zone (0 inside), m."""
        x = np.asarray(x, dtype=float)
        return np.maximum(np.maximum(self.b0 - x, x - self.b1), 0.0)

    def contains(self, x: np.ndarray, tol: float = 0.0) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return (x >= self.b0 - tol) & (x <= self.b1 + tol)

    @property
    def extent(self) -> tuple[float, float]:
        return (self.b0, self.b1)


def zones_of(dem_regions, L_B: float, length: float) -> tuple:
    """The bridging zones of DEM regions [a, b] (m) in a body [0, length]: one at each region's start inside
    the body (DEM beyond it) and one at each end inside it (DEM before it), each L_B wide, in order."""
    out = []
    for a, b in dem_regions:
        if a > 0:
            out.append(Zone(a, a + L_B, 1))
        if b < length:
            out.append(Zone(b - L_B, b, -1))
    return tuple(out)


def nearest_zone(x: np.ndarray, zones) -> np.ndarray:
    """Index of the zone nearest to each x (m), int (len(x),): the one whose law a position follows."""
    x = np.asarray(x, dtype=float)
    if len(zones) == 1:
        return np.zeros(x.shape, dtype=int)
    return np.argmin(np.stack([z.distance(x) for z in zones]), axis=0)


def zones_weight(role: str, x: np.ndarray, zones, kind: str, eps: float, alpha0: float = 0.5,
                 snap: float = 0.0) -> np.ndarray:
    """:func:`side_weight` over several zones: each position takes the law of its nearest zone (between
    two zones both laws give the same 1 or 0: a pure part), with s oriented from the continuum's edge."""
    if role not in ("cnem", "dem"):
        raise ValueError(f"zones_weight: role dem or cnem, not {role!r}")
    x = np.asarray(x, dtype=float)
    out = np.empty(x.shape)
    which = nearest_zone(x, zones)
    for k, z in enumerate(zones):
        m = which == k
        s = z.s(x[m])
        if snap > 0:
            lo, hi = (z.b0, z.b1) if z.dem_side > 0 else (z.b1, z.b0)
            s = np.where(np.abs(x[m] - lo) < snap, 0.0, np.where(np.abs(x[m] - hi) < snap, 1.0, s))
        if role == "cnem":
            out[m] = continuum_weight(np.minimum(s, 1.0), kind, eps, alpha0)
        else:
            out[m] = discrete_weight(np.maximum(s, 0.0), kind, eps, alpha0)
    return out
