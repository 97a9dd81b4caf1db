"""Checkpoint / restart (``outputs.checkpoint_interval``, ``bdcouple run --resume RUN``).

What must hold: a resumed run equals the uninterrupted run bit for bit (the kernels are deterministic,
so any difference is state the checkpoint lost), whatever stopped it: a clean stop of the launcher,
or SIGKILL of one process mid-run. Compared: every dataset of the three results files, by its bytes
(NaN == NaN), against a run of the same scene that was never stopped and wrote no checkpoint.

In process (no Zenoh): the engines' ``save_state`` / ``load_state`` through a checkpoint file, on the
1D chain and bar, and on a 3D DEM whose bonds break and whose fragments touch with friction (the
broken bonds, the contact list and its tangential springs are history). Over the real processes: the
1D chain (``chain1d-step``) stopped by SIGTERM of the launcher, then, resumed, by SIGKILL of the DEM,
then, resumed again, by SIGKILL of the interface; a small 3D coupled beam with SIGKILL of the CNEM
(so each process is killed once); SIGKILL of the 1D CNEM is the slow test. The refusals: another scene (exit 7), no complete checkpoint, a run
that ended ok, a running run (exit 6).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.io.results import read_results
from common.io.scene import load_scene
from common.numerics.timestep import choose_dt
from common.runtime import checkpoint as ck
from test_integration import processes_of

BDCOUPLE = [str(Path(sys.executable).parent / "bdcouple")]
if not Path(BDCOUPLE[0]).exists():  # running from a source checkout
    BDCOUPLE = [sys.executable, "-m", "common.cli.main"]
ROLES = ("dem", "cnem", "interface")
WAIT_LIMIT = 120.0  # s: a deadlock guard for the waits below, not a speed bound

# 1D: ~2 150 steps of ~1 ms over the processes; a checkpoint every 200
CHAIN = ["chain1d-step", "--set", "time.duration=30us"]
CHAIN_CK = ["--set", "outputs.checkpoint_interval=200"]
# 3D: the small coupled beam of tests/test_coupled3d.py (~110 particles, ~380 nodes), 530 steps
BEAM_SETS = ["model=coupled", "geometry.diameter=20mm", "geometry.length=100mm", "dem.mean_radius=2mm",
             "cnem.h=5mm", "regions.dem_start=80mm", "coupling.L_B=10mm", "coupling.h_B=5mm",
             "coupling.weight=cubic", "coupling.eps=0.05", "coupling.l=auto", "regions.dem_lead=0",
             "time.duration=60us"]
BEAM = ["validation-tension"] + [a for o in BEAM_SETS for a in ("--set", o)]
BEAM_CK = ["--set", "outputs.checkpoint_interval=10us"]  # a time: rounded to whole steps (88)


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind in "OUS":
        return bool(np.array_equal(a, b))
    return np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()


def assert_same_results(ref: Path, run: Path, roles=ROLES) -> None:
    """Every dataset of every process file of ``run`` is bit for bit that of ``ref``."""
    for role in roles:
        a, b = read_results(ref / f"{role}.h5"), read_results(run / f"{role}.h5")
        names = sorted(k for k in a if k not in ("attrs", "dataset_attrs"))
        assert names == sorted(k for k in b if k not in ("attrs", "dataset_attrs")), role
        differ = [k for k in names if not same_bits(a[k], b[k])]
        assert not differ, f"{role}: {differ} differ from the uninterrupted run"
        assert b["attrs"]["status"] == "ok" and "error" not in b["attrs"], (role, b["attrs"].get("error"))


# ------------------------------------------------------------------------------------------ settings, files
def test_interval_setting_and_scene_hash():
    s = load_scene("chain1d-step")
    assert s.outputs.checkpoint_interval == 0 and ck.interval_steps(0, 1e-8) == 0
    assert load_scene("chain1d-step", ["outputs.checkpoint_interval=250"]).outputs.checkpoint_interval == 250
    t = load_scene("chain1d-step", ['outputs.checkpoint_interval="50 us"']).outputs.checkpoint_interval
    assert isinstance(t, float) and abs(t - 50e-6) < 1e-18
    assert ck.interval_steps(t, 1e-8) == 5000 and ck.interval_steps(t, 1e-3) == 1  # at least one step
    for bad in ("-1", "1.5", '"5 mm"', "true"):
        with pytest.raises(Exception, match="checkpoint_interval"):
            load_scene("chain1d-step", [f"outputs.checkpoint_interval={bad}"])
    # the hash: the values, not the text; what changes no result (dir, the interval, transport) left out
    h = ck.scene_hash(s)
    assert ck.scene_hash(load_scene("chain1d-step", ["outputs.dir=elsewhere", "outputs.checkpoint_interval=7",
                                                     "transport.timeout=99s"])) == h
    assert ck.scene_hash(load_scene("chain1d-step", ["load.magnitude=999N"])) != h
    assert ck.scene_hash(load_scene("chain1d-step", ["outputs.interval=2"])) != h


def test_checkpoint_file_roundtrip_and_pruning(tmp_path):
    """Arrays bit for bit, scalars (the float repr round-trips), None and nested groups; no temporary
    file left; only the last KEEP kept."""
    rng = np.random.default_rng(5)
    state = {"x": rng.standard_normal((7, 3)), "alive": np.array([1, 0, 1], np.uint8), "t": 0.1 + 0.2,
             "step": 3, "none": None, "sub": {"xi": rng.standard_normal((2, 3)), "n": 4, "deep": {"k": [1, 2]}}}
    for step in (10, 20, 30):
        ck.write_checkpoint(tmp_path, "dem", step, state, {"run_id": "r", "rows": {"time": step // 10}})
    assert sorted(ck.list_checkpoints(tmp_path)["dem"]) == [20, 30]
    assert [p.name for p in (tmp_path / ck.CHECKPOINT_DIR).iterdir() if p.name.startswith(".")] == []
    meta, back = ck.read_checkpoint(ck.checkpoint_path(tmp_path, "dem", 30))
    assert meta["step"] == 30 and meta["rows"] == {"time": 3} and meta["run_id"] == "r"
    assert back["t"] == 0.1 + 0.2 and back["step"] == 3 and back["none"] is None and back["sub"]["deep"] == {"k": [1, 2]}
    assert same_bits(back["x"], state["x"]) and same_bits(back["alive"], state["alive"])
    assert same_bits(back["sub"]["xi"], state["sub"]["xi"]) and back["sub"]["n"] == 4
    (tmp_path / ck.CHECKPOINT_DIR / "cnem-000000000030.npz").write_bytes(b"torn")  # not a zip
    with pytest.raises(ck.NoCheckpoint):
        ck.read_checkpoint(tmp_path / ck.CHECKPOINT_DIR / "cnem-000000000030.npz")


# ------------------------------------------------------------------------------------------ engines in process
def _roundtrip(tmp_path, role, state):
    """A state through a checkpoint file and back."""
    ck.write_checkpoint(tmp_path, role, 1, state, {})
    return ck.read_checkpoint(ck.checkpoint_path(tmp_path, role, 1))[1]


def _coupled_steps(engines, step, first, last, samples):
    for _ in range(first, last + 1):
        v = {r: e.predict(True) for r, e in engines.items()}
        res = step(v)
        for r in ("cnem", "dem"):
            engines[r].correct(res.g[r])
        for r, e in engines.items():
            samples[r].append(e.sample())


def test_1d_engines_restart_bit_for_bit(tmp_path):
    """The coupled chain and bar: 300 steps straight against 120 steps, a checkpoint, fresh engines
    restored from it and 180 more; every sample and the final states identical."""
    from cnem_solver.bar1d import build_bar
    from dem_solver.chain1d import build_chain
    from interface_server.coupling import SideData
    from interface_server.step import InterfaceStep

    scene = load_scene("chain1d-step")

    def fresh():
        eng = {"dem": build_chain(scene), "cnem": build_bar(scene)}
        dt = choose_dt(scene, min(e.critical_dt() for e in eng.values()))
        st = InterfaceStep(scene, {r: SideData.from_message(r, e.bridge_description()) for r, e in eng.items()}, dt)
        for e in eng.values():
            e.start(dt)
        return eng, st

    a, sa = fresh()
    ref = {"dem": [], "cnem": []}
    _coupled_steps(a, sa, 1, 300, ref)
    b, sb = fresh()
    out = {"dem": [], "cnem": []}
    _coupled_steps(b, sb, 1, 120, out)
    saved = {r: _roundtrip(tmp_path, r, e.save_state()) for r, e in b.items()}
    c, sc = fresh()
    for r, e in c.items():
        e.load_state(saved[r])
    _coupled_steps(c, sc, 121, 300, out)
    for r in ("dem", "cnem"):
        for s_ref, s_out in zip(ref[r], out[r]):
            assert all(same_bits(np.asarray(s_ref[k]), np.asarray(s_out[k])) for k in s_ref), (r, s_ref["step"])
        fa, fc = a[r].save_state(), c[r].save_state()
        assert all(same_bits(np.asarray(fa[k]), np.asarray(fc[k])) for k in fa), r
        assert fc["step"] == 300


def test_3d_dem_with_fracture_and_friction_restarts_bit_for_bit(tmp_path):
    """A spall bar's DEM (562 particles, coarse): at the checkpoint (step 420) bonds have broken and
    fragments touch with friction, so the checkpoint carries broken bonds, their failure times, the
    released energy, the contact list and its tangential springs; the run continued from it equals
    the straight run to its last step, samples and fields."""
    from dem_solver.beam3d import build_beam

    scene = load_scene("spall-bar", ["dem.mean_radius=0.5mm", "dem.contacts=hertz-mindlin", "dem.friction=0.3",
                                     "dem.strength=20MPa"])

    def fresh():
        e = build_beam(scene)
        e.start(choose_dt(scene, e.critical_dt()))
        return e

    def steps(e, first, last, out):
        for k in range(first, last + 1):
            e.predict(k % 2 == 0)
            e.correct(None)
            if k % 2 == 0:
                out.append((e.sample(), e.fields()))

    a = fresh()
    ref = []
    steps(a, 1, 640, ref)
    b = fresh()
    out = []
    steps(b, 1, 420, out)
    assert b.failure.count > 20 and b.contacts.n_contacts > 10  # the history the checkpoint must carry
    saved = _roundtrip(tmp_path, "dem", b.save_state())
    c = fresh()
    c.load_state(saved)
    steps(c, 421, 640, out)
    assert a.failure.count > b.failure.count  # bonds broke after the restart too
    for (sa, fa), (so, fo) in zip(ref, out):
        bad = [k for k in sa if not same_bits(np.asarray(sa[k]), np.asarray(so[k]))]
        bad += [k for k in fa if not same_bits(np.asarray(fa[k]), np.asarray(fo[k]))]
        assert not bad, (sa["step"], bad)
    assert len(ref) == len(out) == 320


# ------------------------------------------------------------------------------------------ over the processes
# processes_of: tests/test_integration.py's (pid of each participant writing into a run folder)


def run(args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run(BDCOUPLE + args + ["--no-progress"], capture_output=True, text=True, timeout=timeout)


def refused(args, caplog) -> tuple[int, str]:
    """``bdcouple ARGS`` in this process (a refusal starts no process): (exit code, what it logged)."""
    from common.cli.main import main

    caplog.clear()
    code = main(args + ["--no-progress"])
    return code, caplog.text


def stopped_run(run_dir: Path, args, victim: str, sig: signal.Signals, after_step: int) -> int:
    """Start ``bdcouple run ARGS`` (a new run into run_dir, or ``--resume``), wait until every process
    has its checkpoint of ``after_step``, signal ``victim`` (a role or "launcher"), wait for the
    launcher; returns its exit code."""  # (a checkpoint or a later one: only the last two are kept)
    proc = subprocess.Popen(BDCOUPLE + ["run", *args, "--no-progress"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + WAIT_LIMIT
        while time.monotonic() < deadline and proc.poll() is None:
            have = ck.list_checkpoints(run_dir)
            if all(max(have.get(r, {0: None})) >= after_step for r in ROLES):
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the run ended before it could be stopped:\n" + proc.stderr.read()[-3000:]
        pid = proc.pid if victim == "launcher" else processes_of(run_dir)[victim]
        os.kill(pid, sig)
        proc.communicate(timeout=WAIT_LIMIT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not processes_of(run_dir), "a process outlived its launcher"
    itf = read_results(run_dir / "interface.h5")
    assert itf["step"][-1] < itf["attrs"]["n_steps"], "stopped too late"
    return proc.returncode


@pytest.fixture(scope="module")
def chain_reference(tmp_path_factory):
    """The uninterrupted 1D run, without checkpoints."""
    d = tmp_path_factory.mktemp("chain") / "reference"
    out = run(["run", *CHAIN, "--run-dir", str(d)])
    assert out.returncode == 0, out.stderr[-3000:]
    return d


def _resume_and_compare(reference: Path, d: Path, step: int) -> None:
    out = run(["run", "--resume", str(d)])
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"from step {step}" in out.stderr
    assert_same_results(reference, d)
    for role in ROLES:
        assert read_results(d / f"{role}.h5")["attrs"]["resumed_from_step"] == step


@pytest.mark.integration
def test_chain_stopped_and_killed_again_and_again_resumes_equal_to_uninterrupted(chain_reference, tmp_path, caplog):
    """One 1D run stopped three times, each time resumed: the launcher stopped (SIGTERM) past step 400,
    the resumed run's DEM killed (SIGKILL) past 800, the next resumed run's interface killed past 1 200,
    then resumed to its end. The files are the uninterrupted run's; a run that ended ok is refused."""
    d = tmp_path / "run"
    stops = [("launcher", signal.SIGTERM, 400), ("dem", signal.SIGKILL, 800), ("interface", signal.SIGKILL, 1200)]
    args = [*CHAIN, *CHAIN_CK, "--run-dir", str(d)]
    last = 0
    for victim, sig, after in stops:
        assert stopped_run(d, args, victim, sig, after) != 0
        step, _ = ck.common_step(d, ROLES)
        assert step >= after and step % 200 == 0 and step > last, (victim, step)
        if last:  # the resumed run stopped: its files hold its rows up to where it went
            assert read_results(d / "dem.h5")["attrs"]["resumed_from_step"] == last
        last, args = step, ["--resume", str(d)]
    _resume_and_compare(chain_reference, d, last)
    code, err = refused(["run", "--resume", str(d)], caplog)
    assert code == ck.NoCheckpoint.exit_code and "ended ok" in err, err[-2000:]


@pytest.mark.integration
@pytest.mark.slow
def test_chain_resumed_after_sigkill_of_the_cnem(chain_reference, tmp_path):
    d = tmp_path / "run"
    assert stopped_run(d, [*CHAIN, *CHAIN_CK, "--run-dir", str(d)], "cnem", signal.SIGKILL, 600) != 0
    _resume_and_compare(chain_reference, d, ck.common_step(d, ROLES)[0])


@pytest.mark.integration
def test_small_3d_coupled_beam_resumed_after_sigkill_equals_uninterrupted(tmp_path, caplog):
    """The small coupled beam (3D DEM with its split step, CNEM, the 3D coupler): SIGKILL of the CNEM
    once every process holds its checkpoint of step 176 (interval 10 us = 88 steps), resumed; and the
    refusals, which start no process: another scene (exit 7), a checkpoint missing for one process
    (exit 6)."""
    ref = tmp_path / "reference"
    out = run(["run", *BEAM, "--run-dir", str(ref)])
    assert out.returncode == 0, out.stderr[-3000:]
    d = tmp_path / "run"
    assert stopped_run(d, [*BEAM, *BEAM_CK, "--run-dir", str(d)], "cnem", signal.SIGKILL, after_step=176) != 0
    step, _ = ck.common_step(d, ROLES)
    assert step >= 176 and step % 88 == 0

    code, err = refused(["run", "--resume", str(d), "--set", "load.magnitude=999N"], caplog)
    assert code == ck.CheckpointMismatch.exit_code == 7 and "another scene" in err, err[-2000:]
    partial = tmp_path / "partial"
    shutil.copytree(d, partial)
    for p in (partial / ck.CHECKPOINT_DIR).glob("interface-*.npz"):
        p.unlink()
    code, err = refused(["run", "--resume", str(partial)], caplog)
    assert code == ck.NoCheckpoint.exit_code == 6 and "no checkpoint that every process" in err, err[-2000:]

    out = run(["run", "--resume", str(d)])
    assert out.returncode == 0, out.stderr[-3000:]
    assert_same_results(ref, d)


def test_resume_refuses_a_running_run_and_a_folder_without_run(tmp_path, caplog):
    """A process of the run holds its lock (alive): refused, exit 6; so is a folder with no run."""
    scene = load_scene("chain1d-step", ["outputs.checkpoint_interval=10"])
    fd = ck.hold_lock(tmp_path, "cnem")
    try:
        with pytest.raises(ck.NoCheckpoint, match="still running"):
            ck.plan_resume(tmp_path, scene, "r")
        with pytest.raises(ck.NoCheckpoint):  # a second process of the same role cannot start either
            ck.hold_lock(tmp_path, "cnem")
    finally:
        os.close(fd)
    with pytest.raises(ck.NoCheckpoint, match="no checkpoint"):
        ck.plan_resume(tmp_path, scene, "r")
    code, err = refused(["run", "--resume", str(tmp_path / "nothing")], caplog)
    assert code == 6 and "not a run folder" in err, err[-2000:]


def test_a_checkpoint_that_cannot_be_written_is_an_output_error(tmp_path):
    """A run folder that cannot take a checkpoint (here: its checkpoint folder's place is a file) stops
    with the output error of exit 8 naming the path, not a bare OSError."""
    from common.errors import BdcoupleError
    from common.runtime.checkpoint import write_checkpoint

    (tmp_path / "checkpoint").write_text("not a folder")
    with pytest.raises(BdcoupleError) as info:
        write_checkpoint(tmp_path, "dem", 10, {"x": np.zeros(3)}, {"run_id": "r"})
    assert info.value.exit_code == 8 and "checkpoint" in str(info.value)
