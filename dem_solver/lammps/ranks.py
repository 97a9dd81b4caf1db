"""The LAMMPS engine on several MPI ranks (``dem.ranks = N``): rank 0 is the ``dem`` process, the others follow.

Rank 0 runs the participant loop (:func:`common.runtime.participant.run_solver`: Zenoh, the
results file) around a :class:`~dem_solver.lammps.engine.LammpsBeam` whose every call broadcasts
its name first; the other ranks build the same engine and wait in :func:`follow`, so that all ranks
enter LAMMPS's collectives together. Bridge velocities are gathered to rank 0 and the coupling
acceleration broadcast from it; each rank applies its own rows.

``bdcouple dem`` with ``dem.ranks = N`` not started under MPI starts itself again under the
environment's ``mpiexec -n N`` (:func:`spawn`; the MPICH of the lammps wheel brings one) and waits
for it. Across hosts, start it under your own launcher instead, the same way on every host:

    mpiexec -n 8 -hosts a,b python -m dem_solver.lammps.ranks --scene run/scene.toml \\
        --run-id ID --out run --connect tcp/<interface host>:<port>

(the scene file and the output folder where rank 0 runs; the packing cache on every host). The
transport options are ``bdcouple dem``'s (``--mode``, ``--tls``, ``--[no-]tls-mutual``,
``--password-file``, defaulting to the scene's ``transport``), and so is ``--resume-step``; only rank
0 reads them (the certificates and password files are needed on its host alone). :func:`spawn` passes
each of its own on explicitly.
"""
from __future__ import annotations

import argparse
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

#: environment variables an MPI launcher sets for its processes (MPICH/Hydra, Open MPI, Slurm's PMI)
MPI_ENV = ("PMI_RANK", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "PMIX_RANK")


def under_mpi() -> bool:
    """True if this process was started by an MPI launcher."""
    return any(v in os.environ for v in MPI_ENV)


def follow(engine) -> None:
    """A rank > 0: run each call rank 0 broadcasts (``start``, ``predict``, ``correct``, ``pull``, ``save``,
    ``load``) until ``stop``."""
    comm = engine.comm
    while True:
        op, arg = comm.bcast(None, root=0)
        if op == "stop":
            break
        getattr(engine, "_do_" + op)(arg)
    engine.comm = None  # rank 0 has gone: close this rank's LAMMPS without another broadcast
    engine.close()


def mpiexec() -> str:
    """The MPI launcher: the one beside this Python (the mpich wheel's), else the PATH's."""
    here = Path(sys.executable).parent / "mpiexec"
    found = str(here) if here.exists() else shutil.which("mpiexec")
    if not found:
        raise FileNotFoundError("dem.ranks > 1 needs mpiexec (pip install -e '.[lammps]' brings MPICH's)")
    return found


def rank_argv(args, scene_path: str) -> list[str]:
    """``python -m dem_solver.lammps.ranks ...`` for the process ``args`` describes, its scene in ``scene_path``:
    the run id, folder, endpoints, the restart step and every transport option (:func:`transport_argv`)."""
    from common.transport.links import resolve_options

    cmd = [sys.executable, "-m", "dem_solver.lammps.ranks", "--scene", scene_path, "--run-id", args.run_id,
           "--out", str(args.out_dir)]
    cmd += [a for ep in args.listen for a in ("--listen", ep)] + [a for ep in args.connect for a in ("--connect", ep)]
    cmd += transport_argv(args.transport if args.transport is not None else resolve_options(args.scene.transport))
    if args.resume_step is not None:
        cmd += ["--resume-step", str(int(args.resume_step))]
    return cmd


def transport_argv(opts: dict) -> list[str]:
    """The flags that give a rank the links the options ``opts`` (:func:`common.transport.links.resolve_options`)
    make, each one explicit, so that the rank does not fall back to the scene's ``transport`` where the parent
    process was told otherwise (``bdcouple run`` starts its processes with ``--mode peer --tls "" ...``)."""
    return ["--mode", str(opts["mode"]), "--tls", str(opts["tls"]), "--password-file", str(opts["password_file"]),
            "--tls-mutual" if opts["tls_mutual"] else "--no-tls-mutual"]


def spawn(args, ranks: int) -> None:
    """Run this ``dem`` process on ``ranks`` MPI ranks: ``mpiexec -n ranks python -m dem_solver.lammps.ranks``
    with the resolved scene; wait, stop it on an exception (SIGTERM from the launcher), raise on failure."""
    fd, scene_path = tempfile.mkstemp(prefix="bdcouple-dem-", suffix=".toml")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(args.scene.text)
    cmd = [mpiexec(), "-n", str(ranks)] + rank_argv(args, scene_path)
    log.info("dem: %d ranks: %s", ranks, " ".join(cmd))
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
    try:
        code = proc.wait()
    except BaseException:
        proc.send_signal(signal.SIGTERM)  # mpiexec passes it on to the ranks
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        raise
    finally:
        os.unlink(scene_path)
    if code != 0:
        raise SystemExit(code)


def run_ranks(args) -> None:
    """Under MPI: rank 0 the participant loop, the others :func:`follow`."""
    from mpi4py import MPI

    from common.runtime.participant import run_solver
    from dem_solver.beam3d import build_beam
    from dem_solver.lammps.engine import LammpsBeam

    comm = MPI.COMM_WORLD
    rank = comm.Get_rank()
    if rank != 0:
        comm.Barrier()  # rank 0 packs first (a cold packing goes to the cache, the others load it)
        engine = LammpsBeam(build_beam(args.scene), comm=comm)
        follow(engine)
        return
    built = []

    def build():
        beam = build_beam(args.scene)
        comm.Barrier()
        built.append(LammpsBeam(beam, comm=comm))
        return built[-1]

    try:
        _configure_links(args)
        run_solver(build, args.scene, args.run_id, args.out_dir, listen=args.listen, connect=args.connect, role="dem",
                   resume_step=args.resume_step)
    except BaseException as exc:
        # the others may wait at the barrier or inside a collective: end them all (the results file is closed),
        # with this process's exit code (a peer's death is 4, which tells the launcher who failed first)
        log.exception("dem rank 0 failed; aborting the %d ranks", comm.Get_size())
        comm.Abort(exit_code(exc))
        raise
    for engine in built:
        engine.close()  # releases the others


def _configure_links(args) -> None:
    """Rank 0's Zenoh links from the process's transport options (the scene's when it has none); the other
    ranks open no session and need neither the certificates nor the password file on their hosts."""
    from common.transport import links

    t = args.scene.transport
    opts = args.transport if args.transport is not None else links.resolve_options(t)
    links.configure(links.from_options("dem", connect_timeout=t.handshake_timeout, **opts))


def exit_code(exc: BaseException) -> int:
    """The exit code ``bdcouple dem`` would end with for ``exc`` (common.cli.main's conventions)."""
    if isinstance(exc, SystemExit):
        return exc.code if isinstance(exc.code, int) and exc.code > 0 else 1
    code = getattr(exc, "exit_code", None)
    return code if isinstance(code, int) and code > 0 else 1


def _exit_on_sigterm(signum, frame):  # files are closed on the way out
    raise SystemExit(128 + signum)


def parser() -> argparse.ArgumentParser:
    """The ranks' command line: ``bdcouple dem``'s (the transport options default to the scene's, as there)."""
    p = argparse.ArgumentParser(prog="python -m dem_solver.lammps.ranks")
    p.add_argument("--scene", required=True)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--run-id", required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--resume-step", type=int, default=None)
    p.add_argument("--mode", choices=["peer", "client"], default=None)
    p.add_argument("--tls", default=None, metavar="DIR")
    p.add_argument("--tls-mutual", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--password-file", default=None, metavar="FILE")
    return p


def participant_args(a: argparse.Namespace):
    """The :class:`~common.runtime.participant.ParticipantArgs` of a parsed command line (the scene loaded)."""
    from common.io.scene import load_scene
    from common.runtime.participant import ParticipantArgs
    from common.transport.links import resolve_options

    scene = load_scene(a.scene, a.overrides)
    return ParticipantArgs(scene, a.run_id, a.out, a.listen, a.connect, resume_step=a.resume_step,
                           transport=resolve_options(scene.transport, a.mode, a.tls, a.tls_mutual, a.password_file))


def main(argv: list[str] | None = None) -> int:
    """``python -m dem_solver.lammps.ranks --scene F --run-id ID --out DIR [--listen EP] [--connect EP]
    [--resume-step N] [--mode M] [--tls DIR] [--[no-]tls-mutual] [--password-file F]`` under MPI."""
    a = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s [dem] %(name)s: %(message)s")
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    args = participant_args(a)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    run_ranks(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
