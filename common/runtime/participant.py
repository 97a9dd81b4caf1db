"""The participant loop every solver process runs (initialise, loop {predict, send, receive, correct, record}, finalise).

A solver is a pure library satisfying :class:`common.engine.Engine`; this module adds the
messaging (through :mod:`common.transport.session`) and the results file
(:class:`common.io.recorder.Recorder`). With no interface (a full-DEM or full-CNEM reference
scene) the same loop runs uncoupled and the solver leads: it picks dt and publishes progress.

A stop signal (SIGTERM, SIGHUP, SIGINT) or the death of the launcher ends a process through
:func:`guard_process`: the stop is raised once, as :class:`Stopped`, and never inside the
clean-up that writes the results file's ``status`` (see :data:`GUARD`).
"""
from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import select
import signal
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from common import progress
from common.engine import Engine, SplitStep
from common.errors import TransportError, TransportTimeout
from common.io.recorder import Recorder
from common.io.scene import Scene
from common.numerics.timestep import choose_dt, n_steps_for
from common.runtime.blowup import BlowUpWatch
from common.runtime.checkpoint import Checkpointer, check_supported, load_for_resume
from common.transport import protocol as P
from common.transport.affinity import place
from common.transport import session
from common.transport.auth import run_key_from_environment
from common.transport.session import Transport

log = logging.getLogger(__name__)

#: environment variable through which the launcher gives its pid to the processes it starts
LAUNCHER_PID_ENV = "BDCOUPLE_LAUNCHER_PID"
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)
LAUNCHER_CHECK_PERIOD = 0.5  # s between two looks at the parent pid
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


class Stopped(SystemExit):
    """The process was told to stop (a signal, or its launcher died): exit code 128 + signal."""

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(128 + self.signum)

    def __str__(self) -> str:
        return f"stopped by {signal.Signals(self.signum).name}"


class StopGuard:
    """Turns the first stop signal into :class:`Stopped` in the main thread, once.

    Inside :meth:`shield` the signal is only noted: the section (closing a results file, the
    clean-up after a failure) runs to its end, and ``Stopped`` is raised after it if
    ``raise_after``. Signals after the first are ignored, so a second SIGTERM (or ctrl-C) cannot
    break the clean-up the first one started."""

    def __init__(self):
        self.raised = False
        self.pending: int | None = None
        self.depth = 0

    def handler(self, signum, frame) -> None:
        if self.raised or self.pending is not None:
            return
        if self.depth:
            self.pending = signum
            return
        self.raised = True
        raise Stopped(signum)

    @contextlib.contextmanager
    def shield(self, raise_after: bool = True):
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
        if raise_after and not self.depth and self.pending is not None and not self.raised:
            self.raised = True
            raise Stopped(self.pending)


GUARD = StopGuard()


def _set_parent_death_signal(signum: int) -> bool:
    """PR_SET_PDEATHSIG (Linux): the kernel sends ``signum`` when the parent dies, even by SIGKILL."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) == 0
    except (OSError, AttributeError):  # not Linux
        return False


def guard_process() -> None:
    """Install the stop handling of a participant process (main thread, before anything opens).

    * SIGTERM, SIGHUP and SIGINT go to :data:`GUARD`; the signal also wakes the transports'
      blocked receives (a wake-up fd read by a watcher thread), since Python runs its handlers
      only when the main thread leaves zenoh's blocking recv;
    * started by a launcher (its pid in ``BDCOUPLE_LAUNCHER_PID``): the parent-death signal is
      SIGTERM, and the watcher thread stops the process (SIGTERM to itself) if its parent is no
      longer the launcher: no process outlives its launcher, whatever killed it."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, GUARD.handler)
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    launcher_pid = int(launcher) if launcher and launcher.isdigit() else None
    if launcher_pid is not None:
        _set_parent_death_signal(signal.SIGTERM)
        if os.getppid() != launcher_pid:  # it died before the parent-death signal was set
            log.error("the launcher (pid %d) is gone: stopping", launcher_pid)
            os.kill(os.getpid(), signal.SIGTERM)
    threading.Thread(target=_watch, args=(r, launcher_pid), name="bdcouple-stop-watch", daemon=True).start()


def _watch(fd: int, launcher_pid: int | None) -> None:
    """Wake the transports on every signal; stop the process once its launcher is gone."""
    told = False
    while True:
        ready, _, _ = select.select([fd], [], [], LAUNCHER_CHECK_PERIOD)
        if ready:
            os.read(fd, 64)
            session.wake_all()
        if launcher_pid is not None and not told and os.getppid() != launcher_pid:
            told = True
            log.error("the launcher (pid %d) is gone: stopping", launcher_pid)
            os.kill(os.getpid(), signal.SIGTERM)

PROGRESS_PERIOD = 0.25  # s between progress messages
SETUP_LOG_STEP = 0.1  # fraction of a set-up stage between its lines in the process's log
HELLO_PERIOD = 0.5  # s between repeated hellos until the interface answers


class StepClock:
    """Wall time of the step loop split into named parts (compute, exchange, output, ...).

    ``lap(name)`` charges the time since the previous lap to ``name``; ``lap()``
    restarts the stopwatch without charging (the progress message and the loop
    overhead are left out, a few microseconds per step).  ``attrs(n)`` gives the
    totals as results-file attributes ``time_<name>_s`` plus ``time_loop_s`` and
    ``time_steps``, from which the report derives the per-process split.
    """

    def __init__(self, names):
        self.totals = {k: 0.0 for k in names}
        self._t = time.perf_counter()
        self._start = self._t

    def lap(self, name: str | None = None) -> None:
        now = time.perf_counter()
        if name is not None:
            self.totals[name] += now - self._t
        self._t = now

    def attrs(self, n_steps: int) -> dict:
        out = {f"time_{k}_s": v for k, v in self.totals.items()}
        out["time_loop_s"] = time.perf_counter() - self._start
        out["time_steps"] = int(n_steps)
        return out


def _setup_listener(tr: Transport, role: str) -> progress.Listener:
    """While the engine builds: each set-up stage to the launcher (throttled) and, every tenth, to the log."""
    logged: dict[str, float] = {}

    def publish(stage: str, fraction: float) -> None:
        try:
            tr.publish(P.PROGRESS, P.setup_progress(role, stage, fraction))
        except TransportError as exc:  # progress is a courtesy: a set-up does not fail for it
            log.debug("setup progress not sent: %s", exc)

    throttled = progress.Throttle(publish, PROGRESS_PERIOD)

    def listen(stage: str, fraction: float) -> None:
        throttled(stage, fraction)
        if stage not in logged or fraction >= min(1.0, logged[stage] + SETUP_LOG_STEP):
            logged[stage] = fraction
            log.info("%s: %s: %3.0f %%", role, stage, 100 * fraction)

    return listen


def run_solver(engine: Engine | Callable[[], Engine], scene: Scene, run_id: str, out_dir: Path, *,
               listen=(), connect=(), role: str | None = None, resume_step: int | None = None) -> None:
    """Run one solver process to the end of the scene (coupled: with the interface; else alone).

    Every ``outputs.checkpoint_interval`` the engine's state goes to a checkpoint
    (:mod:`common.runtime.checkpoint`); ``resume_step``: restart from this process's checkpoint of that
    step (after the handshake, which needs the initial state), the results file continued.

    ``engine`` may be a zero-argument builder (then ``role`` names it): it runs once the transport is
    open, so the peers see this process's liveliness token while it sets up (a cold packing takes
    minutes) and wait for it up to ``transport.setup_timeout``, not ``handshake_timeout``."""
    coupled = scene.model == "coupled"
    role = engine.role if role is None else role
    t_wall = time.perf_counter()
    recorder = None
    ckpt = None
    with Transport(run_id, role, listen=listen, connect=connect, timeout=scene.transport.timeout,
                   key=run_key_from_environment()) as tr:
        try:
            if callable(engine) and not hasattr(engine, "predict"):
                with progress.listening(_setup_listener(tr, role)):
                    engine = engine()
                if engine.role != role:
                    raise ValueError(f"the builder for role {role!r} made a {engine.role!r} engine")
            build_s = time.perf_counter() - t_wall
            if coupled:
                dt, n_steps, bridge_ids, energy_scale = _handshake(tr, engine, scene, run_id)
            else:
                dt = choose_dt(scene, engine.critical_dt())
                n_steps = n_steps_for(scene, dt)
                energy_scale = 0.0
            engine.start(dt)
            check_supported(engine, scene, resume_step)
            ckpt = Checkpointer(out_dir, role, scene, run_id, dt, n_steps, hold=resume_step is not None)
            first, resume = 1, None
            if resume_step is not None:
                meta, state = load_for_resume(out_dir, role, resume_step, scene, run_id, dt, n_steps)
                engine.load_state(state)
                resume, first = {"step": resume_step, "rows": meta["rows"]}, resume_step + 1
                log.info("%s: resumed from its checkpoint of step %d (t = %.6g s)", role, resume_step, meta["time"])
            log.info("%s: %d dofs, dt = %.4g s, %d steps%s", role, engine.n_dofs, dt, n_steps,
                     "" if not coupled else f", {len(bridge_ids)} bridge dofs")
            placed = "affinity: uncoupled, left to the scheduler"
            if coupled:  # the transport's threads are running: place them and this (stepping) thread
                placed = place(role, scene.transport.affinity, scene.dim)
                log.info("%s: %s", role, placed)
            # the coupled run's energy scale (from setup) covers energy that reaches this model through the coupling
            watch = BlowUpWatch(role, max(energy_scale, engine.energy_scale()))
            recorder = Recorder(out_dir / f"{role}.h5", engine, scene, run_id, dt, n_steps, {"affinity": placed},
                                watch, resume=resume)
            nb = len(bridge_ids) if coupled else 0  # from the handshake: the description (dt_crit) is costly in 3D
            last_progress = 0.0
            clock = StepClock(("compute", "overlap", "exchange", "output") + (("checkpoint",) if ckpt.enabled else ()))
            # an engine may finish its step while the interface solves (the DEM's split step)
            split = coupled and isinstance(engine, SplitStep)
            for n in range(first, n_steps + 1):
                clock.lap()
                v = engine.predict(recorder.due(n))
                if coupled:
                    clock.lap("compute")
                    tr.publish(P.to_interface(role), P.step(n, v))
                    if split:
                        engine.predict_rest()
                        clock.lap("overlap")
                    msg = P.expect(tr.recv(P.to_solver(role)), ("corr",), "interface")
                    g = P.check_vector(msg, "g", n, (nb, v.shape[1]), "interface")
                    clock.lap("exchange")
                    engine.correct(g)
                    clock.lap("compute")
                else:
                    engine.correct(None)
                    clock.lap("compute")
                    now = time.perf_counter()
                    if now - last_progress > PROGRESS_PERIOD or n == n_steps:
                        tr.publish(P.PROGRESS, P.progress(role, n, n_steps, n * dt))
                        last_progress = now
                if recorder.due(n):
                    with recorder.file.row():  # all the sample's series, or none of them (a stop in between)
                        recorder.record(n)
                clock.lap("output")
                if ckpt.due(n):  # the rows it names on disk first
                    recorder.file.flush()
                    ckpt.save(n, engine.save_state(), recorder.file.row_counts(), n * dt)
                    clock.lap("checkpoint")
            if coupled:
                P.expect(tr.recv(P.to_solver(role)), ("stop",), "interface")
            with GUARD.shield():
                recorder.close("ok", wall_time_s=time.perf_counter() - t_wall, build_s=build_s,
                               dropped_messages=tr.dropped, signing_s=tr.signing_s,
                               **clock.attrs(n_steps - first + 1), **ckpt.attrs())
        except BaseException as exc:
            with GUARD.shield(raise_after=False):  # a second signal must not cut this short
                reason = f"{type(exc).__name__}: {exc}"
                if isinstance(exc, Stopped):
                    log.error("%s: %s", role, exc)
                if coupled:
                    try:
                        tr.publish(P.to_interface(role), P.error(reason))
                    except Exception:  # the link may be gone already
                        pass
                if recorder is not None:
                    recorder.close("error", error=reason, wall_time_s=time.perf_counter() - t_wall,
                                   dropped_messages=tr.dropped)
            raise
        finally:
            if ckpt is not None:
                ckpt.close()


def _handshake(tr: Transport, engine: Engine, scene: Scene, run_id: str) -> tuple[float, int, np.ndarray, float]:
    """Send hello until the interface answers with setup; return (dt, n_steps, bridge ids, energy scale)."""
    role = engine.role
    tr.subscribe(P.to_solver(role))
    tr.watch(["interface"])
    bridge = engine.bridge_description()
    hello = P.hello(role, run_id, bridge, engine.n_dofs, scene.dim, engine.energy_scale())
    wait = HandshakeWait(scene.transport)
    while True:
        tr.publish(P.to_interface(role), hello)
        msg = tr.poll(P.to_solver(role))
        wait_until = time.monotonic() + HELLO_PERIOD
        while msg is None and time.monotonic() < wait_until:
            tr.check()
            time.sleep(0.01)
            msg = tr.poll(P.to_solver(role))
        if msg is not None:
            msg = P.expect(msg, ("setup",), "interface")
            return (float(msg["dt"]), int(msg["n_steps"]), bridge["ids"],
                    float(msg.get("info", {}).get("energy_scale", 0.0)))
        wait.check(tr, ["interface"], P.to_solver(role), "setup")


class HandshakeWait:
    """The handshake's patience: ``handshake_timeout`` for a peer that has not shown up (no
    liveliness token), ``setup_timeout`` for one whose token is present (it is setting up)."""

    def __init__(self, transport_settings):
        self.t0 = time.monotonic()
        self.handshake = float(transport_settings.handshake_timeout)
        self.setup = float(transport_settings.setup_timeout)

    def check(self, tr: Transport, waiting_for: list[str], topic: str, what: str) -> None:
        """Raise TransportTimeout if the wait for ``waiting_for``'s ``what`` message is over."""
        waited = time.monotonic() - self.t0
        absent = [r for r in waiting_for if r not in tr.alive()]
        if absent and waited > self.handshake:
            raise TransportTimeout(topic, self.handshake, ", ".join(absent) + f" ({what}; never showed up)")
        if waited > self.setup:
            raise TransportTimeout(topic, self.setup, ", ".join(waiting_for) + f" ({what}; present, still setting up)")


class ParticipantArgs:
    """What the CLI hands a participant entry point: the resolved scene and where to talk and write."""

    def __init__(self, scene: Scene, run_id: str, out_dir: Path, listen=(), connect=(), resume_step: int | None = None,
                 transport: dict | None = None):
        self.scene, self.run_id, self.out_dir = scene, run_id, Path(out_dir)
        self.listen, self.connect = list(listen), list(connect)
        self.resume_step = resume_step  # restart from the checkpoints of this step (bdcouple run --resume)
        # the transport options the process's links were made from (common.transport.links.resolve_options),
        # for the processes it starts in its place (the LAMMPS engine's MPI ranks); None: the scene's
        self.transport = None if transport is None else dict(transport)
