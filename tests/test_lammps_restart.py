"""Checkpoint / restart with the LAMMPS engine (``dem.engine = "lammps"``, ``outputs.checkpoint_interval``,
``bdcouple run --resume RUN``).

What a checkpoint of the LAMMPS engine holds (:meth:`dem_solver.lammps.engine.LammpsBeam.save_state`): LAMMPS's
per-atom state by atom id (positions, velocities, quaternions, spins, and the forces and torques of the next
first half-kick, which carry the end loads and the kept coupling acceleration), and with bond failure each
atom's bond list in LAMMPS's own order with bpm/rotational's per-slot bond reference (fix bond/history);
bpm/rotational stores its reference (r0 and the reference chord) once, at the set-up run, from the data
file's positions, which a resumed engine rebuilds identically from the scene.

What must hold:

* an elastic run (no bond breaks) resumed from a checkpoint equals the uninterrupted run bit for bit, on
  one rank, in process and over the real processes of a coupled run (the interface and the CNEM are bit
  for bit restartable themselves, tests/test_checkpoint.py);
* a run whose bonds break and whose fragments touch (Hertz contacts) resumed equals the same engine
  reloaded from its own checkpoint bit for bit - every bit of state is restored, and the one thing a
  restart changes is that LAMMPS rebuilds its neighbour and bond lists at the restored state (the
  uninterrupted run keeps the lists of its last re-neighbouring, where broken bonds are skipped in
  place): the bond forces are summed in another order, a round-off that the breaking thresholds carry
  on. Against the uninterrupted run the free-end history is then within 1e-9 (measured 5.9e-12) and the
  same bonds have broken by the checkpoint, with the same failure times;
* on two MPI ranks a resumed coupled run equals the uninterrupted two-rank run within the round-off a
  re-decomposition brings (the atoms go to the ranks of their restored positions).

Skipped, with the reason, when the ``lammps`` extra is not installed.
"""
from __future__ import annotations

import signal
import tempfile
from pathlib import Path

import numpy as np
import pytest

from dem_solver.lammps import unavailable_reason

REASON = unavailable_reason()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"LAMMPS engine unavailable: {REASON}")

from common.io.results import read_results  # noqa: E402
from common.io.scene import load_scene  # noqa: E402
from common.numerics.timestep import choose_dt  # noqa: E402
from common.runtime import checkpoint as ck  # noqa: E402
from test_checkpoint import BEAM, BEAM_CK, ROLES, assert_same_results, run, same_bits, stopped_run  # noqa: E402

#: a full-DEM tension beam of ~300 particles (R = 2.5 mm in D = 20 mm), 40 us: tests/test_lammps.py's SMALL
ELASTIC = ["validation-tension", "model=dem", "dem.mean_radius=2.5mm", "time.duration=40us", "dem.engine=lammps"]
#: a coarse spall bar (R = 0.5 mm, 562 particles) breaking at 300 MPa, Hertz contacts between the fragments
FRACTURE = ["spall-bar", "dem.mean_radius=0.5mm", "dem.failure=beam_stress", "dem.strength=300MPa",
            "dem.contacts=hertz", "time.duration=10us", "dem.engine=lammps"]


def _fresh(scene):
    from dem_solver.lammps.engine import build_lammps_beam

    e = build_lammps_beam(scene)
    e.start(choose_dt(scene, e.critical_dt()))
    return e


def _steps(e, first, last, out):
    """Uncoupled steps first..last, every second one sampled (samples and fields appended to out)."""
    for k in range(first, last + 1):
        e.predict(k % 2 == 0)
        e.correct(None)
        if k % 2 == 0:
            out.append((e.sample(), e.fields()))


def _through_file(folder, state) -> dict:
    """A state through a checkpoint file and back (a fresh copy each time: nothing shared with the saver)."""
    ck.write_checkpoint(folder, "dem", 1, state, {})
    return ck.read_checkpoint(ck.checkpoint_path(folder, "dem", 1))[1]


def _differ(ref, out) -> dict[str, float]:
    """Per series: the largest difference over the samples, relative to the series' largest value."""
    worst = {}
    for (sa, fa), (so, fo) in zip(ref, out, strict=True):
        for a, b in ((sa, so), (fa, fo)):
            for k in a:
                x, y = np.asarray(a[k], float), np.asarray(b[k], float)
                if x.shape != y.shape:
                    worst[k] = np.inf
                    continue
                scale = float(np.max(np.abs(x))) if x.size else 0.0
                d = float(np.max(np.abs(x - y))) if x.size else 0.0
                worst[k] = max(worst.get(k, 0.0), d / scale if scale > 0 else d)
    return worst


def test_an_elastic_run_resumed_in_process_is_bit_for_bit_the_uninterrupted_one(tmp_path):
    """400 steps straight against 150 steps, a checkpoint (through its file), a fresh engine restored from it
    and 250 more: every sample and field bit for bit; the checkpoint refuses a model of another size."""
    scene = load_scene(ELASTIC[0], ELASTIC[1:])
    a = _fresh(scene)
    ref = []
    _steps(a, 1, 400, ref)
    b = _fresh(scene)
    out = []
    _steps(b, 1, 150, out)
    saved = _through_file(tmp_path, b.save_state())
    b.close()
    assert saved["step"] == 150 and saved["lammps"]["x"].shape == (b.beam.state.n, 3)
    c = _fresh(scene)
    c.load_state(saved)
    _steps(c, 151, 400, out)
    bad = {k: v for k, v in _differ(ref, out).items() if v != 0.0}
    assert not bad, bad
    assert all(same_bits(np.asarray(s[k]), np.asarray(o[k])) for (s, _), (o, _) in zip(ref, out) for k in s)
    other = _fresh(load_scene(ELASTIC[0], ELASTIC[1:] + ["dem.mean_radius=3mm"]))
    with pytest.raises(ValueError, match="not of this model"):
        other.load_state(saved)
    for e in (a, c, other):
        e.close()


def test_a_breaking_run_with_contacts_restores_every_bit_of_its_state(tmp_path):
    """The coarse spall bar, 400 steps; a checkpoint at step 200, when bonds have broken (their lists in
    LAMMPS shuffled by the breaks) and fragments touch: a fresh engine restored from it runs bit for bit as
    the saving engine reloaded from the same checkpoint; against the uninterrupted run (module doc: the
    lists rebuilt at the restart sum the forces in another order) the free-end history within 1e-9, the
    bonds broken by step 200 the same with the same failure times, and the broken count at the end within
    1 % (measured: equal)."""
    scene = load_scene(FRACTURE[0], FRACTURE[1:])
    a = _fresh(scene)
    ref = []
    _steps(a, 1, 400, ref)
    b = _fresh(scene)
    out = []
    _steps(b, 1, 200, out)
    saved = b.save_state()
    ck.write_checkpoint(tmp_path, "dem", 200, saved, {})
    path = ck.checkpoint_path(tmp_path, "dem", 200)
    at_ck = b.beam.failure.count
    assert at_ck > 20 and b.beam.contacts.n_contacts > 0  # the history the checkpoint must carry
    reloaded = list(out)
    b.load_state(ck.read_checkpoint(path)[1])
    _steps(b, 201, 400, reloaded)
    c = _fresh(scene)
    c.load_state(ck.read_checkpoint(path)[1])
    _steps(c, 201, 400, out)
    bad = {k: v for k, v in _differ(reloaded, out).items() if v != 0.0}
    assert not bad, bad
    fa, fc = a.beam.failure, c.beam.failure
    assert fc.count > at_ck  # bonds broke after the restart too
    assert np.array_equal(np.sort(fa.broken[:at_ck]), np.sort(fc.broken[:at_ck]))
    assert same_bits(fa.t_fail[fa.broken[:at_ck]], fc.t_fail[fc.broken[:at_ck]])
    assert abs(fc.count - fa.count) <= 0.01 * fa.count
    worst = _differ(ref, out)
    print({k: f"{v:.2g}" for k, v in worst.items() if v})
    assert worst["free_end/displacement"] < 1e-9, worst
    for e in (a, b, c):
        e.close()


# ---------------------------------------------------------------------- real processes
LAMMPS = ["--set", "dem.engine=lammps"]


@pytest.mark.slow  # 26 s; the in-process resumes stay in the default run (bdcouple verify killed_and_resumed)
@pytest.mark.integration
def test_a_coupled_lammps_run_killed_and_resumed_equals_the_uninterrupted_run(tmp_path):
    """The small coupled beam of tests/test_checkpoint.py with the LAMMPS engine: SIGKILL of the dem once
    every process holds its checkpoint of step 176 (an interval of 88 steps), ``bdcouple run --resume``:
    the three results files are the uninterrupted run's bit for bit."""
    ref = tmp_path / "reference"
    out = run(["run", *BEAM, *LAMMPS, "--run-dir", str(ref)])
    assert out.returncode == 0, out.stderr[-3000:]
    d = tmp_path / "run"
    assert stopped_run(d, [*BEAM, *LAMMPS, *BEAM_CK, "--run-dir", str(d)], "dem", signal.SIGKILL, 176) != 0
    step, _ = ck.common_step(d, ROLES)
    assert step >= 176 and step % 88 == 0
    out = run(["run", "--resume", str(d)])
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"from step {step}" in out.stderr
    assert_same_results(ref, d)


@pytest.mark.integration
@pytest.mark.slow
def test_a_coupled_run_on_two_ranks_stopped_and_resumed(tmp_path):
    """dem.ranks = 2: the launcher stopped (SIGTERM) past the checkpoint of step 176, resumed: the run ends ok
    and its dem free-end history and check-point velocities equal the uninterrupted two-rank run's within
    1e-9 (rel L2; the restored atoms go to the ranks of their positions, so the bond forces may be summed in
    another order: round-off)."""
    ref = tmp_path / "reference"
    two = [*LAMMPS, "--set", "dem.ranks=2"]
    out = run(["run", *BEAM, *two, "--run-dir", str(ref)])
    assert out.returncode == 0, out.stderr[-3000:]
    d = tmp_path / "run"
    assert stopped_run(d, [*BEAM, *two, *BEAM_CK, "--run-dir", str(d)], "launcher", signal.SIGTERM, 176) != 0
    out = run(["run", "--resume", str(d)])
    assert out.returncode == 0, out.stderr[-3000:]
    for role, key in (("dem", "free_end/displacement"), ("dem", "checkpoints/velocity"),
                      ("cnem", "checkpoints/velocity")):
        a, b = read_results(d / f"{role}.h5"), read_results(ref / f"{role}.h5")
        assert a["attrs"]["status"] == "ok"
        err = float(np.linalg.norm(a[key] - b[key]) / np.linalg.norm(b[key]))
        print(f"2 ranks, resumed against uninterrupted: {role} {key} {err:.3g}")
        assert err < 1e-9, (role, key, err)
