"""``bdcouple interface``: the interface process.

Waits for both solvers' hello, builds the mediator space and the coupling
operators, factorises A, fixes dt, answers setup; then every step receives
both predicted velocity sets, solves the Lagrange system and returns the
corrections; finally sends stop. Any failure sends stop(error) to the
solvers that are still there.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from common.io.results import ResultFile
from common.numerics.timestep import choose_dt, n_steps_for
from common.runtime.checkpoint import Checkpointer, load_for_resume
from common.runtime.participant import GUARD, PROGRESS_PERIOD, HandshakeWait, ParticipantArgs, StepClock, Stopped
from common.transport import protocol as P
from common.transport.affinity import place
from common.transport.auth import run_key_from_environment
from common.transport.session import Transport
from interface_server.coupling import SideData
from interface_server.step import COND_LIMIT, InterfaceStep, build_coupler, check_conditioning  # noqa: F401

log = logging.getLogger(__name__)


def _collect_hellos(tr: Transport, settings) -> dict[str, dict]:
    """Both solvers' hellos: a solver that has not shown up within ``handshake_timeout`` is an error;
    one whose token is present (building its model) is waited for up to ``setup_timeout``."""
    hellos: dict[str, dict] = {}
    wait = HandshakeWait(settings)
    while len(hellos) < 2:
        for role in P.SOLVER_ROLES:
            if role in hellos:
                continue
            msg = tr.poll(P.to_interface(role))
            if msg is not None:
                hellos[role] = P.expect(msg, ("hello",), role, run_id=tr.run_id)  # its role and run id too
                log.info("hello from %s: %d bridge dofs", role, len(hellos[role]["bridge"]["ids"]))
        tr.check()
        missing = [r for r in P.SOLVER_ROLES if r not in hellos]
        if missing:
            wait.check(tr, missing, P.to_interface(missing[0]), "hello")
        time.sleep(0.005)
    return hellos


def _linger_until_solvers_leave(tr: Transport, timeout: float) -> None:
    """Keep the session open until both solvers have left (or ``timeout`` s).

    Closing right after the stop messages could drop them in flight, and a
    solver still finishing its last step would then see the interface's
    token vanish before its stop arrives and report a death that was not one.
    """
    deadline = time.monotonic() + timeout
    while set(P.SOLVER_ROLES) & tr.alive() and time.monotonic() < deadline:
        time.sleep(0.01)


def main(args: ParticipantArgs) -> None:
    scene = args.scene
    t_wall = time.perf_counter()
    out = None
    ckpt = None
    resume_step = getattr(args, "resume_step", None)
    with Transport(args.run_id, "interface", listen=args.listen, connect=args.connect,
                   timeout=scene.transport.timeout, key=run_key_from_environment()) as tr:
        try:
            for role in P.SOLVER_ROLES:
                tr.subscribe(P.to_interface(role))
            tr.watch(list(P.SOLVER_ROLES))
            hellos = _collect_hellos(tr, scene.transport)
            for role in P.SOLVER_ROLES:  # before any work: an old adapter cannot be told several zones
                P.check_zones_version(scene.zones, hellos[role]["version"], role)
            sides = {r: SideData.from_message(r, hellos[r]["bridge"]) for r in P.SOLVER_ROLES}
            dt = choose_dt(scene, min(s.dt_crit for s in sides.values()))
            n_steps = n_steps_for(scene, dt)
            cp = scene.coupling
            step = InterfaceStep(scene, sides, dt)
            coupler = step.coupler
            info = {"cond_A": coupler.cond_A, "n_mediator": coupler.n_mediator,
                    "energy_scale": sum(float(hellos[r].get("energy_scale", 0.0)) for r in P.SOLVER_ROLES)}
            for role in P.SOLVER_ROLES:
                tr.publish(P.to_solver(role), P.setup_for(dt, n_steps, scene.zones, info, hellos[role]["version"], role))
            log.info("dt = %.4g s (critical: dem %.4g s, cnem %.4g s), %d steps, Cond(A) = %.4g",
                     dt, sides["dem"].dt_crit, sides["cnem"].dt_crit, n_steps, coupler.cond_A)

            placed = place("interface", scene.transport.affinity, scene.dim)
            log.info("interface: %s", placed)
            # checkpoints (common.runtime.checkpoint); a resumed run restarts after its checkpoint's step
            ckpt = Checkpointer(args.out_dir, "interface", scene, args.run_id, dt, n_steps, hold=resume_step is not None)
            first, meta = 1, None
            if resume_step is not None:
                meta, state = load_for_resume(args.out_dir, "interface", resume_step, scene, args.run_id, dt, n_steps)
                step.load_state(state)
                first = resume_step + 1
                log.info("interface: resumed from its checkpoint of step %d", resume_step)
            attrs = {
                "role": "interface", "run_id": args.run_id, "dt": dt, "n_steps": n_steps, "model": scene.model,
                "dim": scene.dim, "cond_A": coupler.cond_A, "n_mediator": coupler.n_mediator,
                "h_B": float(coupler.h_B), "l": coupler.l, "L_B": cp.L_B,
                "dt_crit_dem": sides["dem"].dt_crit, "dt_crit_cnem": sides["cnem"].dt_crit,
                "setup_s": step.setup_s, "affinity": placed, "scene": scene.text}
            if meta is not None:
                out = ResultFile.reopen(args.out_dir / "interface.h5", "interface", meta["rows"],
                                        {**attrs, "resumed_from_step": resume_step})
            else:
                out = ResultFile(args.out_dir / "interface.h5", "interface", attrs)
                out.static("mediator/x", coupler.x_B)
                for name in ("time", "residual", "residual_before", "lambda_norm"):
                    out.series(name)
                out.series("step", (), "i8")
                out.series("multipliers/time")
                out.series("multipliers/lambda", (coupler.n_mediator,) if scene.dim == 1 else (coupler.n_mediator, 3))
                out.start()

            shapes = step.shapes
            last_progress = 0.0
            seen_repeat_hello = set()
            clock = StepClock(("wait", "solve", "publish", "output") + (("checkpoint",) if ckpt.enabled else ()))
            for n in range(first, n_steps + 1):
                clock.lap()
                v = {}
                for role in P.SOLVER_ROLES:
                    msg = tr.recv(P.to_interface(role))
                    while msg.get("kind") == "hello":  # a repeated hello sent before our setup arrived
                        P.validate(msg, role, run_id=tr.run_id)  # never a forged one silently
                        seen_repeat_hello.add(role)
                        msg = tr.recv(P.to_interface(role))
                    msg = P.expect(msg, ("step",), role)
                    v[role] = P.check_vector(msg, "v", n, shapes[role], role)
                clock.lap("wait")
                recorded = n % scene.outputs.interval == 0 or n == n_steps  # the residual after, only then
                res = step(v, residual=recorded)
                clock.lap("solve")
                # the DEM first: it is the slower solver, waiting on the critical path
                tr.publish(P.to_solver("dem"), P.corr(n, res.g["dem"]))
                tr.publish(P.to_solver("cnem"), P.corr(n, res.g["cnem"]))
                clock.lap("publish")
                t = n * dt
                if recorded:
                    with out.row():  # every series of the record, or none (a stop in between)
                        out.append("time", t)
                        out.append("step", n)
                        out.append("residual", res.residual)
                        out.append("residual_before", res.residual_before)
                        out.append("lambda_norm", float(np.linalg.norm(res.lam)))
                if n % scene.outputs.field_interval == 0 or n == n_steps:
                    with out.row():
                        out.append("multipliers/time", t)
                        out.append("multipliers/lambda", res.lam)
                clock.lap("output")
                if ckpt.due(n):  # the rows it names on disk first
                    out.flush()
                    ckpt.save(n, step.save_state(), out.row_counts(), t)
                    clock.lap("checkpoint")
                now = time.perf_counter()
                if now - last_progress > PROGRESS_PERIOD or n == n_steps:
                    tr.publish(P.PROGRESS, P.progress("interface", n, n_steps, t))
                    last_progress = now
            for role in P.SOLVER_ROLES:
                tr.publish(P.to_solver(role), P.stop("ok"))
            with GUARD.shield():
                out.close({"status": "ok", "wall_time_s": time.perf_counter() - t_wall, "dropped_messages": tr.dropped,
                           "signing_s": tr.signing_s,
                           **clock.attrs(n_steps - first + 1), **ckpt.attrs()})
            _linger_until_solvers_leave(tr, scene.transport.timeout)
        except BaseException as exc:
            with GUARD.shield(raise_after=False):  # a second signal must not cut this short
                reason = f"{type(exc).__name__}: {exc}"
                if isinstance(exc, Stopped):
                    log.error("interface: %s", exc)
                for role in P.SOLVER_ROLES:
                    try:
                        tr.publish(P.to_solver(role), P.stop("error", reason))
                    except Exception:  # the link may be gone already
                        pass
                if out is not None:
                    out.close({"status": "error", "error": reason, "wall_time_s": time.perf_counter() - t_wall,
                               "dropped_messages": tr.dropped})
            raise
        finally:
            if ckpt is not None:
                ckpt.close()
