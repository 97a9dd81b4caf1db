"""Helpers of the tests that start the processes of a run by hand (tests/test_hand_started.py,
tests/test_multihost.py): the README's recipe, the processes (ended by PID), the results compared."""
from __future__ import annotations

import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BDCOUPLE = [str(Path(sys.executable).parent / "bdcouple")]
if not Path(BDCOUPLE[0]).exists():  # running from a source checkout
    BDCOUPLE = [sys.executable, "-m", "common.cli.main"]
ROLES = ("interface", "dem", "cnem")


def readme_recipe(section: str = "## Several hosts") -> list[list[str]]:
    """The command lines of the first ``sh`` block under ``section`` of the README, comments dropped."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    part = text[text.index(section):]
    block = re.search(r"```sh\n(.*?)```", part, re.S)
    assert block, f"no sh block under {section!r} in README.md"
    return [shlex.split(line, comments=True) for line in block.group(1).splitlines()
            if shlex.split(line, comments=True)]


def write_scene(folder: Path, name: str, file: str = "s.toml", overrides: dict[str, str] | None = None) -> Path:
    """A built-in scene's text written to ``folder/file`` (the recipe's ``s.toml``); ``overrides``
    {"section.key": "value"} are applied by `bdcouple check` (the resolved TOML it prints)."""
    args = ["check", name] if overrides else ["scenes", "show", name]
    for k, v in (overrides or {}).items():
        args += ["--set", f"{k}={v}"]
    out = subprocess.run(BDCOUPLE + args, capture_output=True, text=True, timeout=120, check=True)
    path = folder / file
    path.write_text(out.stdout, encoding="utf-8")
    return path


def launcher_run(scene: Path, run_dir: Path, timeout: float = 300) -> None:
    """The same scene by `bdcouple run` (peers on loopback): the reference results."""
    out = subprocess.run(BDCOUPLE + ["run", str(scene), "--run-dir", str(run_dir), "--no-progress"],
                         capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr[-3000:]


def datasets(path: Path) -> dict[str, np.ndarray]:
    """Every dataset of a results file but the bookkeeping ones (names starting with '_')."""
    found: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: found.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset)
                     and not n.startswith("_") else None)
    return found


def assert_same_results(run: Path, reference: Path, roles=ROLES) -> int:
    """Every role's file of ``run`` has status ok and the datasets of ``reference``, bit for bit (the
    kernels are deterministic and the messages carry float64 unchanged). Returns how many were compared."""
    n = 0
    for role in roles:
        with h5py.File(run / f"{role}.h5", "r") as f:
            assert f.attrs["status"] == "ok", (role, f.attrs.get("error"))
        a, b = datasets(run / f"{role}.h5"), datasets(reference / f"{role}.h5")
        assert sorted(a) == sorted(b), (role, sorted(set(a) ^ set(b)))
        for name in a:
            assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, (role, name)
            assert np.array_equal(a[name], b[name], equal_nan=a[name].dtype.kind == "f"), (role, name)
            n += 1
    return n


class Processes:
    """Processes started by a test, each ended by its PID at the end (SIGTERM, then SIGKILL)."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def start(self, name: str, argv: list[str], log: Path, cwd: Path | None = None, env=None) -> subprocess.Popen:
        self.logs[name] = log
        with open(log, "wb") as fh:
            proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, cwd=cwd, env=env)
        self.procs[name] = proc
        return proc

    def wait(self, names, timeout: float) -> dict[str, int | None]:
        """Exit codes of ``names`` once all have exited or ``timeout`` s passed (None: still running)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and any(self.procs[n].poll() is None for n in names):
            time.sleep(0.05)
        return {n: self.procs[n].poll() for n in names}

    def log(self, name: str) -> str:
        return self.logs[name].read_text(errors="replace")

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
