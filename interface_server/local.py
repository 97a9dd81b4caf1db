"""The same coupled step as the three processes, in one process with no messaging.

For tests of the physics without Zenoh, and as the in-process reference the
transport benchmark compares against. The engines and the interface step
(:class:`interface_server.step.InterfaceStep`) are the ones the processes use;
only the messages are replaced by function calls, and nothing here imports the
messaging (zenoh) or the results files (h5py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.engine import Coupled
from common.errors import SceneError
from common.io.scene import Scene
from common.numerics.timestep import choose_dt, n_steps_for
from common.runtime.blowup import BlowUpWatch
from interface_server.coupling import Coupler, SideData
from interface_server.coupling3d import Coupler3D
from interface_server.step import InterfaceStep


@dataclass
class LocalRun:
    """Histories of an in-process run: one row per step (index 0 = initial state)."""

    dt: float
    n_steps: int
    coupler: Coupler | Coupler3D | None
    samples: dict = field(default_factory=dict)  # role -> list of sample dicts
    residual: list = field(default_factory=list)  # max |constraint residual| after correction, m/s

    def series(self, role: str, key: str) -> np.ndarray:
        return np.array([s[key] for s in self.samples[role]])

    def total_energy(self) -> np.ndarray:
        """Sum over models of kinetic + internal - external work, J, per sample."""
        tot = 0.0
        for role in self.samples:
            tot = tot + self.series(role, "energy/kinetic") + self.series(role, "energy/internal") \
                - self.series(role, "energy/external_work")
        return tot


def run_local(scene: Scene, engines: dict[str, Coupled], n_steps: int | None = None,
              record_every: int = 1) -> LocalRun:
    """Run ``engines`` ({"dem": ..., "cnem": ...}, or one of them for a reference run) for the scene,
    sampling every ``record_every`` steps and the last (the residual after correction: every step)."""
    coupled = scene.model == "coupled"
    dt = choose_dt(scene, min(e.critical_dt() for e in engines.values()))
    n = n_steps if n_steps is not None else n_steps_for(scene, dt)
    step = None
    if coupled:   # the interface process refuses the same A
        step = InterfaceStep(scene, {r: SideData.from_message(r, e.bridge_description()) for r, e in engines.items()},
                             dt)
    for e in engines.values():
        e.start(dt)
    run = LocalRun(dt, n, step.coupler if step else None, {r: [e.sample()] for r, e in engines.items()})
    # blow-up detection as in the processes: the coupled run's scale covers energy passed across
    watch = {r: BlowUpWatch(r, sum(e.energy_scale() for e in engines.values())) for r in engines}
    for k in range(1, n + 1):
        record = k % record_every == 0 or k == n
        v = {r: e.predict(record) for r, e in engines.items()}
        if coupled:
            res = step(v)
            engines["cnem"].correct(res.g["cnem"])
            engines["dem"].correct(res.g["dem"])
            run.residual.append(res.residual)
        else:
            for e in engines.values():
                e.correct(None)
        if record:
            for r, e in engines.items():
                run.samples[r].append(e.sample())
                watch[r](run.samples[r][-1], k)
    return run


def steps_for_distance(scene: Scene, distance: float, dt: float) -> int:
    """Steps for a wave at the bar speed to travel ``distance`` (m)."""
    return int(math.ceil(distance / scene.material.bar_speed / dt))


def build_engines(scene: Scene, progress: bool = False) -> dict:
    """The scene's engines as the processes build them: {"dem": ..., "cnem": ...} for a coupled scene,
    one of them for a reference run (1D: the chain and the bar; 3D: the CNEM with the scene's
    stabilisation and mass)."""
    if scene.dim == 1:   # the chain and the bar
        from cnem_solver.bar1d import build_bar
        from dem_solver.chain1d import build_chain

        return ({"dem": build_chain(scene)} if scene.model != "cnem" else {}) | \
            ({"cnem": build_bar(scene)} if scene.model != "dem" else {})
    from cnem_solver.beam3d import build_beam as build_cnem3d
    from dem_solver.beam3d import build_beam as build_dem3d

    if scene.dim != 3:
        raise SceneError("dim", scene.dim, "1 or 3")
    engines = {}
    if scene.model in ("dem", "coupled"):
        if scene.dem.engine == "lammps":   # the process's choice (dem_solver.participant.build_engine)
            from dem_solver.lammps.engine import build_lammps_beam

            engines["dem"] = build_lammps_beam(scene, progress=progress)
        else:
            engines["dem"] = build_dem3d(scene, progress=progress)
    if scene.model in ("cnem", "coupled"):
        engines["cnem"] = build_cnem3d(scene, stabilisation=scene.cnem.stabilisation, mass=scene.cnem.mass)
    return engines
