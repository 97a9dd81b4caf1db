"""Distances between two time histories (a run against a reference run or a theory)."""
from __future__ import annotations

import numpy as np

from common.errors import BdcoupleError

#: Instants of the common grid both histories are resampled on (linear interpolation): fine enough
#: that the resampling changes a smooth history's norm by < 1e-4 at the run lengths of the scenes.
GRID_POINTS = 4000


def rel_l2(t: np.ndarray, y: np.ndarray, t_ref: np.ndarray, y_ref: np.ndarray) -> float:
    """||y - y_ref||_2 / ||y_ref||_2 over the common time span, both resampled on GRID_POINTS instants.

    Raises BdcoupleError when the two share no time span or the reference is identically zero.
    """
    t, y, t_ref, y_ref = (np.asarray(a, dtype=float) for a in (t, y, t_ref, y_ref))
    t0, t1 = max(t[0], t_ref[0]), min(t[-1], t_ref[-1])
    if not t1 > t0:
        raise BdcoupleError("the two histories share no time span")
    g = np.linspace(t0, t1, GRID_POINTS)
    a, b = np.interp(g, t, y), np.interp(g, t_ref, y_ref)
    nb = float(np.linalg.norm(b))
    if nb == 0:
        raise BdcoupleError("the reference history is identically zero")
    return float(np.linalg.norm(a - b) / nb)
