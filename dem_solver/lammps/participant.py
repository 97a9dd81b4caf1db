"""``bdcouple dem`` with ``dem.engine = "lammps"``: the LAMMPS engine in the participant loop.

Registered as the ``dem.lammps`` entry point of ``bdcouple.participants``; the ``dem`` process
(:mod:`dem_solver.participant`) hands over to it, so that the wire role stays ``dem``.
"""
from __future__ import annotations

from common.runtime.participant import ParticipantArgs, run_solver


def main(args: ParticipantArgs) -> None:
    from dem_solver.lammps.engine import build_lammps_beam
    from dem_solver.lammps.ranks import run_ranks, spawn, under_mpi

    ranks = args.scene.dem.ranks
    if ranks > 1 or under_mpi():
        return run_ranks(args) if under_mpi() else spawn(args, ranks)
    built = []

    def build():
        built.append(build_lammps_beam(args.scene))
        return built[-1]

    try:
        run_solver(build, args.scene, args.run_id, args.out_dir, listen=args.listen, connect=args.connect, role="dem",
                   resume_step=args.resume_step)
    finally:
        for engine in built:
            engine.close()
