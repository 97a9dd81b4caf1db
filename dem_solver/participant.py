"""``bdcouple dem``: the DEM process.

``dem.engine`` other than ``builtin`` hands the process over to the ``dem.<engine>`` entry point of
``bdcouple.participants`` (e.g. ``dem.lammps``), so that another code takes the ``dem`` place under
the same wire role (docs/adapters.md)."""
from __future__ import annotations

from common.errors import SceneError
from common.runtime.participant import ParticipantArgs, run_solver


def build_engine(scene):
    """The DEM engine for a scene."""
    if scene.dim == 1:
        from dem_solver.chain1d import build_chain
        return build_chain(scene)
    if scene.dim == 3:
        if scene.dem.engine == "lammps":
            from dem_solver.lammps.engine import build_lammps_beam
            return build_lammps_beam(scene)
        from dem_solver.beam3d import build_beam
        return build_beam(scene, progress=False)
    raise SceneError("dim", scene.dim, "1 or 3")


def engine_entry(name: str):
    """The participant entry point of the ``dem`` engine ``name`` (``dem.<name>`` in bdcouple.participants)."""
    from common.plugins import registered

    found = registered("bdcouple.participants").get(f"dem.{name}")
    if found is None:
        raise SceneError("dem.engine", name, f"an engine with a 'dem.{name}' entry point in bdcouple.participants")
    return found.load()


def main(args: ParticipantArgs) -> None:
    if args.scene.dim == 3 and args.scene.dem.engine != "builtin":
        return engine_entry(args.scene.dem.engine)(args)
    run_solver(lambda: build_engine(args.scene), args.scene, args.run_id, args.out_dir, listen=args.listen,
               connect=args.connect, resume_step=args.resume_step, role="dem")
