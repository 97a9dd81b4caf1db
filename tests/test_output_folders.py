"""Output folders that cannot take a run: read-only, on a full disk, an unwritable path.

Each gives a clear error and a documented exit code (docs/results-format.md, ``bdcouple --help``):
2 when it is known before any process starts (nothing created), 8 when the disk fills while the
run writes (the run stopped cleanly, the disk named, every file left readable by a plain
``h5py.File(path, "r")`` with a ``status``, ``bdcouple report`` working on the folder).

The disks are real: tmpfs mounts the test makes and removes itself (root only; skipped with the
reason otherwise). A full disk used to crash h5py (SIGSEGV in HDF5's exit handler, which tried
again to close a file whose close had failed for want of room) and left files whose status flags
were set and whose end of allocation lay beyond their end (unreadable even by a cleared copy).
"""
from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import textwrap
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np
import pytest

BDCOUPLE = [str(Path(sys.executable).parent / "bdcouple")]
if not Path(BDCOUPLE[0]).exists():  # running from a source checkout
    BDCOUPLE = [sys.executable, "-m", "common.cli.main"]

ROLES = ("dem", "cnem", "interface")
SHORT = ["run", "chain1d-step", "--set", "time.duration=2us", "--no-progress"]


@contextmanager
def tmpfs(where: Path, size: str, *options: str):
    """A tmpfs of ``size`` mounted at ``where`` for the block (skip if this user may not mount)."""
    where.mkdir(parents=True, exist_ok=True)
    opts = ",".join([f"size={size}", *options])
    out = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)], capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root in a namespace that allows it): {out.stderr.strip()}")
    try:
        yield where
    finally:
        if subprocess.run(["umount", str(where)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(where)], capture_output=True)  # a process still in it: detach


def run_cli(args, timeout=300):
    return subprocess.run(BDCOUPLE + args, capture_output=True, text=True, timeout=timeout)


def participants_writing_into(run_dir: Path) -> list[int]:
    """pids of bdcouple processes whose command line writes into run_dir (none must be left)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            argv = [a.decode(errors="replace") for a in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")]
        except OSError:
            continue
        if "--out" in argv and argv[argv.index("--out") + 1] == str(run_dir):
            found.append(int(pid))
    return found


def assert_refused_before_start(proc, where: Path, *needles: str):
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "ERROR" in proc.stderr
    for needle in needles:
        assert needle in proc.stderr, proc.stderr[-2000:]
    assert "run estimate" not in proc.stderr  # refused in the preflight, before anything was derived
    assert list(where.iterdir()) == []  # nothing created that a report could take for a run


# ------------------------------------------------------------------------------- before the run


def test_a_read_only_file_system_is_refused_before_the_run(tmp_path):
    with tmpfs(tmp_path / "ro", "1m", "ro") as disk:
        assert_refused_before_start(run_cli(SHORT + ["--run-dir", str(disk / "run")]), disk,
                                    "--run-dir", "Read-only file system (EROFS)")
        assert_refused_before_start(run_cli(SHORT + ["--out", str(disk)]), disk, "--out", "EROFS")


def test_a_full_disk_is_refused_before_the_run(tmp_path):
    """700 kB: less than the smallest run's files and reserves (launcher.MIN_FREE_BYTES)."""
    from common.cli.launcher import MIN_FREE_BYTES

    assert 700 * 1024 < MIN_FREE_BYTES
    with tmpfs(tmp_path / "full", "700k") as disk:
        proc = run_cli(SHORT + ["--run-dir", str(disk / "run")])
        assert_refused_before_start(proc, disk, "ENOSPC", f"tmpfs at {disk}", "700.0 KiB free of 700.0 KiB")


def test_an_unwritable_path_is_refused_before_the_run(tmp_path):
    (tmp_path / "a-file").write_text("not a folder")
    proc = run_cli(SHORT + ["--run-dir", str(tmp_path / "a-file" / "run")])
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert "exists and is not a folder" in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]
    proc = run_cli(SHORT + ["--set", f'outputs.dir="{tmp_path / ("x" * 300)}"'])
    assert proc.returncode == 2 and "File name too long (ENAMETOOLONG)" in proc.stderr, proc.stderr[-2000:]


def test_check_output_dir_names_the_disk_and_leaves_nothing(tmp_path):
    from common.cli.launcher import check_output_dir
    from common.errors import SceneError

    check_output_dir(tmp_path / "new" / "run")  # a folder that can be made: accepted, not made
    assert list(tmp_path.iterdir()) == []
    with tmpfs(tmp_path / "small", "512k") as disk:
        with pytest.raises(SceneError) as err:
            check_output_dir(disk / "run", "outputs.dir")
        assert err.value.field == "outputs.dir" and "ENOSPC" in str(err.value) and f"tmpfs at {disk}" in str(err.value)


# ------------------------------------------------------------------------------- while the run writes

WRITER = textwrap.dedent("""
    import sys, numpy as np
    from common.io.results import ResultFile, OutputError
    rf = ResultFile(sys.argv[1], "dem", {"run_id": "full-disk"})
    rf.series("time"); rf.series("v", shape=(200,)); rf.series("step", dtype="i8")
    rf.start()
    n = 0
    try:
        for n in range(100000):
            with rf.row():
                rf.append("time", n * 0.5); rf.append("v", np.full(200, float(n))); rf.append("step", n)
            if n % 7 == 0:
                rf.flush()
    except OutputError as exc:
        print("OutputError at", n, exc)
        rf.close({"status": "error", "error": str(exc)})
        sys.exit(8)
    sys.exit(0)
""")


def test_a_results_file_on_a_full_disk_stops_cleanly_and_stays_readable(tmp_path):
    """A writer filling a 700 kB tmpfs: an OutputError naming ENOSPC and the disk, then a normal exit
    (no SIGSEGV), a file a plain h5py opens, with status "error" and every series cut to the rows
    committed, each row the one appended (row n holds n)."""
    with tmpfs(tmp_path / "disk", "700k") as disk:
        path = disk / "dem.h5"
        proc = subprocess.run([sys.executable, "-c", WRITER, str(path)], capture_output=True, text=True,
                              timeout=120, cwd=Path(__file__).resolve().parents[1])
        assert proc.returncode == 8, (proc.returncode, proc.stdout[-1000:], proc.stderr[-2000:])
        assert "No space left on device (ENOSPC)" in proc.stdout and f"tmpfs at {disk}" in proc.stdout
        with h5py.File(path, "r") as f:  # plain: no status flags left
            assert f.attrs["status"] == "error" and "ENOSPC" in f.attrs["error"]
            n = f["time"].shape[0]
            assert n > 50  # rows before the disk filled are kept (700 kB hold a few hundred)
            assert f["v"].shape == (n, 200) and f["step"].shape == (n,)
            assert int(f["_committed_rows"][0]) == n
            np.testing.assert_array_equal(f["step"][()], np.arange(n))  # each row the one written
            np.testing.assert_array_equal(f["time"][()], 0.5 * np.arange(n))
            np.testing.assert_array_equal(f["v"][()][:, 0], np.arange(n, dtype=float))
        assert not any(p.name.endswith(".reserve") for p in disk.iterdir())


def test_the_run_index_is_replaced_whole_or_not_at_all(tmp_path):
    from common.io.results import OutputError, read_run_index, write_run_index

    with tmpfs(tmp_path / "disk", "256k") as disk:
        run = disk / "run"
        write_run_index(run, {}, "name = 'a'\n", {"status": "running", "run_id": "r1"})
        filler = disk / "filler"
        fd = os.open(filler, os.O_WRONLY | os.O_CREAT)  # fill what is left, to the last page the tmpfs gives
        try:
            while os.write(fd, b"\0" * 4096):
                pass
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
        finally:
            os.close(fd)
        with pytest.raises(OutputError, match="ENOSPC"):
            write_run_index(run, {}, "name = 'a'\n" + "# x\n" * 50000, {"status": "ok", "run_id": "r1"})
        assert read_run_index(run) == {"format_version": 1, "status": "running", "run_id": "r1"}
        assert (run / "scene.toml").read_text() == "name = 'a'\n"
        assert sorted(p.name for p in run.iterdir()) == ["run.h5", "scene.toml"]  # no temporary left


def test_a_disk_that_fills_during_the_run_stops_it_with_exit_8(tmp_path):
    """chain1d-step over 100 us writes ~3.5 MB; on a 2 MiB tmpfs (over the preflight's floor) the
    disk fills after ~3 000 of its 7 180 steps."""
    with tmpfs(tmp_path / "disk", "2m") as disk:
        run = disk / "run"
        proc = run_cli(["run", "chain1d-step", "--set", "time.duration=100us", "--no-progress",
                        "--run-dir", str(run)], timeout=600)
        assert proc.returncode == 8, proc.stderr[-3000:]
        assert "Traceback" not in proc.stderr and "SIGSEGV" not in proc.stderr, proc.stderr[-3000:]
        assert "No space left on device (ENOSPC)" in proc.stderr and f"tmpfs at {disk}" in proc.stderr
        assert participants_writing_into(run) == []
        assert not any(p.name.endswith(".reserve") for p in run.iterdir())
        steps = {}
        for role in ROLES:
            with h5py.File(run / f"{role}.h5", "r") as f:  # plain h5py, no SWMR flag left
                assert f.attrs["status"] == "error", role
                assert "ENOSPC" in f.attrs["error"], (role, f.attrs["error"])  # its own, or the culprit's
                lengths = {}

                def visit(name, obj, lengths=lengths):
                    if isinstance(obj, h5py.Dataset) and obj.maxshape and obj.maxshape[0] is None:
                        group = name.split("/")[0] if name.split("/")[0] in ("fields", "multipliers") else "record"
                        lengths.setdefault(group, set()).add(obj.shape[0])

                f.visititems(visit)
                assert all(len(ns) == 1 for ns in lengths.values()), (role, lengths)  # records whole
                steps[role] = f["step"][()]
                n_steps = int(f.attrs["n_steps"])
            assert len(steps[role]) > 10 and steps[role][-1] < n_steps  # rows before the disk filled; cut short
            np.testing.assert_array_equal(np.diff(steps[role]), np.diff(steps[role])[0])  # no row lost or repeated
        with h5py.File(run / "run.h5", "r") as f:
            index = dict(f.attrs)
        assert index["status"] == "error" and index["failed_role"] in ROLES
        assert "ENOSPC" in index["failure"] and f"tmpfs at {disk}" in index["failure"]
        out = run_cli(["report", str(run), "--json"], timeout=120)
        assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-3000:]
        s = json.loads(out.stdout)
        assert s["run_status"] == "error" and s["failed_role"] == index["failed_role"]
        assert "ENOSPC" in s["failure"] and 0 < s["stopped_at_step"] < s["n_steps"]
