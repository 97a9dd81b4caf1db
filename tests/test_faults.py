"""Faults over the real processes on loopback: a process stopped (SIGSTOP), killed or signalled,
and the launcher itself signalled or killed.

Each case starts ``bdcouple run`` on a run far longer than the test (~57 000 steps), signals
one process while it steps and checks what the issue asks of every stop: the culprit named
(never a process that only reported another's death), no process left, every file readable by
a plain ``h5py.File(path, "r")`` with a ``status``, every series of a record the same length,
and run.h5 saying how the run ended. No timed assertions: the detection time is printed
(``pytest tests/test_faults.py -s``) and given in docs/protocol.md; what is asserted is the
mechanism (the culprit's failure reason names the lease and its stopped state, which waiting
for exit codes cannot give; the survivors' files say they were stopped by a signal, before the
run's end).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_integration import processes_of

pytestmark = pytest.mark.integration

BDCOUPLE = [str(Path(sys.executable).parent / "bdcouple")]
if not Path(BDCOUPLE[0]).exists():  # running from a source checkout
    BDCOUPLE = [sys.executable, "-m", "common.cli.main"]

ROLES = ("dem", "cnem", "interface")
LONG_RUN = ["chain1d-step", "--set", "time.duration=800us"]  # ~57 000 steps, ~25 s alone: never ends in a test
GONE_LIMIT = 30.0  # s: a deadlock guard for waits, not a speed bound (the figures are printed)


# processes_of: tests/test_integration.py's (pid of each participant writing into a run folder)


def start_and_signal(run: Path, victim: str, sig: signal.Signals):
    """Start the long run, signal ``victim`` (a role or "launcher") once it steps; return
    (launcher exit code, its stderr, seconds from the signal to the launcher's exit, seconds
    from the signal until no participant was left)."""
    proc = subprocess.Popen(BDCOUPLE + ["run", *LONG_RUN, "--run-dir", str(run), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pids: dict[str, int] = {}
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            pids = processes_of(run)
            if len(pids) == 3 and (run / "interface.h5").exists():
                break
            time.sleep(0.1)
        assert len(pids) == 3, f"processes found: {pids}"
        time.sleep(1.5)  # let it step for a while
        os.kill(proc.pid if victim == "launcher" else pids[victim], sig)
        t_sig = time.monotonic()
        if victim == "launcher":
            while processes_of(run) and time.monotonic() - t_sig < GONE_LIMIT:
                time.sleep(0.05)
            gone = time.monotonic() - t_sig
            _, err = proc.communicate(timeout=GONE_LIMIT)
            exited = time.monotonic() - t_sig
        else:
            _, err = proc.communicate(timeout=GONE_LIMIT)
            exited = time.monotonic() - t_sig
            while processes_of(run) and time.monotonic() - t_sig < GONE_LIMIT:
                time.sleep(0.05)
            gone = time.monotonic() - t_sig
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in processes_of(run).values():  # only the processes this test started (its run folder)
            os.kill(pid, signal.SIGKILL)
    print(f"\n{victim} {sig.name}: launcher exit {proc.returncode} after {exited:.2f} s, "
          f"no process left after {gone:.2f} s")
    return proc.returncode, err, exited, gone


def check_files(run: Path) -> dict[str, dict]:
    """Every process file opens with plain h5py (no SWMR flag left), has a status, and each record's
    series have one length (the per-step ones, the field snapshots, the multipliers); returns the
    root attributes of each."""
    out = {}
    for role in ROLES:
        with h5py.File(run / f"{role}.h5", "r") as f:
            attrs = dict(f.attrs)
            assert "status" in attrs, role
            lengths: dict[str, set] = {}

            def visit(name, obj):
                if isinstance(obj, h5py.Dataset) and obj.maxshape and obj.maxshape[0] is None:
                    group = name.split("/")[0] if name.split("/")[0] in ("fields", "multipliers") else "record"
                    lengths.setdefault(group, set()).add(obj.shape[0])

            f.visititems(visit)
            for group, ns in lengths.items():
                assert len(ns) == 1, f"{role}: the {group} series have lengths {sorted(ns)}"
            assert lengths["record"].pop() > 10, role  # rows written before the stop are there
            attrs["_rows"] = f["step"].shape[0]
        out[role] = attrs
    return out


def report(run: Path) -> dict:
    """``bdcouple report RUN --json`` of a stopped run: it works (exit 0, no traceback)."""
    out = subprocess.run(BDCOUPLE + ["report", str(run), "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-3000:]
    return json.loads(out.stdout)


def run_index(run: Path) -> dict:
    with h5py.File(run / "run.h5", "r") as f:
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}


def _check_hung(tmp_path, victim):
    run = tmp_path / "run"
    code, err, exited, gone = start_and_signal(run, victim, signal.SIGSTOP)
    assert code == 4, err[-2000:]
    # named from the liveliness lease and the process state, not from the exit codes
    assert f"participant '{victim}' failed (hung: its liveliness lease expired, the process is stopped)" in err, \
        err[-2000:]
    files = check_files(run)
    index = run_index(run)
    assert index["status"] == "error" and index["failed_role"] == victim
    assert index["failure"].startswith("hung")
    # the stopped process was continued and stopped cleanly: its own file says so
    assert "stopped by SIGTERM" in files[victim]["error"]
    assert all(files[r]["status"] == "error" for r in ROLES)


@pytest.mark.parametrize("victim", ["dem", "interface"])
def test_a_stopped_process_is_named_and_every_process_goes(tmp_path, victim):
    _check_hung(tmp_path, victim)


@pytest.mark.slow
def test_a_stopped_cnem_is_named(tmp_path):
    _check_hung(tmp_path, "cnem")


def _check_launcher(tmp_path, sig):
    run = tmp_path / "run"
    code, err, exited, gone = start_and_signal(run, "launcher", sig)
    assert code == (-signal.SIGKILL if sig == signal.SIGKILL else 128 + sig), err[-2000:]
    assert processes_of(run) == {}
    files = check_files(run)
    for role in ROLES:  # each stopped on a signal (parent-death or the launcher's), long before the run's end
        assert files[role]["status"] == "error" and "stopped by SIG" in files[role]["error"], files[role]
        assert files[role]["_rows"] < files[role]["n_steps"] / 10  # ~1 step in 10 is a row
    if sig != signal.SIGKILL:
        index = run_index(run)
        assert index["status"] == "interrupted" and sig.name in index["failure"]
    else:  # the launcher died: run.h5 is the one it wrote at the start; the report says it was cut short
        assert run_index(run)["status"] == "running"
        s = report(run)
        assert s["run_status"] == "interrupted"
        assert 0 < s["stopped_at_step"] < s["n_steps"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=lambda s: s.name)
def test_the_launcher_leaves_no_orphans(tmp_path, sig):
    _check_launcher(tmp_path, sig)


@pytest.mark.slow
def test_the_launcher_on_sighup_leaves_no_orphans(tmp_path):
    _check_launcher(tmp_path, signal.SIGHUP)


def _check_signalled(tmp_path, victim, sig):
    run = tmp_path / "run"
    code, err, exited, gone = start_and_signal(run, victim, sig)
    assert code == 4, err[-2000:]
    assert f"participant '{victim}' failed" in err, err[-2000:]
    files = check_files(run)
    index = run_index(run)
    assert index["status"] == "error" and index["failed_role"] == victim
    if sig == signal.SIGKILL:  # the launcher gave the killed writer's file its status
        assert "killed by signal SIGKILL" in files[victim]["error"]
    else:
        assert f"stopped by {sig.name}" in files[victim]["error"]
    s = report(run)  # where and why it stopped, never "ok"
    assert s["run_status"] == "error" and s["failed_role"] == victim
    assert s["failure"] == index["failure"] and s["status"][victim] == "error"
    assert 0 < s["stopped_at_step"] < s["n_steps"] and s["stopped_at_time"] > 0


def test_a_killed_dem_leaves_readable_files(tmp_path):
    _check_signalled(tmp_path, "dem", signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.parametrize("victim", ROLES)
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGHUP], ids=lambda s: s.name)
def test_a_signalled_process_is_named(tmp_path, victim, sig):
    _check_signalled(tmp_path, victim, sig)


def test_a_run_folder_holding_a_run_is_refused_without_force(tmp_path):
    run = tmp_path / "run"
    short = ["run", "chain1d-step", "--set", "time.duration=2us", "--run-dir", str(run), "--no-progress"]
    first = subprocess.run(BDCOUPLE + short, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    before = run_index(run)["run_id"]
    again = subprocess.run(BDCOUPLE + short, capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "--force" in again.stderr, again.stderr[-2000:]
    assert run_index(run)["run_id"] == before  # untouched
    forced = subprocess.run(BDCOUPLE + short + ["--force"], capture_output=True, text=True, timeout=300)
    assert forced.returncode == 0, forced.stderr[-2000:]
    assert run_index(run)["run_id"] != before and run_index(run)["status"] == "ok"
    assert report(run)["run_status"] == "ok"


def test_a_record_is_flushed_whole_or_not_at_all(tmp_path, monkeypatch):
    """ResultFile.row(): no automatic flush between two series of a record (it tore the last row of
    a killed writer's file), and a record cut by an exception (a stop signal) is dropped whole."""
    from common.io import results

    monkeypatch.setattr(results, "FLUSH_SECONDS", 0.0)  # every append would flush outside a record
    f = results.ResultFile(tmp_path / "x.h5", "dem", {})
    for name in ("time", "a", "b"):
        f.series(name)
    f.start()
    for i in range(5):
        with f.row():
            for name in ("time", "a", "b"):
                f.append(name, float(i))
                on_disk = {n: f._series[n].shape[0] for n in ("time", "a", "b")}
                assert len(set(on_disk.values())) == 1, on_disk  # the disk holds whole records only
    with pytest.raises(KeyboardInterrupt):
        with f.row():
            f.append("time", 5.0)
            raise KeyboardInterrupt  # what a stop signal between two series looks like
    f.close({"status": "error"})
    with h5py.File(tmp_path / "x.h5", "r") as g:
        assert [g[n].shape[0] for n in ("time", "a", "b")] == [5, 5, 5]
        assert g["time"][-1] == 4.0


def test_repair_cuts_a_torn_flush_back_to_the_committed_rows(tmp_path):
    """The file of a writer killed in the middle of a flush: one series extended beyond its committed
    rows, the SWMR-write flags left set. repair_results() leaves a file a plain h5py opens, every
    series of the record the same length, and a status."""
    from common.io import results

    path = tmp_path / "x.h5"
    f = results.ResultFile(path, "interface", {})
    f.series("multipliers/time")
    f.series("multipliers/lambda", (3,))
    f.start()
    for i in range(7):
        with f.row():
            f.append("multipliers/time", float(i))
            f.append("multipliers/lambda", np.full(3, float(i)))
    f.close()
    with h5py.File(path, "a", libver="latest") as g:  # what a kill between two series of a flush leaves
        g["multipliers/time"].resize(17, axis=0)
    with open(path, "r+b") as fh:  # and the flags of a writer that never closed: open for SWMR writing
        head = bytearray(fh.read(12 + 4 * 8 + 4))
        sb_len = 12 + 4 * head[9]
        head[results._SB_FLAGS_OFFSET] = 0x05
        head[sb_len:sb_len + 4] = results._lookup3(bytes(head[:sb_len])).to_bytes(4, "little")
        fh.seek(0)
        fh.write(head[:sb_len + 4])
    with pytest.raises(OSError):
        h5py.File(path, "r")  # as a killed writer leaves it
    assert results.repair_results(path, "killed")
    with h5py.File(path, "r") as g:
        assert g["multipliers/time"].shape[0] == g["multipliers/lambda"].shape[0] == 7
        assert g.attrs["status"] == "error" and g.attrs["error"] == "killed"
    assert not results.repair_results(path, "again")  # a closed file is left alone
