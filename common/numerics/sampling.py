"""What every engine's ``sample()`` returns: the keys the participant loop's Recorder writes."""
from __future__ import annotations

import math

import numpy as np


def energy_sample(t: float, step: int, kinetic: float, internal: float, external_work: float, overlap: float,
                  cp_velocity: np.ndarray, cp_displacement: np.ndarray) -> dict:
    """The keys every engine's ``sample()`` carries (J, m/s, m): energies split into the pure part and
    the bridging-zone part (``overlap``), and the check points' mean axial velocity and displacement."""
    return {"time": t, "step": step, "energy/kinetic": float(kinetic), "energy/internal": float(internal),
            "energy/external_work": external_work, "energy/pure": float(kinetic + internal - overlap),
            "energy/overlap": float(overlap), "checkpoints/velocity": cp_velocity,
            "checkpoints/displacement": cp_displacement}


def section_offsets(x: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """(k, 3) offsets (0, y, z) of points from their (w-weighted) centroid in the cross-section."""
    c = x.mean(axis=0) if w is None else (w[:, None] * x).sum(axis=0) / w.sum()
    r = x - c
    r[:, 0] = 0.0
    return r


def section_rotation(x: np.ndarray, u: np.ndarray, w: np.ndarray | None = None) -> float:
    """Least-squares rotation about x (rad) of points x (k, 3) displaced by u (k, 3): sum w (r x u)_x /
    sum w |r|^2, r the offsets from the points' centroid in the section (a translation reads 0), w the
    points' weights (None: equal); NaN when the points have no extent in the section."""
    r = section_offsets(x, w)
    ww = np.ones(len(x)) if w is None else w
    j = float(np.sum(ww * np.sum(r * r, axis=1)))
    return float((ww * np.cross(r, u)[:, 0]).sum() / j) if j > 0.0 else math.nan


#: The check points' record of the motion a transverse or torque load drives (their axial record is the
#: coupling's noise floor there): load kind -> (velocity-like key, displacement-like key).
LOAD_CHECKPOINT_KEYS = {"transverse": ("checkpoints/transverse_velocity", "checkpoints/transverse_displacement"),
                        "torque": ("checkpoints/rotation_rate", "checkpoints/rotation")}


def load_checkpoints(kind: str, x0: np.ndarray, u: np.ndarray, v: np.ndarray, slabs: list,
                     w: np.ndarray | None = None) -> dict:
    """Each check point slab's motion along the load: the (w-weighted) mean y velocity and displacement
    (m/s, m) for a transverse load, the least-squares rotation rate and rotation about x (rad/s, rad)
    for a torque; {} for the other loads (their axial record is it). ``slabs``: the masks or indices."""
    keys = LOAD_CHECKPOINT_KEYS.get(kind)
    if keys is None:
        return {}
    rate, value = np.empty(len(slabs)), np.empty(len(slabs))
    for i, s in enumerate(slabs):
        ws = None if w is None else w[s]
        if kind == "transverse":
            rate[i] = np.average(v[s, 1], weights=ws)
            value[i] = np.average(u[s, 1], weights=ws)
        else:
            rate[i] = section_rotation(x0[s], v[s], ws)
            value[i] = section_rotation(x0[s], u[s], ws)
    return {keys[0]: rate, keys[1]: value}
