"""Checkpoint / restart: each process's full state every ``outputs.checkpoint_interval``, and the
common step a resumed run (``bdcouple run --resume RUN``) restarts from.

A checkpoint is one file per process and step, ``RUN/checkpoint/<role>-<step>.npz`` (numpy's zip of
arrays, read with ``allow_pickle=False``): the engine's arrays (:meth:`common.engine.Restartable.save_state`)
under their names, and ``__meta__``, a JSON text with the role, step, time, run id, the hash of the
resolved scene (:func:`scene_hash`), dt, the step count and, per series of the process's results file,
its rows at the step. Scalars of the state (time, step counter, work) go in the JSON too: Python's
float repr round-trips, so the state is restored bit for bit. The file is written to a temporary name,
fsynced and renamed over its final name (``os.replace``): a checkpoint on disk is always complete.
Each process keeps its last :data:`KEEP` checkpoints: the coupled processes cannot be more than one
step apart (a solver's step n + 1 needs the interface's answer, which needs the other solver's step
n + 1, published after its checkpoint n), so the last checkpoint all of them completed is among them.

Resuming (:func:`plan_resume`): the common step is the last step every process of the scene holds a
checkpoint of, for the run's id; the scene must hash the same (refused with :class:`CheckpointMismatch`,
exit code 7) and a checkpoint must exist (:class:`NoCheckpoint`, exit code 6). Every process then
rebuilds its engine from the scene, does the handshake (which needs the initial state: the coupler is
built from the reference bridge positions), restores the state and reopens its results file with every
series cut back to its rows at the checkpoint (:meth:`common.io.results.ResultFile.reopen`).

While a process runs with checkpoints it holds an advisory lock on ``RUN/checkpoint/<role>.lock``
(``flock``: the kernel drops it when the process dies, however): a resume refuses a run whose
processes still hold theirs.
"""
from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import logging
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import BdcoupleError, SceneError
from common.io.results import output_error

log = logging.getLogger(__name__)

CHECKPOINT_DIR = "checkpoint"
KEEP = 2  # checkpoints kept per process (module doc: the processes are at most one step apart)
FORMAT_VERSION = 1
META = "__meta__"
_NAME = re.compile(r"^(dem|cnem|interface)-(\d{12})\.npz$")


class NoCheckpoint(BdcoupleError):
    """``--resume``: the run has no checkpoint every process completed (or is not a run, or still runs)."""

    exit_code = 6


class CheckpointMismatch(NoCheckpoint):
    """``--resume``: the scene (or the time step) is not the one the checkpoints were written with."""

    exit_code = 7


# ------------------------------------------------------------------------------------------ settings
def scene_hash(scene) -> str:
    """sha256 of the resolved scene's values (not its text): every section but ``transport`` and the
    outputs' ``dir`` and ``checkpoint_interval``, which change no result."""
    d = dataclasses.asdict(scene)
    d.pop("text", None)
    d.pop("transport", None)
    for key in ("dir", "checkpoint_interval"):
        d.get("outputs", {}).pop(key, None)
    blob = json.dumps(d, sort_keys=True, default=str, allow_nan=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def interval_steps(setting, dt: float) -> int:
    """Steps between checkpoints from ``outputs.checkpoint_interval`` (an int: steps; a float: a time in
    s, rounded to whole steps, at least 1; 0: off) and the run's dt (s). The processes agree on dt, so
    on the steps."""
    if not setting:
        return 0
    if isinstance(setting, (int, np.integer)) and not isinstance(setting, bool):
        return int(setting)
    return max(1, int(round(float(setting) / float(dt))))


# ------------------------------------------------------------------------------------------ files
def checkpoint_dir(run_dir) -> Path:
    return Path(run_dir) / CHECKPOINT_DIR


def checkpoint_path(run_dir, role: str, step: int) -> Path:
    return checkpoint_dir(run_dir) / f"{role}-{int(step):012d}.npz"


def list_checkpoints(run_dir, role: str | None = None) -> dict[str, dict[int, Path]]:
    """{role: {step: path}} of the complete checkpoint files in the run (temporary files left out)."""
    out: dict[str, dict[int, Path]] = {}
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        return out
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m and (role is None or m.group(1) == role):
            out.setdefault(m.group(1), {})[int(m.group(2))] = p
    return out


def _flatten(state: dict, prefix: str, arrays: dict, scalars: dict) -> None:
    for key, value in state.items():
        if "/" in key or key == META:
            raise ValueError(f"state key {key!r}: no '/' and not {META!r}")
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            sub: dict = {}
            _flatten(value, name + "/", arrays, sub)
            scalars[key] = {"__group__": sub}
        elif isinstance(value, np.ndarray):
            if value.dtype.kind not in "biuf":
                raise ValueError(f"state array {name!r}: numeric dtypes only, got {value.dtype}")
            arrays[name] = value
            scalars[key] = {"__array__": name}
        elif value is None or isinstance(value, (bool, int, float, str, list)):
            scalars[key] = value
        elif isinstance(value, np.generic):
            scalars[key] = value.item()
        else:
            raise ValueError(f"state value {name!r}: arrays, numbers, strings, lists or dicts, not {type(value).__name__}")


def _unflatten(scalars: dict, arrays) -> dict:
    out = {}
    for key, value in scalars.items():
        if isinstance(value, dict) and "__group__" in value:
            out[key] = _unflatten(value["__group__"], arrays)
        elif isinstance(value, dict) and "__array__" in value:
            out[key] = np.array(arrays[value["__array__"]])
        else:
            out[key] = value
    return out


def write_checkpoint(run_dir, role: str, step: int, state: dict, meta: dict) -> Path:
    """Write one process's checkpoint atomically (temporary file, fsync, ``os.replace``) and drop its
    checkpoints older than the last :data:`KEEP`; returns the path."""
    path = checkpoint_path(run_dir, role, step)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(path.parent, "create the checkpoint folder", exc) from None
    arrays: dict = {}
    scalars: dict = {}
    _flatten(state, "", arrays, scalars)
    head = {"format_version": FORMAT_VERSION, **meta, "role": role, "step": int(step), "state": scalars}
    text = json.dumps(head, sort_keys=True, allow_nan=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **{META: np.frombuffer(text.encode(), dtype=np.uint8)}, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:  # a full or read-only disk: the run stops on its output (exit 8), not a traceback
        tmp.unlink(missing_ok=True)
        raise output_error(path, "write checkpoint", exc) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass
    for old in sorted(list_checkpoints(run_dir, role).get(role, {}))[:-KEEP]:
        checkpoint_path(run_dir, role, old).unlink(missing_ok=True)
    return path


def read_checkpoint(path) -> tuple[dict, dict]:
    """(meta, state) of a checkpoint file; NoCheckpoint if it cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z[META]).decode())
            state = _unflatten(meta.pop("state"), z)
    except (OSError, ValueError, KeyError) as exc:
        raise NoCheckpoint(f"cannot read the checkpoint {path}: {exc}") from None
    return meta, state


def read_meta(path) -> dict:
    """The JSON head of a checkpoint (without its state)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z[META]).decode())
    except (OSError, ValueError, KeyError) as exc:
        raise NoCheckpoint(f"cannot read the checkpoint {path}: {exc}") from None
    meta.pop("state", None)
    return meta


# ------------------------------------------------------------------------------------------ the writer
class Checkpointer:
    """A process's checkpoints: ``due(n)`` every ``interval`` steps before the last; ``save`` writes one.

    Holds the role's lock (module doc) from construction to :meth:`close`; ``seconds`` and ``count``
    total the time spent writing (the checkpoint's cost, in the results file's ``time_checkpoint_s``)."""

    def __init__(self, run_dir, role: str, scene, run_id: str, dt: float, n_steps: int, hold: bool = False):
        self.run_dir, self.role, self.run_id = Path(run_dir), role, run_id
        self.dt, self.n_steps = float(dt), int(n_steps)
        self.interval = interval_steps(scene.outputs.checkpoint_interval, dt)
        self.hash = scene_hash(scene)
        self.count, self.seconds, self.bytes = 0, 0.0, 0
        self._lock = None
        if self.interval or hold:  # hold: a resumed process, even one that writes no more checkpoints
            self._lock = hold_lock(self.run_dir, role)

    @property
    def enabled(self) -> bool:
        return self.interval > 0

    def due(self, n: int) -> bool:
        return self.interval > 0 and n % self.interval == 0 and n < self.n_steps

    def save(self, n: int, state: dict, rows: dict[str, int] | None, time_s: float) -> Path:
        t0 = time.perf_counter()
        meta = {"run_id": self.run_id, "scene_hash": self.hash, "dt": self.dt, "n_steps": self.n_steps,
                "time": float(time_s), "rows": rows or {}, "written_at": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                                        time.gmtime())}
        path = write_checkpoint(self.run_dir, self.role, n, state, meta)
        self.seconds += time.perf_counter() - t0
        self.count += 1
        self.bytes = path.stat().st_size
        return path

    def attrs(self) -> dict:
        """Results-file attributes: the interval (steps) and the checkpoints written, with their cost."""
        if not self.interval:
            return {}
        return {"checkpoint_interval_steps": self.interval, "checkpoints_written": self.count,
                "checkpoint_bytes": self.bytes}

    def close(self) -> None:
        if self._lock is not None:
            os.close(self._lock)
            self._lock = None


def hold_lock(run_dir, role: str) -> int:
    """Take the role's advisory lock (``flock``, kept until the fd closes or the process dies)."""
    d = checkpoint_dir(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    fd = os.open(d / f"{role}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise NoCheckpoint(f"another {role} process of this run is running (it holds {d / (role + '.lock')})") from None
    return fd


def lock_held(run_dir, role: str) -> bool:
    """Whether a live process holds the role's lock."""
    p = checkpoint_dir(run_dir) / f"{role}.lock"
    if not p.exists():
        return False
    fd = os.open(p, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)
    return False


# ------------------------------------------------------------------------------------------ resuming
@dataclass
class ResumePlan:
    """What a resumed run restarts from: the scene, the run's id and folder, the common step."""

    scene: Any
    run_id: str
    run_dir: Path
    step: int
    time: float
    paths: dict  # role -> checkpoint path


def common_step(run_dir, roles, run_id: str | None = None) -> tuple[int, dict[str, Path]]:
    """The last step every role of ``roles`` holds a checkpoint of (of the run ``run_id`` when given),
    and those files; NoCheckpoint when there is none."""
    found = list_checkpoints(run_dir)
    steps = None
    for role in roles:
        have = set()
        for step, path in found.get(role, {}).items():
            if run_id is None or read_meta(path).get("run_id") == run_id:
                have.add(step)
        steps = have if steps is None else steps & have
    if not steps:
        held = {r: sorted(found.get(r, {})) for r in roles}
        raise NoCheckpoint(f"{run_dir}: no checkpoint that every process ({', '.join(roles)}) completed "
                           f"(steps held: {held}); was outputs.checkpoint_interval set?")
    n = max(steps)
    return n, {r: found[r][n] for r in roles}


def plan_resume(run_dir, scene, run_id: str) -> ResumePlan:
    """Check that the run can be resumed with ``scene`` (resolved) and find its common step.

    Refuses (NoCheckpoint, exit 6) a run whose processes still run or that has no complete
    checkpoint; (CheckpointMismatch, exit 7) a scene whose hash is not the checkpoints'."""
    run_dir = Path(run_dir)
    for role in scene.roles:
        if lock_held(run_dir, role):
            raise NoCheckpoint(f"{run_dir}: its {role} process is still running (it holds its lock): "
                               "stop the run before resuming it")
    step, paths = common_step(run_dir, scene.roles, run_id)
    want = scene_hash(scene)
    meta = {}
    for role, path in paths.items():
        meta = read_meta(path)
        if meta.get("scene_hash") != want:
            raise CheckpointMismatch(f"{path.name}: written with another scene (hash {str(meta.get('scene_hash'))[:12]}, "
                                     f"this scene's {want[:12]}): a run resumes only with the scene it ran "
                                     f"(RUN/scene.toml; its outputs.dir, outputs.checkpoint_interval and transport "
                                     "may change)")
    return ResumePlan(scene=scene, run_id=run_id, run_dir=run_dir, step=step, time=float(meta.get("time", 0.0)),
                      paths=paths)


def load_for_resume(run_dir, role: str, step: int, scene, run_id: str, dt: float, n_steps: int) -> tuple[dict, dict]:
    """(meta, state) of the role's checkpoint at ``step``, checked against the run it resumes."""
    path = checkpoint_path(run_dir, role, step)
    if not path.is_file():
        raise NoCheckpoint(f"{role}: no checkpoint of step {step} ({path})")
    meta, state = read_checkpoint(path)
    if meta.get("run_id") != run_id:
        raise CheckpointMismatch(f"{path.name}: of run {meta.get('run_id')!r}, not {run_id!r}")
    if meta.get("scene_hash") != scene_hash(scene):
        raise CheckpointMismatch(f"{path.name}: written with another scene")
    if float(meta.get("dt", -1.0)) != float(dt):
        raise CheckpointMismatch(f"{path.name}: written with dt = {meta.get('dt')!r} s, this run's is {dt!r} s")
    if int(meta.get("n_steps", -1)) != int(n_steps):
        raise CheckpointMismatch(f"{path.name}: written for {meta.get('n_steps')} steps, this run has {n_steps}")
    return meta, state


def check_supported(engine, scene, resume_step) -> None:
    """Refuse checkpoints or a resume for an engine that cannot save its state (SceneError)."""
    from common.engine import Restartable

    if (scene.outputs.checkpoint_interval or resume_step is not None) and not isinstance(engine, Restartable):
        raise SceneError("outputs.checkpoint_interval", scene.outputs.checkpoint_interval,
                         f"0 for the {type(engine).__name__} engine (it cannot save its state for a restart)")


def cost_table(run_dir) -> list[dict]:
    """Per process of a run written with checkpoints: the checkpoints written, the size of one, the
    time per checkpoint and per step (s, from the results files' ``time_checkpoint_s``,
    ``time_loop_s``, ``time_steps``) and their ratio."""
    from common.io.results import read_results

    rows = []
    for role in ("dem", "cnem", "interface"):
        path = Path(run_dir) / f"{role}.h5"
        if not path.is_file():
            continue
        a = read_results(path)["attrs"]
        count = int(a.get("checkpoints_written", 0))
        if not count:
            continue
        per_ck = float(a["time_checkpoint_s"]) / count
        per_step = float(a["time_loop_s"]) / int(a["time_steps"])
        rows.append({"role": role, "interval_steps": int(a["checkpoint_interval_steps"]), "checkpoints": count,
                     "bytes": int(a["checkpoint_bytes"]), "checkpoint_s": per_ck, "step_s": per_step,
                     "ratio": per_ck / per_step, "loop_fraction": float(a["time_checkpoint_s"]) / float(a["time_loop_s"])})
    return rows


def main(argv=None) -> int:
    """``python -m common.runtime.checkpoint RUN``: the checkpoints' cost in a run (:func:`cost_table`)."""
    import sys

    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m common.runtime.checkpoint RUN", file=sys.stderr)
        return 2
    rows = cost_table(argv[0])
    print("| process | interval (steps) | checkpoints | size | per checkpoint | per step | ratio | share of the loop |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['role']} | {r['interval_steps']} | {r['checkpoints']} | {describe_bytes(r['bytes'])} | "
              f"{1e3 * r['checkpoint_s']:.2f} ms | {1e3 * r['step_s']:.3f} ms | {r['ratio']:.1f} steps | "
              f"{100 * r['loop_fraction']:.2f} % |")
    return 0 if rows else 1


def describe_bytes(n: int) -> str:
    return f"{n / 2**20:.2f} MiB" if n >= 2**20 else f"{n / 2**10:.1f} KiB"


__all__ = ["CheckpointMismatch", "Checkpointer", "NoCheckpoint", "ResumePlan", "checkpoint_path", "common_step",
           "interval_steps", "list_checkpoints", "load_for_resume", "plan_resume", "read_checkpoint", "scene_hash",
           "write_checkpoint"]


if __name__ == "__main__":
    raise SystemExit(main())
