"""The bdcouple coupling protocol, version 1 (the spec is docs/protocol.md).

Key expressions are ``bdcouple/<run_id>/<topic>``:

- ``alive/<role>``         liveliness token of each participant
- ``to_interface/<role>``  solver -> interface: hello, step, error
- ``to_solver/<role>``     interface -> solver: setup, corr, stop
- ``progress``             the leading process -> launcher: step counter; any process -> launcher:
                           a long set-up stage (``setup_progress``: a cold packing)

This module builds and checks the messages; it does not send anything.
"""
from __future__ import annotations

import numpy as np

from common.errors import ParticipantDied, ProtocolError

PROTOCOL_VERSION = 1
SOLVER_ROLES = ("dem", "cnem")
ROLES = SOLVER_ROLES + ("interface",)


def to_interface(role: str) -> str:
    return f"to_interface/{role}"


def to_solver(role: str) -> str:
    return f"to_solver/{role}"


PROGRESS = "progress"


# ---------------------------------------------------------------- solver -> interface
def hello(role: str, run_id: str, bridge: dict, n_dofs: int, dim: int, energy_scale: float = 0.0) -> dict:
    """Handshake: protocol version, role, run id and the bridging-zone description.

    ``bridge`` holds ``ids`` (nb,) int64, ``positions`` (nb, dim) float64 m,
    ``masses`` (nb,) float64 kg (weighted), ``dt_crit`` float s. ``energy_scale`` (J) is
    the energy the model can be expected to hold (for blow-up detection).
    """
    return {"kind": "hello", "version": PROTOCOL_VERSION, "role": role, "run_id": run_id,
            "n_dofs": int(n_dofs), "dim": int(dim), "energy_scale": float(energy_scale), "bridge": bridge}


def step(n: int, v: np.ndarray) -> dict:
    """Step n (1-based): predicted velocities v* of the bridge dofs, (nb, dim) float64 m/s."""
    return {"kind": "step", "n": int(n), "v": np.ascontiguousarray(v, dtype=np.float64)}


def error(reason: str) -> dict:
    """A participant gives up; the reason is shown to the user."""
    return {"kind": "error", "reason": str(reason)}


# ---------------------------------------------------------------- interface -> solver
def setup(dt: float, n_steps: int, zone: tuple[float, float], info: dict | None = None) -> dict:
    """Handshake answer: the agreed time step (s), the step count and the bridging zone (m)."""
    return {"kind": "setup", "version": PROTOCOL_VERSION, "dt": float(dt), "n_steps": int(n_steps),
            "zone": [float(zone[0]), float(zone[1])], "info": info or {}}


def corr(n: int, g: np.ndarray) -> dict:
    """Step n: coupling accelerations of the bridge dofs, (nb, dim) float64 m/s^2."""
    return {"kind": "corr", "n": int(n), "g": np.ascontiguousarray(g, dtype=np.float64)}


def stop(status: str, reason: str = "") -> dict:
    """End of run: ``status`` is ``ok`` (normal end) or ``error`` (with a reason)."""
    return {"kind": "stop", "status": status, "reason": reason}


def progress(role: str, n: int, n_steps: int, t: float) -> dict:
    return {"kind": "progress", "role": role, "n": int(n), "n_steps": int(n_steps), "t": float(t)}


def setup_progress(role: str, stage: str, fraction: float) -> dict:
    """A set-up stage of ``role`` (``packing 13845 spheres``) is ``fraction`` (0..1) done."""
    return {"kind": "setup_progress", "role": role, "stage": str(stage), "fraction": float(fraction)}


# ---------------------------------------------------------------- checks
def expect(msg: dict, kinds: tuple[str, ...], sender: str) -> dict:
    """Return ``msg`` if its kind is one of ``kinds``; an ``error`` message raises ParticipantDied(sender)."""
    kind = msg.get("kind")
    if kind == "error":
        raise ParticipantDied(sender, msg.get("reason", "error"))
    if kind == "stop" and "stop" not in kinds:
        if msg.get("status") == "error":
            raise ParticipantDied(sender, msg.get("reason", "stopped with an error"))
        raise ProtocolError(f"{sender} stopped the run early: {msg.get('reason', '')}")
    if kind not in kinds:
        raise ProtocolError(f"expected {'/'.join(kinds)} from {sender}, got {kind!r}")
    if kind in ("hello", "setup") and msg.get("version") != PROTOCOL_VERSION:
        raise ProtocolError(f"{sender} speaks protocol version {msg.get('version')!r}, this build speaks "
                            f"{PROTOCOL_VERSION}")
    return msg


def check_vector(msg: dict, key: str, n: int, shape: tuple[int, int], sender: str) -> np.ndarray:
    """The array ``msg[key]`` of step ``n`` with the expected shape and finite values."""
    if msg.get("n") != n:
        raise ProtocolError(f"{sender} sent step {msg.get('n')!r}, expected {n}")
    a = msg.get(key)
    if not isinstance(a, np.ndarray) or a.shape != shape:
        raise ProtocolError(f"{sender} sent '{key}' of shape {getattr(a, 'shape', None)}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ParticipantDied(sender, f"non-finite '{key}' at step {n} (the solver blew up)")
    return a
