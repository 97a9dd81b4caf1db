"""The real processes over Zenoh on loopback: `bdcouple run` end to end, failures, isolation.

No mocks: each test starts the launcher (or the processes) as a user would.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.io.results import read_results, read_run

pytestmark = pytest.mark.integration

BDCOUPLE = [str(Path(sys.executable).parent / "bdcouple")]
if not Path(BDCOUPLE[0]).exists():  # running from a source checkout
    BDCOUPLE = [sys.executable, "-m", "common.cli.main"]


def bdcouple(*args, timeout=180, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(BDCOUPLE + list(args), capture_output=True, text=True, timeout=timeout, **kw)


def summary(run_dir: Path) -> dict:
    out = bdcouple("report", str(run_dir), "--json")
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def processes_of(run_dir: Path) -> dict[str, int]:
    """pid of each bdcouple participant whose command line writes into run_dir."""
    found = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        argv = [a.decode(errors="replace") for a in argv if a]
        if "--out" in argv and argv[argv.index("--out") + 1] == str(run_dir):
            for role in ("dem", "cnem", "interface"):
                if role in argv:
                    found[role] = int(pid)
    return found


def test_default_scene_is_the_coupled_paper_beam(tmp_path):
    """The README's first command: the reduced paper beam, coupled, over the three real processes."""
    run = tmp_path / "run"
    out = bdcouple("run", "--run-dir", str(run), "--no-progress", "--report", timeout=900)
    assert out.returncode == 0, out.stdout + out.stderr
    s = summary(run)
    assert s["scene"] == "paper-beam-reduced" and s["model"] == "coupled"
    # ~10 particles across the diameter (R = 0.1 mm): measured +0.16 % with the 3 R lead and the inertia-matched mass (+2.0 % before the DEM's wall-layer
    # correction); 4 % keeps a margin for other
    # packings and still fails a coupling that loses or adds stiffness (the paper's coupled runs were ~5 % off)
    assert s["u_mean"] == pytest.approx(s["theory_u_mean"], rel=0.04)
    assert s["f0"] == pytest.approx(s["theory_f0"], rel=0.01)  # measured +0.27 %; the project's 1 %
    assert s["max_constraint_residual"] < 1e-10  # m/s, round-off on ~25 m/s velocities
    assert s["energy_drift"] < 0.01  # the project's 1 % bound for the coupled beam
    assert (run / "report" / "free_end.png").exists()
    assert "interface + messaging" in out.stdout  # the per-process time split is printed


def test_packet_scene_end_to_end(tmp_path):
    run = tmp_path / "run"
    out = bdcouple("run", "chain1d-reflection", "--run-dir", str(run), "--no-progress")
    assert out.returncode == 0, out.stdout + out.stderr
    for name in ("run.h5", "dem.h5", "cnem.h5", "interface.h5", "scene.toml", "logs/dem.log"):
        assert (run / name).exists(), name
    s = summary(run)
    assert s["reflected_energy_fraction"] < 0.01  # cubic weights, k h_C = 0.5: the project's bound
    assert abs(s["reflected_energy_fraction"] + s["transmitted_energy_fraction"] + s["trapped_energy_fraction"]
               - 1.0) < 0.01  # energy balance
    assert s["energy_drift"] < 0.01
    assert s["max_constraint_residual"] < 1e-10  # m/s, round-off on ~7 m/s velocities
    assert s["cond_A"] > 1 and s["steps"] > 100
    assert 0.95 < s["transmission_coefficient"] < 1.05  # the packet passes whole (dispersion reshapes it slightly)
    # run.h5 links every process file; each holds every step
    data = read_run(run)
    n = data["interface"]["attrs"]["n_steps"]
    assert data["dem"]["step"][-1] == n and data["cnem"]["step"][-1] == n
    assert data["interface"]["residual"].size == n
    # time split: every process accounts for its whole step loop (the uncharged remainder is the
    # progress message and loop bookkeeping, microseconds of a ~1 ms step: 5 % leaves room for a busy machine)
    ts = s["time_split"]
    solver_parts = ("compute", "overlap", "exchange", "output")
    for role, parts in (("dem", solver_parts), ("cnem", solver_parts),
                        ("interface", ("wait", "solve", "publish", "output"))):
        fractions = [ts[role][f"{p}_fraction"] for p in parts]
        assert all(f >= 0 for f in fractions) and 0.95 < sum(fractions) <= 1.0 + 1e-9, (role, ts[role])
        assert ts[role]["step_s"] * n == pytest.approx(ts[role]["loop_s"])
    assert ts["coupling_overhead_fraction"] == min(ts["dem"]["exchange_fraction"], ts["cnem"]["exchange_fraction"])
    for role in ("dem", "cnem"):  # the round trip is the exchange plus what the overlap hid
        frac = ts[role]["exchange_fraction"] + ts[role]["overlap_fraction"]
        assert ts[role]["round_trip_s"] == pytest.approx(frac * ts[role]["step_s"])
    # signing with the run key: each process signs and checks at least its n steps' messages (> 0), inside
    # the parts it is charged to (a share of the loop, below the exchange and publish parts it sits in)
    for role in ("dem", "cnem", "interface"):
        share = data[role]["attrs"]["signing_s"] / ts[role]["loop_s"]
        assert ts[role]["signing_share"] == pytest.approx(share) and 0 < share < 1, (role, ts[role])
    plots = bdcouple("report", str(run))
    assert plots.returncode == 0 and len(list((run).rglob("*.png"))) >= 4


def test_reference_runs_start_one_process(tmp_path):
    for model in ("dem", "cnem"):
        run = tmp_path / model
        out = bdcouple("run", "chain1d-step", "--set", f"model={model}", "--set", "time.duration=10us",
                       "--run-dir", str(run), "--no-progress")
        assert out.returncode == 0, out.stderr
        assert (run / f"{model}.h5").exists()
        others = {"dem", "cnem", "interface"} - {model}
        assert not any((run / f"{o}.h5").exists() for o in others)
        assert not any((run / "logs" / f"{o}.log").exists() for o in others)


def test_bad_scene_exits_2_and_starts_nothing(tmp_path):
    out = bdcouple("run", "chain1d-step", "--set", "coupling.alpha=1.7", "--out", str(tmp_path))
    assert out.returncode == 2
    assert "coupling.alpha" in out.stderr and "1.7" in out.stderr
    assert list(tmp_path.iterdir()) == []  # no run folder: nothing was started
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[material]\nE = "72.5 furlongs"\n')
    out = bdcouple("run", str(bad), "--out", str(tmp_path / "o"))
    assert out.returncode == 2 and "material.E" in out.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("victim", ["dem", "cnem", "interface"])
def test_killing_a_participant_stops_everything(tmp_path, victim):
    run = tmp_path / "run"
    # long enough not to finish before the kill (~60 000 steps)
    proc = subprocess.Popen(BDCOUPLE + ["run", "chain1d-step", "--set", "time.duration=800us", "--run-dir", str(run),
                                        "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        pids = {}
        while time.monotonic() < deadline:
            pids = processes_of(run)
            if len(pids) == 3 and (run / "interface.h5").exists():
                break
            time.sleep(0.1)
        assert len(pids) == 3, f"processes found: {pids}"
        time.sleep(1.5)  # let it step for a while
        os.kill(pids[victim], signal.SIGKILL)
        t_kill = time.monotonic()
        out, err = proc.communicate(timeout=30)
        elapsed = time.monotonic() - t_kill
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert elapsed < 10.0, f"launcher took {elapsed:.1f} s to stop"  # the project's bound
    assert f"participant '{victim}' failed" in err
    time.sleep(0.5)
    assert processes_of(run) == {}, "a participant outlived the run"
    for role in ("dem", "cnem", "interface"):
        data = read_results(run / f"{role}.h5")
        steps = data["step"]
        assert steps.size > 10, role  # rows written before the failure are there
        assert np.all(np.diff(steps) == 1)  # and consecutive: nothing lost in the middle


def test_two_runs_at_once_stay_apart(tmp_path):
    """Two runs on one machine, same scene, different weights: each gives its own in-isolation result."""
    runs = {w: tmp_path / w for w in ("linear", "constant")}
    procs = {w: subprocess.Popen(BDCOUPLE + ["run", "chain1d-reflection", "--set", f"coupling.weight={w}",
                                             "--run-dir", str(r), "--no-progress"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for w, r in runs.items()}
    for w, p in procs.items():
        out, err = p.communicate(timeout=180)
        assert p.returncode == 0, err
    from cnem_solver.bar1d import build_bar
    from common.io.scene import load_scene
    from dem_solver.chain1d import build_chain
    from interface_server.local import run_local

    for w, r in runs.items():
        scene = load_scene("chain1d-reflection", [f"coupling.weight={w}"])
        local = run_local(scene, {"dem": build_chain(scene), "cnem": build_bar(scene)})
        data = read_run(r)
        # same engines, same arithmetic: the processes reproduce the in-process run to round-off
        np.testing.assert_allclose(data["dem"]["energy/pure"][-1], local.samples["dem"][-1]["energy/pure"],
                                   rtol=1e-9)
        np.testing.assert_allclose(data["cnem"]["checkpoints/velocity"][-1],
                                   local.samples["cnem"][-1]["checkpoints/velocity"], rtol=1e-9, atol=1e-12)


def test_constant_weights_study(tmp_path):
    """Paper section 4.2.2 with both force weightings, over the real processes (12 runs).

    The per-particle form reproduces the paper's impedance analogy (t = 2 alpha_D / (alpha + alpha_D),
    r = (alpha - alpha_D)/(alpha + alpha_D)) and breaks the energy balance; the per-bond form transmits
    the step whole and conserves energy.
    """
    out = bdcouple("study", "weights", "--out", str(tmp_path / "study"), timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = {(r["form"], r["alpha"]): r for r in json.loads((tmp_path / "study" / "results.json").read_text())}
    assert (tmp_path / "study" / "constant_weights.png").stat().st_size > 10_000
    for alpha in (0.3, 0.5, 0.8):
        bond, part = rows[("bond", alpha)], rows[("particle", alpha)]
        # bond form: no reflection of the main wave (plateau noise and the lumped bar's dispersion ~1-2 %)
        assert abs(bond["t"] - 1.0) < 0.03 and abs(bond["r"]) < 0.03
        assert abs(bond["total"] - 1.0) < 0.01  # energy balance within 1 % (measured 1e-5)
        # particle form: the impedance analogy, within the plateau noise
        ad = 1 - alpha
        assert part["t"] == pytest.approx(2 * ad / (alpha + ad), abs=0.03)
        assert part["r"] == pytest.approx((alpha - ad) / (alpha + ad), abs=0.03)
    assert rows[("particle", 0.3)]["total"] > 1.3  # energy created (measured 1.90)
    assert rows[("particle", 0.8)]["total"] < 0.7  # energy destroyed (measured 0.60)


def test_uniform_velocity_is_consistent_over_the_processes(tmp_path):
    """Both models moving at the same uniform velocity: nothing to correct, every step (to round-off)."""
    run = tmp_path / "run"
    out = bdcouple("run", "chain1d-step", "--set", "load.kind=velocity", "--set", "load.magnitude=3 m/s",
                   "--set", "bc.clamped=[]", "--set", "time.duration=2us", "--run-dir", str(run), "--no-progress")
    assert out.returncode == 0, out.stderr
    inter = read_results(run / "interface.h5")
    assert np.max(inter["residual_before"]) < 1e-12  # m/s on 3 m/s: the operators are consistent
    assert np.max(np.abs(read_results(run / "dem.h5")["checkpoints/velocity"] - 3.0)) < 1e-9


# The DEM part of the validation beam at R = 1 mm over [60, 100] mm (~1 750 particles): packed
# from a cold cache it takes ~12 s on the 2-core CI machine, far beyond the 2 s handshake below.
SLOW_SETUP = ["model=coupled", "geometry.diameter=20mm", "geometry.length=100mm", "dem.mean_radius=1mm",
              "cnem.h=5mm", "regions.dem_start=60mm", "coupling.L_B=10mm", "coupling.h_B=5mm",
              "time.duration=2us", "transport.handshake_timeout=2s"]


def test_a_solver_setting_up_is_waited_for(tmp_path):
    """A solver packing on a cold cache is present (its token) but sends its hello only after the
    handshake timeout: the interface and the CNEM wait for it (setup_timeout), the run ends ok."""
    run = tmp_path / "run"
    env = {**os.environ, "BDCOUPLE_CACHE": str(tmp_path / "cold-cache")}
    sets = [a for o in SLOW_SETUP for a in ("--set", o)]
    out = bdcouple("run", "validation-tension", *sets, "--run-dir", str(run), "--no-progress", env=env, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    dem = read_results(run / "dem.h5")["attrs"]
    # the test means something only if the build outlasted the handshake timeout
    assert dem["build_s"] > 2.0, dem["build_s"]
    assert dem["status"] == "ok"
    assert read_results(run / "interface.h5")["attrs"]["status"] == "ok"


def test_a_solver_that_never_shows_up_is_named(tmp_path):
    """An interface alone: after handshake_timeout (2 s) it fails naming both missing solvers."""
    from common.transport.session import free_tcp_port, local_endpoint

    t0 = time.monotonic()
    out = bdcouple("interface", "--scene", "validation-tension", *[a for o in SLOW_SETUP for a in ("--set", o)],
                   "--run-id", "alone", "--out", str(tmp_path), "--listen", local_endpoint(free_tcp_port()),
                   timeout=120)
    waited = time.monotonic() - t0
    assert out.returncode != 0
    assert "dem, cnem (hello; never showed up)" in out.stderr, out.stderr[-2000:]
    assert waited < 60  # 2 s plus start-up, not the 6 h setup_timeout
