"""What every engine's ``sample()`` returns: the keys the participant loop's Recorder writes."""
from __future__ import annotations

import numpy as np


def energy_sample(t: float, step: int, kinetic: float, internal: float, external_work: float, overlap: float,
                  cp_velocity: np.ndarray, cp_displacement: np.ndarray) -> dict:
    """The keys every engine's ``sample()`` carries (J, m/s, m): energies split into the pure part and
    the bridging-zone part (``overlap``), and the check points' mean axial velocity and displacement."""
    return {"time": t, "step": step, "energy/kinetic": float(kinetic), "energy/internal": float(internal),
            "energy/external_work": external_work, "energy/pure": float(kinetic + internal - overlap),
            "energy/overlap": float(overlap), "checkpoints/velocity": cp_velocity,
            "checkpoints/displacement": cp_displacement}
