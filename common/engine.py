"""The engine contract: what a solver must do to be coupled, and what it offers to be recorded.

Two separate Protocols, so that an external code (an adapter around another DEM) implements
the coupling first and the recording as far as it can:

* :class:`Coupled` - the step of docs/physics.md section 3.4 and the handshake's ``hello``
  (docs/protocol.md). The participant loop calls, in order: ``bridge_description()`` and
  ``energy_scale()`` once (coupled runs), ``critical_dt()`` (uncoupled runs), ``start(dt)`` once,
  then every step ``predict(record)`` -> v* of the bridge dofs, and ``correct(g)`` with the
  interface's coupling acceleration (None in an uncoupled run).
* :class:`SplitStep` - optional: ``predict_rest()`` finishes the part of the step the published
  velocities do not depend on, while the interface solves; ``correct`` must run it if the loop
  did not. The loop tests for it with ``isinstance(engine, SplitStep)``.
* :class:`Restartable` - optional: ``save_state()`` -> the engine's whole state at the end of a step
  (arrays, numbers, nested dicts), ``load_state(state)`` puts it back after ``start(dt)`` on an engine
  built from the same scene, so that the following steps are bit for bit those of the run that saved
  it (checkpoint / restart, :mod:`common.runtime.checkpoint`).
* :class:`Recordable` - the results file's content: ``checkpoints``, ``sample()`` (the keys of
  :func:`common.numerics.sampling.energy_sample` plus any of the engine's own), ``fields()``,
  ``field_positions()``; :class:`RecordsStatics` optionally adds fixed datasets (``statics()``).

What an engine receives: its builder's arguments (the built-in engines are built from the scene
and, for now, keep it for their loads and weights), ``dt`` in ``start``, ``record`` in ``predict``
(True when the caller will sample this step: an engine may compute its energies in the force
pass then and must not decide that from the scene itself), and ``g`` in ``correct``. Units SI;
vectors are (nb, dim) arrays in the order of ``bridge_description()["ids"]``.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Coupled(Protocol):
    """What an engine must do to take part in a coupled (or a reference) run."""

    role: str  # "dem" or "cnem"

    @property
    def n_dofs(self) -> int: ...  # information for the hello

    def critical_dt(self) -> float:
        """The critical time step of the (weighted) model, s."""

    def energy_scale(self) -> float:
        """The energy the model can be expected to hold, J (the blow-up watch's reference)."""

    def bridge_description(self) -> dict:
        """ids (nb,) int64, positions (nb, dim) m, weighted masses (nb,) kg, dt_crit s, spacing m."""

    def start(self, dt: float) -> None:
        """Fix the time step, s, before the first step."""

    def predict(self, record: bool = False) -> np.ndarray:
        """Steps 1-3: advance to x_{n+1}, return v* of the bridge dofs (nb, dim) m/s (uncoupled:
        the engine's velocities). ``record``: the caller samples this step."""

    def correct(self, g: np.ndarray | None) -> None:
        """Step 5: v = v* + dt/2 g on the bridge dofs, g (nb, dim) m/s^2 kept for the next half
        step; None in an uncoupled run."""


@runtime_checkable
class SplitStep(Protocol):
    """Optional: the part of the step the published v* does not depend on, run while the interface solves."""

    def predict_rest(self) -> None: ...


@runtime_checkable
class Restartable(Protocol):
    """Optional: the state a checkpoint holds (positions, velocities, the half-step quantities, the
    step counter and time, and anything history-dependent), saved after ``correct`` and restored
    after ``start``."""

    def save_state(self) -> dict: ...

    def load_state(self, state: dict) -> None: ...


@runtime_checkable
class Recordable(Protocol):
    """What an engine offers to its results file."""

    checkpoints: list  # (name, where, x): where is the engine's own (an index or a mask), x in m

    def sample(self) -> dict:
        """Energies (J), check-point and free-end responses at the current step (a results-file row)."""

    def fields(self) -> dict:
        """A field snapshot: ``fields/time`` and arrays per entry of ``field_positions()``."""

    def field_positions(self) -> np.ndarray:
        """Reference positions of the field values, m."""


@runtime_checkable
class RecordsStatics(Protocol):
    """Optional: fixed datasets written once to the results file (e.g. the bonds' midpoints)."""

    def statics(self) -> dict: ...


@runtime_checkable
class Engine(Coupled, Recordable, Protocol):
    """A solver the participant loop runs: coupled and recorded."""
