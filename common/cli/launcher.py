"""``bdcouple run``: start the scene's processes on this machine, watch them, show progress, collect the run folder.

Each process is started as its own ``bdcouple <role> ...`` command line (so
``ps`` shows which is which) with its output in ``<run>/logs/<role>.log``.
If any process fails, the others are stopped and the launcher exits non-zero
naming the participant that failed first: one that crashed or was killed, else one whose
liveliness token went while its process stayed (hung: SIGSTOP, a frozen host), never one
that only reported another's death (exit code 4).

No process outlives the launcher: they run in one process group of their own, which the
launcher stops on SIGTERM, SIGHUP or ctrl-C; each has SIGTERM as its parent-death signal and
watches its parent (:func:`common.runtime.participant.guard_process`), for a launcher
killed by SIGKILL.
"""
from __future__ import annotations

import contextlib
import errno
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from common.errors import BdcoupleError, CodecError, ParticipantDied, ProtocolError, RunSizeError, SceneError
from common.io.results import (OutputError, describe_filesystem, read_results, release_reserve, repair_results,
                                reserve_path, write_run_index)
from common.io.scene import Scene, loads_scene
from common.runtime.participant import LAUNCHER_PID_ENV
from common.transport import protocol as P
from common.transport.affinity import SAME_HOST_ENV
from common.transport.auth import KEY_FILE_ENV, new_run_key
from common.transport.session import Transport, free_tcp_port, local_endpoint

log = logging.getLogger(__name__)

TERMINATE_GRACE = 4.0  # s between SIGTERM and SIGKILL when stopping the other processes
POLL = 0.05  # s
ROOT_CAUSE_GRACE = 2.0  # s a failing process gets to exit after another reported its death (names the cause)
# s a process may live on after its liveliness token went before it is taken as hung; a stopped
# (SIGSTOP) one is taken at once. Closing normally takes well under a second after the token goes.
HUNG_GRACE = 2.0
HUNG_TERMINATE_GRACE = 1.5  # s a hung process, continued after SIGTERM, gets to close its file


def bdcouple_command() -> list[str]:
    """The command that starts a bdcouple process: the console script beside this Python, else ``python -m``."""
    script = Path(sys.executable).parent / "bdcouple"
    if script.exists():
        return [str(script)]
    found = shutil.which("bdcouple")
    return [found] if found else [sys.executable, "-m", "common.cli.main"]


# One BLAS thread per process unless the user says otherwise: the interface's dense solves are a few
# hundred rows (a second thread gains nothing and its spinning takes the core another process steps on)
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")


def child_environment(key_file: str | None = None) -> dict:
    """The environment of the processes the launcher starts (all on this host); ``key_file``: the
    file of the run's secret (:mod:`common.transport.auth`)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", SAME_HOST_ENV: "1", LAUNCHER_PID_ENV: str(os.getpid())}
    if key_file is not None:
        env[KEY_FILE_ENV] = key_file
    for name in BLAS_THREAD_VARIABLES:
        env.setdefault(name, "1")
    return env


def new_run_id(scene: Scene) -> str:
    """A run id safe in a key expression: scene name, UTC time, random suffix."""
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in scene.name)
    return f"{safe}-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{uuid.uuid4().hex[:6]}"


MAX_NAME_BYTES = 255  # a folder name's limit on the usual file systems
# free bytes a run folder's file system must have for a run to start: the smallest run's files
# (chain1d-step over 2 us: dem.h5 261 kB, cnem.h5 253 kB, interface.h5 135 kB, run.h5 7 kB - their
# chunks and headers) and the reserve each process sets aside to close its file on a full disk
MIN_FREE_BYTES = 2**20


def check_output_dir(path: Path, field: str = "outputs.dir") -> None:
    """Refuse (SceneError naming ``field``) a run folder that could not be created and written.

    The nearest existing ancestor must be a folder in which a folder can be made (tried with a
    temporary one, removed at once: permissions alone do not say it for root or for /proc), and
    every missing name must fit a file system's name limit. Nothing is left behind."""
    p = Path(path)
    probe, missing = p, []
    try:
        while not probe.exists():
            missing.append(probe.name)
            if probe.parent == probe:
                break
            probe = probe.parent
        if not probe.is_dir():
            raise SceneError(field, str(path), f"a folder path ({probe} exists and is not a folder)")
        long = [n for n in missing if len(os.fsencode(n)) > MAX_NAME_BYTES]
        if long:
            raise SceneError(field, str(path), f"folder names of at most {MAX_NAME_BYTES} bytes")
        os.rmdir(tempfile.mkdtemp(prefix=".bdcouple-write-check-", dir=probe))
        st = os.statvfs(probe)
    except OSError as exc:
        code = f" ({errno.errorcode[exc.errno]})" if exc.errno in errno.errorcode else ""
        raise SceneError(field, str(path), f"a folder the run can create and write ({probe}: "
                         f"{exc.strerror or exc}{code})") from None
    if st.f_bavail * st.f_frsize < MIN_FREE_BYTES:  # a full disk: what the smallest run writes does not fit
        raise SceneError(field, str(path), f"a folder on a file system with room for the run's files (at least "
                         f"{MIN_FREE_BYTES // 1024} KiB free; the {describe_filesystem(probe)}: no space left, ENOSPC)")


#: what a run leaves in its folder, removed before a run replaces another (``--force``)
RUN_FILES = ("run.h5", "scene.toml", *(f"{r}.h5" for r in P.ROLES), *(f"logs/{r}.log" for r in P.ROLES),
             *(reserve_path(f"{r}.h5").as_posix() for r in P.ROLES))


def check_run_dir(run_dir: Path, force: bool = False) -> None:
    """Refuse (SceneError, exit 2) a ``--run-dir`` that already holds a run, unless ``force``."""
    held = [name for name in RUN_FILES[:5] if (Path(run_dir) / name).exists()]
    if held and not force:
        raise SceneError("--run-dir", str(run_dir), f"a folder that holds no run yet (it holds {', '.join(held)}; "
                         "pass --force to replace that run)")


def clear_run_dir(run_dir: Path) -> None:
    """Remove a previous run's files from ``run_dir`` (its run index, process files, logs, checkpoints)."""
    from common.runtime.checkpoint import CHECKPOINT_DIR

    ckpt = Path(run_dir) / CHECKPOINT_DIR
    old = [p.relative_to(run_dir) for p in ckpt.iterdir()] if ckpt.is_dir() else []
    for name in (*RUN_FILES, *old):
        try:
            (Path(run_dir) / name).unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise SceneError("--run-dir", str(run_dir), f"a run folder whose old run can be removed ({name}: "
                             f"{exc.strerror or exc})") from None


def preflight(scene: Scene, out_root: Path | None, run_dir: Path | None, *, out_field: str = "outputs.dir",
              force: bool = False):
    """The checks of ``bdcouple run`` that need no process: the run folder can be created
    (:func:`check_output_dir`) and holds no run unless ``force`` (:func:`check_run_dir`);
    returns the run's estimate (:func:`common.numerics.cost.estimate`) for :func:`refuse_oversized`."""
    from common.numerics import cost

    if run_dir is not None:
        check_output_dir(Path(run_dir), "--run-dir")
        check_run_dir(Path(run_dir), force)
    else:
        check_output_dir(Path(out_root), out_field)
    return cost.estimate(scene)


def refuse_oversized(scene: Scene, est, *, yes: bool = False) -> None:
    """RunSizeError (exit 2) for a run that does not fit this machine's memory (always: it would die
    in its processes), or, unless ``yes``, one estimated over :data:`common.numerics.cost.MAX_WALL_S`
    or ``MAX_STEPS``. Studies and verification runs call :func:`launch` directly: not size-guarded."""
    from common.numerics import cost

    ram = cost.machine_memory()
    if ram is not None and est.memory_b > ram:
        raise RunSizeError(f"the run needs ~{cost.format_bytes(est.memory_b)} of memory ({est.particles:,} particles, "
                           f"{est.cnem_nodes:,} CNEM nodes), this machine has {cost.format_bytes(ram)}: refused "
                           "(a coarser dem.mean_radius or cnem.h, or a shorter body)")
    if est.too_long and not yes:
        raise RunSizeError(
            f"the run is estimated at ~{cost.format_duration(est.wall_s)} and {est.steps:,} steps, over the "
            f"{cost.format_duration(cost.MAX_WALL_S)} / {cost.MAX_STEPS:,}-step limit of a run started without "
            f"--yes (time.duration = {scene.time.duration:.4g} s; a number without a unit is SI): shorten it, "
            "or pass --yes to run it as it is")


@dataclass
class Child:
    role: str
    proc: subprocess.Popen
    log_path: Path

    def tail(self, n: int = 12) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


def describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    if code - 128 in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):  # a participant's clean stop on a signal
        return f"stopped by {signal.Signals(code - 128).name} (exit code {code})"
    if code == OutputError.exit_code:
        return f"could not write its results (exit code {code})"
    return f"exit code {code}"


def _output_failure(c: Child) -> str | None:
    """The OutputError a process logged before it exited with its code (the file, the error, the disk)."""
    for line in reversed(c.tail(40).splitlines()):
        if "cannot " in line and " on the " in line:
            return line[line.index("cannot "):]
    return None


def process_state(pid: int) -> str | None:
    """The state letter of ``/proc/<pid>/stat`` (R, S, D, T stopped, t traced, Z zombie), None if unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat[stat.rfind(")") + 2:][:1] or None


def _stopped(c: Child) -> bool:
    return c.proc.returncode is None and process_state(c.proc.pid) in ("T", "t")


def _stop_all(children: list[Child], hung: Child | None = None) -> None:
    """SIGTERM to the process group (every child and what it started), SIGCONT to the stopped ones
    so that they handle it and close their files; SIGKILL to any still there after the grace."""
    alive = [c for c in children if c.proc.poll() is None]
    if not alive:
        return
    pgid = _group_of(children)
    for c in alive:
        c.proc.terminate()
    if pgid is not None:
        try:
            os.killpg(pgid, signal.SIGTERM)  # grandchildren too (the members are alive: the group exists)
        except OSError:
            pass
    for c in alive:
        if process_state(c.proc.pid) in ("T", "t"):
            os.kill(c.proc.pid, signal.SIGCONT)
    deadline = time.monotonic() + TERMINATE_GRACE
    for c in alive:
        grace = HUNG_TERMINATE_GRACE if c is hung else TERMINATE_GRACE
        remaining = max(0.0, min(deadline, time.monotonic() + grace) - time.monotonic())
        try:
            c.proc.wait(timeout=remaining)
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()


def _group_of(children: list[Child]) -> int | None:
    """The children's process group, while one of them is still unreaped (so the id is theirs)."""
    for c in children:
        if c.proc.returncode is None:
            try:
                return os.getpgid(c.proc.pid)
            except OSError:
                continue
    return None


@contextlib.contextmanager
def _run_key():
    """The run's secret and its file (mode 0600), removed when the run ends."""
    key, path = new_run_key()
    try:
        yield key, path
    finally:
        _remove(path)


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def _start(cmd: list[str], fh, pgid: int | None, key_file: str | None = None) -> subprocess.Popen:
    """Start one process in the run's process group (a new one for the first)."""
    kw = dict(stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=child_environment(key_file))
    try:
        return subprocess.Popen(cmd, process_group=0 if pgid is None else pgid, **kw)
    except PermissionError:  # the group is gone (its first process died): a group of its own
        return subprocess.Popen(cmd, process_group=0, **kw)


class Interrupted(KeyboardInterrupt):
    """The launcher got SIGINT, SIGTERM or SIGHUP: stop the processes, exit 128 + signal."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _SignalsToInterrupt:
    """While the launcher watches its processes: the first stop signal raises :class:`Interrupted`,
    the later ones are ignored (the stop it started must finish). Main thread only."""

    def __enter__(self):
        self.saved = {}
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self.saved[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame):
        for sig in self.saved:
            signal.signal(sig, signal.SIG_IGN)
        raise Interrupted(signum)

    def __exit__(self, *exc):
        for sig, old in self.saved.items():
            signal.signal(sig, old)


def _culprit(children: list[Child], codes: dict, lost: dict[str, float], now: float,
             finished: bool) -> tuple[Child | None, str]:
    """The process that failed first, and how, or (None, "") while nothing has.

    Crashed or killed (an exit code other than 0 and 4) first, then hung (its liveliness token
    went while the process stayed: stopped, or for longer than HUNG_GRACE before the run's last
    step), each in the order the tokens went; a process that exited with 4 only reports another's
    death."""
    order = {c.role: (lost.get(c.role, float("inf")), i) for i, c in enumerate(children)}
    crashed = [c for c in children if codes[c.role] not in (None, 0, ParticipantDied.exit_code)]
    if crashed:
        c = min(crashed, key=lambda c: order[c.role])
        return c, describe_exit(codes[c.role])
    hung = []
    for c in children:
        if codes[c.role] is None and c.role in lost:
            if _stopped(c):
                hung.append((0, c, "hung: its liveliness lease expired, the process is stopped"))
            elif not finished and now - lost[c.role] > HUNG_GRACE:
                hung.append((1, c, f"hung: its liveliness token went {now - lost[c.role]:.1f} s ago, "
                                   "the process is still there"))
    if hung:
        _, c, why = min(hung, key=lambda h: (h[0], order[h[1].role]))
        return c, why
    return None, ""


class _Progress:
    """A tqdm bar on stderr (steps/s and ETA), or periodic log lines when stderr is not a terminal."""

    def __init__(self, enabled: bool, label: str):
        self.enabled = enabled
        self.bar = None
        self.label = label
        self.last_log = 0.0
        self.stages: dict[str, float | None] = {}  # set-up stage -> when the launcher first heard of it (None: done)
        self.setup_bars: dict = {}

    def update(self, n: int, total: int) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            for bar in self.setup_bars.values():   # the set-up is over (a stage's last report may be lost)
                bar.close()
            self.setup_bars.clear()
            self.bar = tqdm(total=total, desc=self.label, unit="step", dynamic_ncols=True,
                            mininterval=0.2 if sys.stderr.isatty() else 5.0, file=sys.stderr)
        self.bar.update(n - self.bar.n)

    def setup(self, role: str, stage: str, fraction: float) -> None:
        """A set-up stage of a process (a cold packing): its own bar until it ends or the steps begin."""
        label = f"{role}: {stage}"
        now = time.monotonic()
        if label not in self.stages:
            self.stages[label] = now
            if self.enabled and self.bar is None:
                from tqdm import tqdm

                self.setup_bars[label] = tqdm(total=100, desc=label, unit="%", dynamic_ncols=True,
                                              bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}",
                                              mininterval=0.2 if sys.stderr.isatty() else 5.0, file=sys.stderr)
        bar = self.setup_bars.get(label)
        if bar is not None:
            bar.update(int(100 * fraction) - bar.n)
        if fraction >= 1.0 and self.stages[label] is not None:
            if bar is not None:
                bar.close()
                del self.setup_bars[label]
            log.info("%s: done in %.1f s", label, now - self.stages[label])
            self.stages[label] = None

    def close(self) -> None:
        for bar in self.setup_bars.values():
            bar.close()
        self.setup_bars.clear()
        if self.bar is not None:
            self.bar.close()


def launch(scene: Scene, out_root: Path, *, progress: bool = True, run_dir: Path | None = None,
           replace: bool = False, resume=None) -> tuple[int, Path]:
    """Run ``scene``; return (exit code, run folder). The scene is already validated.

    run.h5 is written before any process starts (``status = "running"``) and again at the end
    (``ok``, ``error`` with ``failed_role`` and ``failure``, or ``interrupted``), so that a run
    whose launcher was killed still has one. ``replace``: remove a previous run's files first.
    ``resume`` (a :class:`common.runtime.checkpoint.ResumePlan`, :func:`resume_run`): the same run id
    and folder, every process restarted from the plan's step, the logs continued."""
    run_id = new_run_id(scene) if resume is None else resume.run_id
    run_dir = Path(run_dir) if run_dir is not None else Path(out_root) / run_id
    scene_path = run_dir / "scene.toml"
    resumed = {} if resume is None else {"resumed_from_step": int(resume.step)}
    if replace:
        clear_run_dir(run_dir)
    existed = run_dir.exists()
    try:
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)
        scene_path.write_text(scene.text, encoding="utf-8")
        write_run_index(run_dir, {role: f"{role}.h5" for role in scene.roles}, scene.text,
                        {**run_attributes(scene, run_id, 0.0, None), "status": "running", **resumed})
    except (OSError, BdcoupleError) as exc:
        if resume is None:  # nothing started: nothing left behind that a report would take for a run
            for name in ("run.h5", "scene.toml", "logs", *([] if existed else ["."])):
                with contextlib.suppress(OSError):
                    (run_dir / name).rmdir() if name in ("logs", ".") else (run_dir / name).unlink()
        raise SceneError("outputs.dir", str(run_dir), f"a folder the run can create and write "
                         f"({getattr(exc, 'strerror', None) or exc}; the {describe_filesystem(run_dir)})") from None
    leader_port = free_tcp_port()
    endpoint = local_endpoint(leader_port)
    leader = "interface" if scene.model == "coupled" else scene.roles[0]
    base = bdcouple_command()
    t0 = time.perf_counter()

    children: list[Child] = []
    bar = _Progress(progress, scene.name)
    failed: Child | None = None
    why = ""
    finished = False  # the leader reported its last step: tokens going now are a normal end
    interrupted: Interrupted | None = None
    invalid: tuple[str | None, str] | None = None  # (role it claims, why) of an invalid message: the run stops
    # the launcher listens too: zenoh peers do not relay, and a connect-only peer can only be dialed through
    # gossip if it listens, so this is how a solver's set-up progress (a cold packing) reaches it directly
    # the run's secret: every message signed, any other dropped and counted (dropped_messages)
    with _run_key() as (key, key_file), _SignalsToInterrupt(), Transport(
            run_id, "launcher", listen=[local_endpoint(free_tcp_port(exclude={leader_port}))], connect=[endpoint],
            timeout=scene.transport.timeout, key=key) as tr:
        tr.subscribe(P.PROGRESS)
        try:
            pgid = None
            for role in scene.roles:
                ep_args = ["--listen", endpoint] if role == leader else ["--connect", endpoint]
                # on loopback, whatever the scene's transport section says for hand-started runs (mode, TLS,
                # passwords): the run key signs every message instead
                ep_args += ["--mode", "peer", "--tls", "", "--password-file", ""]
                cmd = base + [role, "--scene", str(scene_path), "--run-id", run_id, "--out", str(run_dir)] + ep_args
                if resume is not None:
                    cmd += ["--resume-step", str(resume.step)]
                log_path = run_dir / "logs" / f"{role}.log"
                with open(log_path, "wb" if resume is None else "ab") as fh:
                    proc = _start(cmd, fh, pgid, key_file)
                pgid = proc.pid if pgid is None else pgid
                children.append(Child(role, proc, log_path))
                log.debug("started %s: %s", role, " ".join(cmd))
            reported_at = None  # when a process first exited reporting another's death
            key_read = False
            while True:
                if not key_read and set(scene.roles) <= tr.alive():
                    # each process reads the key before it declares its token: the file can go now, so
                    # that not even a killed launcher leaves it behind
                    key_read = True
                    _remove(key_file)
                msg = tr.poll(P.PROGRESS)
                while msg is not None:
                    claimed = msg.get("role") if isinstance(msg.get("role"), str) else "?"
                    try:
                        P.validate(msg, f"'{claimed[:40]}' (as it says)", topic=P.PROGRESS)
                    except ProtocolError as exc:
                        invalid = (claimed if claimed in scene.roles else None, str(exc))
                        break
                    if msg.get("kind") == "setup_progress":
                        bar.setup(msg["role"], msg["stage"], msg["fraction"])
                    else:
                        bar.update(msg["n"], msg["n_steps"])
                        finished = finished or (msg.get("role") == leader and msg["n"] >= msg["n_steps"])
                    msg = tr.poll(P.PROGRESS)
                if invalid is not None:
                    break
                codes = {c.role: c.proc.poll() for c in children}
                now = time.monotonic()
                failed, why = _culprit(children, codes, tr.lost(), now, finished)
                if failed is not None:
                    break
                if any(code == ParticipantDied.exit_code for code in codes.values()):
                    # only a report of another's death so far: give the root cause a moment to show itself
                    reported_at = now if reported_at is None else reported_at
                    if now - reported_at > ROOT_CAUSE_GRACE or all(code is not None for code in codes.values()):
                        lost = tr.lost()
                        bad = [c for c in children if codes[c.role] != 0]
                        failed = min(bad, key=lambda c: (lost.get(c.role, float("inf")), codes[c.role] is not None))
                        why = describe_exit(codes[failed.role]) if codes[failed.role] is not None else "gone silent"
                        break
                if all(code == 0 for code in codes.values()):
                    break
                time.sleep(POLL)
        except KeyboardInterrupt as exc:
            interrupted = exc if isinstance(exc, Interrupted) else Interrupted(signal.SIGINT)
        except CodecError as exc:  # an undecodable progress message
            invalid = (None, str(exc))
        finally:
            bar.close()
            if interrupted is not None or failed is not None or any(c.proc.poll() is None for c in children):
                _stop_all(children, hung=failed if why.startswith("hung") else None)
            dropped = tr.dropped

    wall = time.perf_counter() - t0
    repair_files(run_dir, children)
    files = {c.role: f"{c.role}.h5" for c in children if (run_dir / f"{c.role}.h5").exists()}
    attrs = run_attributes(scene, run_id, wall, failed)
    attrs.update(resumed)
    attrs["dropped_messages"] = dropped  # the launcher's (each process's are in its file)
    if failed is not None and failed.proc.returncode == OutputError.exit_code:
        why = f"{why}: {_output_failure(failed) or 'see its log'}"
    if failed is not None:
        attrs["failure"] = why
    if interrupted is not None:
        attrs.update(status="interrupted", failure=f"the launcher got {signal.Signals(interrupted.signum).name}")
    elif invalid is not None:
        attrs.update(status="error", failed_role=invalid[0] or "unknown", failure=invalid[1])
    try:
        write_run_index(run_dir, files, scene.text, attrs)
    except (OSError, BdcoupleError) as exc:  # a failed run may leave files we cannot link
        log.warning("could not write the run index: %s", exc)
    if interrupted is not None:
        log.error("interrupted (%s): stopped all processes; partial results in %s",
                  signal.Signals(interrupted.signum).name, run_dir)
        return 128 + interrupted.signum, run_dir
    if invalid is not None:
        log.error("%s: stopped the run", invalid[1])
        return ProtocolError.exit_code, run_dir
    if failed is not None and failed.proc.returncode == OutputError.exit_code:
        log.error("participant '%s' %s; stopped the others. Its log (%s) ends with:\n%s",
                  failed.role, why, failed.log_path, failed.tail())
        return OutputError.exit_code, run_dir
    if failed is not None:
        log.error("participant '%s' failed (%s); stopped the others. Its log (%s) ends with:\n%s",
                  failed.role, why, failed.log_path, failed.tail())
        return ParticipantDied.exit_code, run_dir
    log.info("run finished in %.1f s: %s", wall, run_dir)
    return 0, run_dir


def resume_run(run_dir: Path, scene_arg: str | None = None, overrides=(), *, progress: bool = True) -> tuple[int, Path]:
    """``bdcouple run --resume RUN``: continue an interrupted run from the last checkpoint all its
    processes completed (:mod:`common.runtime.checkpoint`), with its id, in its folder.

    The scene is RUN/scene.toml, or ``scene_arg`` (with ``overrides``), resolved; it must hash as the
    checkpoints' (CheckpointMismatch, exit 7). A folder that is no run, a run that ended ok or still
    runs, or one without a checkpoint of every process, is refused (NoCheckpoint, exit 6). The files
    of processes killed under a killed launcher are repaired first (:func:`repair_results`)."""
    from common.cli.resolve import resolve_scene
    from common.io.results import read_run_index
    from common.runtime.checkpoint import NoCheckpoint, plan_resume

    run_dir = Path(run_dir)
    try:
        index = read_run_index(run_dir)
    except (FileNotFoundError, BdcoupleError) as exc:
        raise NoCheckpoint(f"{run_dir}: not a run folder to resume ({exc})") from None
    if index.get("status") == "ok":
        raise NoCheckpoint(f"{run_dir}: the run ended ok, there is nothing to resume")
    scene_path = run_dir / "scene.toml"
    scene = loads_scene(scene_path.read_text(encoding="utf-8")) if scene_arg is None and not overrides else None
    if scene is None:
        from common.io.scene import load_scene

        scene = load_scene(scene_arg if scene_arg is not None else scene_path, list(overrides))
    scene, _ = resolve_scene(scene, progress=progress)
    plan = plan_resume(run_dir, scene, str(index.get("run_id", "")))
    for role in scene.roles:  # writers killed together with their launcher: readable, and continued
        path = run_dir / f"{role}.h5"
        if path.exists():
            repair_results(path, f"{role} stopped before closing its file")
    log.info("resuming run %s from step %d (t = %.6g s)", plan.run_id, plan.step, plan.time)
    return launch(scene, run_dir.parent, progress=progress, run_dir=run_dir, resume=plan)


def repair_files(run_dir: Path, children: list[Child]) -> None:
    """After every process has gone: make the file of a killed writer readable by a plain
    ``h5py.File(path, "r")`` (its SWMR status flags cleared; it is consistent up to its last
    flush) and give it a ``status``. Files closed by their writers are left as they are."""
    for c in children:
        path = run_dir / f"{c.role}.h5"
        if c.proc.returncode is not None:  # a killed writer's reserve: room for its repair and run.h5
            release_reserve(path)
        if path.exists() and c.proc.returncode is not None:
            try:
                repaired = repair_results(path, f"{c.role} {describe_exit(c.proc.returncode)} before closing its file")
            except (OSError, BdcoupleError) as exc:
                log.warning("could not repair %s: %s", path, exc)
                continue
            if repaired:
                log.info("%s: status flags of the killed writer cleared", path)


def run_attributes(scene: Scene, run_id: str, wall: float, failed: Child | None) -> dict:
    """Root attributes of run.h5: what the report needs to interpret the processes' files."""
    from common.numerics.model1d import packet_parameters

    zones = scene.zones
    b0, b1 = zones[0].extent if zones else scene.bridge
    attrs = {"run_id": run_id, "scene_name": scene.name, "model": scene.model, "load_kind": scene.load.kind,
             "wall_time_s": wall, "status": "ok" if failed is None else "error",
             "bridge_x0": b0, "bridge_x1": b1, "length": scene.geometry.length}
    if len(zones) > 1 or (zones and zones[0].dem_side < 0):  # bridge_x0/x1: the first of them
        attrs["zones"] = [[float(z.b0), float(z.b1), float(z.dem_side)] for z in zones]
    if failed is not None:
        attrs["failed_role"] = failed.role
    if scene.model == "coupled":
        if scene.load.kind == "packet":
            x0 = packet_parameters(scene)[1]
            source = "dem" if any(d0 < x0 < d1 for d0, d1 in scene.dem_regions) else "cnem"
        else:
            source = "dem"  # the free end loaded is the DEM's
        attrs["source_side"] = source
        attrs["incident_checkpoint"] = "DemCheckPoint" if source == "dem" else "CnemCheckPoint"
        attrs["transmitted_checkpoint"] = "CnemCheckPoint" if source == "dem" else "DemCheckPoint"
    return attrs


def index_run(run_dir: Path) -> Path:
    """Write run.h5 for a run folder whose processes were started one by one (e.g. on several hosts)."""
    run_dir = Path(run_dir)
    files = {role: f"{role}.h5" for role in P.ROLES if (run_dir / f"{role}.h5").exists()}
    if not files:
        raise BdcoupleError(f"no dem.h5, cnem.h5 or interface.h5 in {run_dir}")
    attrs = read_results(run_dir / next(iter(files.values())))["attrs"]
    scene = loads_scene(attrs["scene"])
    wall = max(float(read_results(run_dir / f)["attrs"].get("wall_time_s", 0.0)) for f in files.values())
    index = run_attributes(scene, str(attrs.get("run_id", "")), wall, None)
    statuses = {role: read_results(run_dir / f)["attrs"].get("status", "incomplete") for role, f in files.items()}
    missing = [r for r in scene.roles if r not in files]
    bad = [r for r, st in statuses.items() if st != "ok"]
    if bad or missing:  # never "ok" for a run whose processes did not all end ok
        index["status"] = "error"
        index["failed_role"] = (bad or missing)[0]
        index["failure"] = "; ".join([f"{r}: {statuses[r]}" for r in bad] + [f"{r}: no file" for r in missing])
    return write_run_index(run_dir, files, scene.text, index)
