"""Tests of common.io.results: round trip, errors, run index, and real crash safety (SIGKILL)."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from common.errors import BdcoupleError
from common.io import results
from common.io.results import ResultFile, ResultsError, read_results, read_run, write_run_index

REPO = Path(__file__).resolve().parents[1]


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _spawn(tmp_path: Path, code: str, *args: str) -> subprocess.Popen:
    script = tmp_path / "child.py"
    script.write_text(textwrap.dedent(code), encoding="utf-8")
    return subprocess.Popen([sys.executable, str(script), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_child_env(), cwd=str(tmp_path))


def _read_line(proc: subprocess.Popen, timeout: float = 60.0) -> str:
    """Next stdout line of the child (fails the test instead of hanging if the child dies)."""
    deadline = time.monotonic() + timeout
    line = proc.stdout.readline()
    if not line:
        proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        pytest.fail(f"child exited early (rc={proc.returncode}): {proc.stderr.read()}")
    return line.strip()


def _sigkill(proc: subprocess.Popen) -> None:
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def _h5py_probe(path: Path, **kwargs) -> str:
    """Try h5py.File(path, "r", **kwargs) in a separate interpreter (tests do not import h5py): 'ok' or the error."""
    code = ("import sys, h5py\n"
            "try:\n"
            f"    h5py.File(sys.argv[1], 'r', **{kwargs!r}).close(); print('ok')\n"
            "except OSError as e:\n"
            "    print('error:', e)\n")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True,
                         env=_child_env(), timeout=60)
    return out.stdout.strip()


# --------------------------------------------------------------------------- round trip


def test_round_trip_attrs_static_series(tmp_path):
    rng = np.random.default_rng(1234)
    x = np.sort(rng.uniform(0.0, 1.0, 50))
    vel = rng.normal(size=(600, 3))
    u = rng.normal(size=(7, 50))
    path = tmp_path / "sub" / "dem.h5"
    attrs = {"run_id": "r1", "dt": 1e-7, "n_steps": 600, "model": "coupled", "dim": 1,
             "material": {"E": 2.1e11, "rho": 7800}, "flags": [1, 2, 3], "tags": ["a", "bé"], "absent": None}
    with ResultFile(path, "dem", attrs) as rf:
        rf.static("fields/x", x, {"units": "m"})
        rf.static("checkpoints/names", ["DemCheckPoint", "Mid", "End"])
        rf.series("time", attrs={"units": "s"})
        rf.series("step", dtype="i8")
        rf.series("checkpoints/velocity", shape=(3,))
        rf.series("fields/u", shape=(50,))
        rf.start()
        buf = np.zeros(3)
        for i in range(600):
            rf.append("time", i * 1e-7)
            rf.append("step", i)
            buf[:] = vel[i]            # the caller reuses its array: rows must be copies
            rf.append("checkpoints/velocity", buf)
            if i % 100 == 0 and i // 100 < 7:
                rf.append("fields/u", u[i // 100])
        assert rf.rows("time") == 600 and rf.rows("fields/u") == 6
    data = read_results(path)
    a = data["attrs"]
    assert a["role"] == "dem" and a["run_id"] == "r1" and a["dt"] == 1e-7 and a["n_steps"] == 600
    assert a["material"] == {"E": 2.1e11, "rho": 7800}          # dict values JSON-encoded, decoded back
    assert list(a["flags"]) == [1, 2, 3] and list(a["tags"]) == ["a", "bé"]
    assert "absent" not in a
    assert a["status"] == "ok"                                    # clean exit of the context manager
    np.testing.assert_array_equal(data["fields/x"], x)
    assert list(data["checkpoints/names"]) == ["DemCheckPoint", "Mid", "End"]
    np.testing.assert_array_equal(data["time"], np.arange(600) * 1e-7)
    np.testing.assert_array_equal(data["step"], np.arange(600))
    assert data["step"].dtype.kind == "i"
    np.testing.assert_array_equal(data["checkpoints/velocity"], vel)
    assert data["fields/u"].shape == (6, 50)
    np.testing.assert_array_equal(data["fields/u"], u[:6])
    assert data["dataset_attrs"]["fields/x"] == {"units": "m"}
    assert data["dataset_attrs"]["time"] == {"units": "s"}


def test_close_final_attrs_and_idempotent(tmp_path):
    path = tmp_path / "cnem.h5"
    rf = ResultFile(path, "cnem", {"dt": 2e-7})
    rf.series("energy/kinetic")
    rf.start()
    for i in range(10):
        rf.append("energy/kinetic", float(i))
    rf.close({"status": "ok", "wall_time_s": 3.25, "error": ""})
    rf.close({"status": "error"})                 # idempotent: ignored
    assert rf.closed
    data = read_results(path)
    assert data["attrs"]["status"] == "ok" and data["attrs"]["wall_time_s"] == 3.25
    np.testing.assert_array_equal(data["energy/kinetic"], np.arange(10.0))


def test_context_manager_records_error(tmp_path):
    path = tmp_path / "interface.h5"
    with pytest.raises(RuntimeError):
        with ResultFile(path, "interface", {}) as rf:
            rf.series("residual")
            rf.start()
            rf.append("residual", 1e-9)
            raise RuntimeError("boom")
    data = read_results(path)
    assert data["attrs"]["status"] == "error"
    assert "boom" in data["attrs"]["error"]
    np.testing.assert_array_equal(data["residual"], [1e-9])


def test_usage_errors(tmp_path):
    rf = ResultFile(tmp_path / "e.h5", "dem", {})
    rf.series("checkpoints/velocity", shape=(2,))
    with pytest.raises(ResultsError, match="already exists"):
        rf.series("checkpoints/velocity", shape=(2,))
    with pytest.raises(ResultsError, match="reserved"):
        rf.static("attrs", [1])
    with pytest.raises(ResultsError, match="dtype"):
        rf.series("names", dtype="U4")
    rf.start()
    with pytest.raises(ResultsError, match="not declared"):
        rf.append("energy/kinetic", 1.0)
    with pytest.raises(ResultsError, match=r"shape \(2,\)"):
        rf.append("checkpoints/velocity", [1.0, 2.0, 3.0])
    with pytest.raises(ResultsError, match="after start"):
        rf.series("late")
    with pytest.raises(ResultsError, match="after start"):
        rf.static("late", [1])
    rf.close()
    with pytest.raises(ResultsError, match="closed"):
        rf.append("checkpoints/velocity", [1.0, 2.0])
    assert issubclass(ResultsError, BdcoupleError)


def test_read_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.h5"):
        read_results(tmp_path / "nope.h5")
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"this is not an HDF5 file" * 10)
    with pytest.raises(ResultsError, match="bad.h5"):
        read_results(bad)


def test_lookup3_matches_hdf5_superblock_checksum(tmp_path):
    """The checksum used to clear status flags is the one HDF5 wrote (superblock v3, 8-byte offsets)."""
    path = tmp_path / "c.h5"
    ResultFile(path, "dem", {"x": 1}).close()
    raw = path.read_bytes()[:48]
    assert raw[:8] == b"\x89HDF\r\n\x1a\n" and raw[8] in (2, 3)
    assert results._lookup3(raw[:44]) == int.from_bytes(raw[44:48], "little")
    assert results.superblock_status_flags(path) == 0


# --------------------------------------------------------------------------- run index


def test_run_index_round_trip_and_move(tmp_path):
    run = tmp_path / "runs" / "r42"
    for role in ("dem", "cnem", "interface"):
        with ResultFile(run / f"{role}.h5", role, {"run_id": "r42"}) as rf:
            rf.series("time")
            rf.start()
            rf.append("time", 0.0)
            rf.append("time", 1e-7)
    scene = '[scene]\nname = "bar 1D"\n\n[load]\nkind = "packet"\n'
    files = {"dem": "dem.h5", "cnem": run / "cnem.h5", "interface": str((run / "interface.h5").resolve())}
    index = write_run_index(run, files, scene, {"model": "coupled", "source_side": "dem", "steps": 2,
                                                "dt": 1e-7, "load_kind": "packet", "bridge_x0": 0.45})
    assert index == run / "run.h5" and index.is_file()
    assert (run / "scene.toml").read_text(encoding="utf-8") == scene
    moved = tmp_path / "elsewhere" / "r42"
    shutil.move(str(run), str(moved))           # links are relative: the folder can be moved
    data = read_run(moved)
    assert data["attrs"]["model"] == "coupled" and data["attrs"]["bridge_x0"] == 0.45
    assert "scene" not in data["attrs"] and data["scene"] == scene
    assert sorted(data["roles"]) == ["cnem", "dem", "interface"] and data["missing_roles"] == []
    for role in ("dem", "cnem", "interface"):
        assert data[role]["attrs"]["role"] == role
        np.testing.assert_array_equal(data[role]["time"], [0.0, 1e-7])


def test_run_index_missing_pieces(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_such_run"):
        read_run(tmp_path / "no_such_run")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="run.h5"):
        read_run(tmp_path / "empty")
    run = tmp_path / "ref"
    with ResultFile(run / "dem.h5", "dem", {}) as rf:
        rf.series("time")
    write_run_index(run, {"dem": "dem.h5", "cnem": "cnem.h5"}, "", {"model": "dem"})
    data = read_run(run)
    assert data["roles"] == ["dem"] and data["missing_roles"] == ["cnem"]
    assert data["dem"]["time"].shape == (0,)


# --------------------------------------------------------------------------- crash safety

_WRITER = """
    import sys, numpy as np
    from common.io.results import ResultFile
    path, flush_every = sys.argv[1], int(sys.argv[2])
    rf = ResultFile(path, "dem", {"run_id": "crash", "dt": 1e-7, "model": "coupled", "dim": 1})
    rf.static("checkpoints/names", ["DemCheckPoint", "A", "B"])
    rf.static("fields/x", np.linspace(0.0, 1.0, 64))
    rf.series("time"); rf.series("step", dtype="i8")
    rf.series("checkpoints/velocity", shape=(3,)); rf.series("energy/kinetic")
    rf.series("fields/time"); rf.series("fields/v", shape=(64,))
    rf.start()
    x = np.linspace(0.0, 1.0, 64)
    i = 0
    while True:                                   # until SIGKILL; no sleep: the kill may land mid-flush
        rf.append("time", i * 1e-7); rf.append("step", i)
        rf.append("checkpoints/velocity", [np.sin(0.01 * i), i, -2.0 * i])
        rf.append("energy/kinetic", 0.5 * i * i)
        if i % 10 == 0:
            rf.append("fields/time", i * 1e-7); rf.append("fields/v", np.cos(x + i))
        i += 1
        if i % flush_every == 0:
            rf.flush()
            print(i, flush=True)                  # every row < i is on disk
"""


def _expected_rows(n: int) -> dict[str, np.ndarray]:
    i = np.arange(n)
    return {"time": i * 1e-7, "step": i,
            "checkpoints/velocity": np.stack([np.sin(0.01 * i), i, -2.0 * i], axis=1),
            "energy/kinetic": 0.5 * i * i}


def _check_prefix(data: dict, name: str, expected: np.ndarray, reported: int) -> None:
    got = data[name]
    assert got.shape[0] >= reported, f"{name}: {got.shape[0]} rows on disk < {reported} reported flushed"
    np.testing.assert_array_equal(got[:reported], expected[:reported])
    extra = got[reported:]                       # flushed after the last line the parent read, or half-written
    exp_extra = expected[reported:reported + extra.shape[0]]
    if extra.size and got.dtype.kind == "f":
        ok = (extra == exp_extra) | np.isnan(extra)    # exact values or the NaN fill value, never garbage
        assert ok.all(), f"{name}: corrupt rows after the reported ones"


def test_sigkill_mid_run_keeps_flushed_rows(tmp_path):
    path = tmp_path / "dem.h5"
    proc = _spawn(tmp_path, _WRITER, str(path), "37")
    try:
        reported = 0
        for _ in range(40):                      # at least 40 flushes = 1480 rows before the kill
            reported = int(_read_line(proc))
    finally:
        _sigkill(proc)
    assert reported >= 40 * 37
    # What a reader meets: the superblock still says "open for SWMR writing" ...
    flags = results.superblock_status_flags(path)
    assert flags is not None and flags & 0x04 and flags & 0x01
    # ... so a plain read-only open fails, and locking=False does not help; an SWMR reader open works.
    assert _h5py_probe(path).startswith("error:") and "already open" in _h5py_probe(path)
    assert _h5py_probe(path, locking=False).startswith("error:")
    assert _h5py_probe(path, swmr=True) == "ok"
    data = read_results(path)
    assert data["attrs"]["run_id"] == "crash" and "status" not in data["attrs"]
    assert list(data["checkpoints/names"]) == ["DemCheckPoint", "A", "B"]
    for name, exp in _expected_rows(reported + 100000).items():
        _check_prefix(data, name, exp, reported)
    n_fields = (reported + 9) // 10               # rows i = 0, 10, 20, ... < reported
    assert data["fields/v"].shape[0] >= n_fields
    x = np.linspace(0.0, 1.0, 64)
    np.testing.assert_array_equal(data["fields/v"][:n_fields],
                                  np.cos(x[None, :] + 10 * np.arange(n_fields)[:, None]))
    # the reader did not modify the file
    assert results.superblock_status_flags(path) == flags


_AUTO_FLUSH_WRITER = """
    import sys, time
    from common.io.results import FLUSH_SECONDS, ResultFile
    rf = ResultFile(sys.argv[1], "cnem", {})
    rf.series("a"); rf.series("b")
    rf.start()
    for i in range(300):                          # > FLUSH_ROWS rows: flushed by append itself
        rf.append("a", i)
    print("rows", flush=True)
    for i in range(5):
        rf.append("b", i)                         # 5 rows buffered, no row threshold reached
    time.sleep(FLUSH_SECONDS + 0.2)
    rf.append("b", 5)                             # first append after FLUSH_SECONDS: flushes all 6
    print("time", flush=True)
    time.sleep(600)
"""


def test_automatic_flush_by_rows_and_time(tmp_path):
    path = tmp_path / "cnem.h5"
    proc = _spawn(tmp_path, _AUTO_FLUSH_WRITER, str(path))
    try:
        assert _read_line(proc) == "rows"
        assert _read_line(proc) == "time"
    finally:
        _sigkill(proc)
    data = read_results(path)
    assert data["a"].shape[0] >= results.FLUSH_ROWS
    np.testing.assert_array_equal(data["a"], np.arange(data["a"].shape[0], dtype=float))
    np.testing.assert_array_equal(data["b"], np.arange(6.0))


_EARLY_DEATH_WRITER = """
    import sys, time
    from common.io.results import ResultFile
    rf = ResultFile(sys.argv[1], "interface", {"cond_A": 12.5})
    rf.static("checkpoints/names", ["X"])
    rf.series("residual")
    rf.flush()                                    # metadata on disk, but SWMR mode never switched on
    print("ready", flush=True)
    time.sleep(600)
"""


def test_sigkill_before_start_is_still_readable(tmp_path):
    path = tmp_path / "interface.h5"
    proc = _spawn(tmp_path, _EARLY_DEATH_WRITER, str(path))
    try:
        assert _read_line(proc) == "ready"
    finally:
        _sigkill(proc)
    flags = results.superblock_status_flags(path)
    assert flags == 0x01                          # "open for write", no SWMR flag
    assert _h5py_probe(path, swmr=True).startswith("error:")   # an SWMR reader is refused here
    data = read_results(path)                     # read through a copy with cleared flags
    assert data["attrs"]["cond_A"] == 12.5 and data["attrs"]["role"] == "interface"
    assert list(data["checkpoints/names"]) == ["X"] and data["residual"].shape == (0,)
    assert results.superblock_status_flags(path) == 0x01      # original untouched


def test_read_while_writer_alive(tmp_path):
    """A live SWMR writer's file can be read at any time and holds every reported row."""
    path = tmp_path / "dem.h5"
    proc = _spawn(tmp_path, _WRITER, str(path), "50")
    try:
        for _ in range(5):
            reported = int(_read_line(proc))
        data = read_results(path)
        for name, exp in _expected_rows(reported + 100000).items():
            _check_prefix(data, name, exp, reported)
    finally:
        _sigkill(proc)


def test_rows_past_the_committed_count_are_dropped(tmp_path):
    """A writer killed between a series' resize and its data leaves trailing fill rows (0 for an int step
    series, indistinguishable from data); the committed-row count written after each flush's data lets
    the reader drop them. Simulated: the step series grown by 5 rows behind the writer's back."""
    path = tmp_path / "cnem.h5"
    rf = ResultFile(path, "cnem")
    rf.series("step", dtype="i8")
    rf.series("time")
    rf.start()
    for i in range(7):
        rf.append("step", i + 1)
        rf.append("time", 1e-6 * (i + 1))
    rf.flush()
    rf._series["step"].resize(12, axis=0)        # the extent reached the disk, the data did not
    rf.close()
    data = read_results(path)
    np.testing.assert_array_equal(data["step"], np.arange(1, 8))
    assert data["time"].shape == (7,)
    assert results.COMMITTED not in data and results.COMMITTED not in data["dataset_attrs"]
