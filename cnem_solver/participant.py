"""``bdcouple cnem``: the CNEM process."""
from __future__ import annotations

from common.errors import SceneError
from common.runtime.participant import ParticipantArgs, run_solver


def build_engine(scene):
    """The CNEM engine for a scene."""
    if scene.dim == 1:
        from cnem_solver.bar1d import build_bar
        return build_bar(scene)
    if scene.dim == 3:
        from cnem_solver.beam3d import build_beam
        return build_beam(scene, stabilisation=scene.cnem.stabilisation, mass=scene.cnem.mass)
    raise SceneError("dim", scene.dim, "1 or 3")


def main(args: ParticipantArgs) -> None:
    run_solver(lambda: build_engine(args.scene), args.scene, args.run_id, args.out_dir, listen=args.listen,
               connect=args.connect, resume_step=args.resume_step, role="cnem")
