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
    b0, b1 = zone
    x = np.asarray(x, dtype=float)
    s = (x - b0) / (b1 - b0)
    if snap > 0:
        s = np.where(np.abs(x - b0) < snap, 0.0, np.where(np.abs(x - b1) < snap, 1.0, s))
    if role == "cnem":
        return continuum_weight(np.minimum(s, 1.0), kind, eps, alpha0)
    if role == "dem":
        return discrete_weight(np.maximum(s, 0.0), kind, eps, alpha0)
    raise ValueError(f"side_weight: role dem or cnem, not {role!r}")
