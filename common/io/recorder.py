"""A solver's results file: the engine's samples at the scene's intervals (docs/results-format.md)."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from common.engine import Recordable, RecordsStatics
from common.io.results import ResultFile
from common.io.scene import Scene


class Recorder:
    """Writes a :class:`~common.engine.Recordable` engine's samples to its results file.

    ``due(n)`` says whether step n is recorded (every ``outputs.interval`` steps and the last), so
    that the loop can tell the engine before the step (``predict(record)``). ``resume`` (a checkpoint's
    ``step`` and ``rows``): continue the file of an interrupted run instead of creating it. ``watch(sample, n)``,
    if given, sees every sample before it is written and may raise (the blow-up watch): the file is
    flushed first, and the offending sample is not written.
    """

    def __init__(self, path: Path, engine: Recordable, scene: Scene, run_id: str, dt: float, n_steps: int,
                 extra: dict, watch: Callable[[dict, int], None] | None = None, resume: dict | None = None):
        self.engine, self.scene = engine, scene
        self.n_steps = n_steps
        self.interval = scene.outputs.interval
        self.field_interval = scene.outputs.field_interval
        self.watch = watch
        if resume is not None:  # a resumed run: the file continues from its rows at the checkpoint
            self.file = ResultFile.reopen(path, engine.role, resume["rows"],
                                          {"resumed_from_step": int(resume["step"]), **extra})
            return
        attrs = {"role": engine.role, "run_id": run_id, "dt": dt, "n_steps": n_steps, "model": scene.model,
                 "dim": scene.dim, "scene": scene.text, **extra}
        self.file = ResultFile(path, engine.role, attrs)
        first = engine.sample()
        names = [c[0] for c in engine.checkpoints]
        self.file.static("checkpoints/names", names)
        self.file.static("checkpoints/position", np.array([c[2] for c in engine.checkpoints], dtype=float))
        for key, value in first.items():
            self.file.series(key, np.shape(value), "i8" if key == "step" else "f8")
        fields = engine.fields()
        self.file.static("fields/x", np.asarray(engine.field_positions(), dtype=float))
        if isinstance(engine, RecordsStatics):  # fixed datasets an engine adds (fracture)
            for key, value in engine.statics().items():
                self.file.static(key, np.asarray(value))
        for key, value in fields.items():
            self.file.series(key, np.shape(value))
        self.file.start()
        self._write(first, fields)

    def due(self, n: int) -> bool:
        """Whether step n is recorded."""
        return n % self.interval == 0 or n == self.n_steps

    def _write(self, sample: dict, fields: dict | None) -> None:
        for k, v in sample.items():
            self.file.append(k, v)
        if fields is not None:
            for k, v in fields.items():
                self.file.append(k, v)

    def record(self, n: int) -> None:
        """Record step n if it is due; the watch may raise (SolverError on NaN or energy growth)."""
        if not self.due(n):
            return
        s = self.engine.sample()
        if self.watch is not None:
            try:
                self.watch(s, n)
            except Exception:
                self.file.flush()
                raise
        last = n == self.n_steps
        self._write(s, self.engine.fields() if (n % self.field_interval == 0 or last) else None)

    def close(self, status: str, **attrs) -> None:
        self.file.close({"status": status, **attrs})
