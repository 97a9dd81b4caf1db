"""``bdcouple bench dem``: bond throughput, step time against N, memory per particle, parallel speed-up,
the failure check's cost in the bond kernel and the contacts' pass.

Each size runs in a fresh subprocess (so its peak resident memory is its
own): pack a cylinder of N particles (cached), build the bonds and the
velocity-Verlet dynamics, time ``steps`` full steps (bond kernel + update)
with the serial kernel and with the parallel per-bond kernel + gather.
Ratios are measured in one run on one machine; nothing here is asserted.
"""
from __future__ import annotations

import json
import math
import resource
import subprocess
import sys
import time

import numpy as np

SIZES = (5000, 20000, 80000)


def _cylinder_packing(n: int):
    from dem_solver.geometry import Cylinder
    from dem_solver.packing import pack

    # a slender cylinder (L = 5 D) holding about n particles of radius 1 mm
    r = 1e-3
    vol = n * 4 / 3 * math.pi * r**3 * 1.0625 / 0.63
    D = (4 * vol / (5 * math.pi)) ** (1 / 3)
    return pack(Cylinder(length=5 * D, diameter=D), n_particles=n, seed=0, bond_gap=0.01, progress=False)


def _measure_one(n: int, steps: int) -> dict:
    from dem_solver import integrator as vv
    from dem_solver.state import BondSet, ParticleState

    pk = _cylinder_packing(n)
    x, rad = pk.positions, pk.radii
    state = ParticleState.from_spheres(x, rad, 2200.0 / 0.63)
    bonds = BondSet.from_positions(x, rad, pk.bond_pairs, 232.5e9, 0.6994, 0.3)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = {"particles": state.n, "bonds": bonds.m}
    for label, parallel in (("serial", False), ("parallel", True)):
        s = state.copy()
        rng = np.random.default_rng(0)
        s.v[:] = 1e-3 * rng.normal(size=s.v.shape)
        dyn = vv.init(s, bonds, parallel=parallel)
        dt = 1e-9
        for _ in range(5):  # compile and warm up
            vv.step(s, dyn, dt)
        t0 = time.perf_counter()
        for _ in range(steps):
            vv.step(s, dyn, dt)
        step_s = (time.perf_counter() - t0) / steps
        f, tq = np.zeros((s.n, 3)), np.zeros((s.n, 3))
        t0 = time.perf_counter()
        for _ in range(steps):
            dyn.field.forces(s.x, s.q, f, tq)
        kern_s = (time.perf_counter() - t0) / steps
        out[f"{label}_step_ms"] = 1e3 * step_s
        out[f"{label}_kernel_ms"] = 1e3 * kern_s
        out[f"{label}_bond_updates_per_s"] = bonds.m / kern_s
    out.update(_fracture_costs(state, bonds, steps))
    out.update(_contact_steps(state, bonds, steps))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    out["peak_rss_MiB"] = rss / 1024
    out["rss_per_particle_KiB"] = (rss - min(rss_before, rss)) / state.n + 0.0
    out["peak_rss_per_particle_KiB"] = rss / state.n
    out["parallel_speedup"] = out["serial_step_ms"] / out["parallel_step_ms"]
    return out


def _fracture_costs(state, bonds, steps: int) -> dict:
    """The breakable bonds' kernel (no bond reaches its strength, so every one is checked and none
    breaks) against the elastic one over the same bonds, interleaved (4 x ``steps`` rounds), medians;
    the Hertz contacts' pass without a rebuild (the rebuilds: :func:`_contact_steps`)."""
    from dem_solver.bonds import BondForceField
    from dem_solver.contacts import ContactField, ContactMaterial
    from dem_solver.failure import BondFailure, BreakableBondField

    s = state.copy()
    rng = np.random.default_rng(1)
    s.x += 1e-4 * np.mean(s.radius) * rng.normal(size=s.x.shape)     # bonds under stress, none broken
    f, t = np.zeros((s.n, 3)), np.zeros((s.n, 3))
    vol = 4.0 / 3.0 * math.pi * s.radius**3 / 0.63
    fields = {"elastic": BondForceField(bonds, s.n),
              "normal": BreakableBondField(bonds, s.n, BondFailure(np.full(bonds.m, np.inf))),
              "hydrostatic": BreakableBondField(bonds, s.n, BondFailure(np.full(bonds.m, np.inf), "hydrostatic",
                                                                          volume=vol))}

    def one(field):
        # this thread's CPU time (serial kernels): a wall clock also counts the turns of the other
        # processes of a shared machine, which at a load of 5-7 on 2 cores fall inside most 1.4 ms calls
        t0 = time.thread_time()
        field.forces(s.x, s.q, f, t)
        if isinstance(field, BreakableBondField):
            field.end_pass(s.x, s.q)
        return time.thread_time() - t0

    times = {k: [] for k in fields}
    for k, fl in fields.items():
        one(fl)                                                          # compile
    # a few per cent between kernels of milliseconds on a shared machine: 50 rounds in a fixed order
    # scattered them by +-20 % at 5000 particles (a round is about a scheduler's time slice, so the
    # other processes' turns can fall on the same kernel round after round): more rounds, each in a
    # random order
    names = list(fields)
    order = np.random.default_rng(2)
    for _ in range(max(4 * steps, 101)):
        for k in order.permutation(names):
            times[k].append(one(fields[k]))
    med = {k: float(np.median(v)) for k, v in times.items()}
    out = {"failure_normal_overhead": med["normal"] / med["elastic"] - 1.0,
           "failure_hydrostatic_overhead": med["hydrostatic"] / med["elastic"] - 1.0}
    contacts = ContactField(s.radius, ContactMaterial(72.5e9, 0.17), bonded=bonds.pairs)
    contacts.add_forces(s.x, s.v, s.w, f, t, 1e-9)                       # compile, first build
    t0 = time.perf_counter()
    for _ in range(steps):
        contacts.add_forces(s.x, s.v, s.w, f, t, 1e-9)                   # the pass alone (rebuilds: _contact_steps)
    total = time.perf_counter() - t0
    out.update({"contacts_ms": 1e3 * total / steps, "contacts_vs_bonds": total / steps / med["elastic"]})
    return out


def _contact_steps(state, bonds, steps: int, period: int = 100) -> dict:
    """Full steps with contacts on: the neighbour-list rebuild's share, and the parallel kernels' speed-up.

    The body drifts rigidly (plus the small random velocities) so that the list is rebuilt every
    ``period`` steps (the spall bar's rate: 9-11 rebuilds in 1 136 steps, docs/validation.md 10.1);
    a rigid motion strains no bond, so the steps cost what the loaded ones do. First the production
    configuration, serial: breakable bonds (``beam_stress``, none reaches its strength) + Hertz
    contacts, 5 periods; the rebuilds' share of the contact pass and of the step (wall-clock sums over
    the same steps). Then the parallel kernels (elastic bonds: the breakable ones are serial only;
    contacts per pair + gather) on one and on two numba threads, alternating every 10 steps so that both
    meet the same load, medians of the steps without a rebuild; the bond and contact kernels alone
    likewise. ``load_average`` says how shared the cores were, ``omp_wait_policy`` the OpenMP workers'
    idling (OMP_WAIT_POLICY: unset, they spin after each parallel region, and on busy cores take the
    time of the thread that goes on; PASSIVE, they sleep)."""
    import os

    import numba

    from dem_solver import integrator as vv
    from dem_solver.contacts import ContactField, ContactMaterial
    from dem_solver.failure import BondFailure

    dt = 1e-9

    def build(parallel: bool):
        s = state.copy()
        s.v[:] = 1e-3 * np.random.default_rng(0).normal(size=s.v.shape)
        cf = ContactField(s.radius, ContactMaterial(72.5e9, 0.17), bonded=bonds.pairs, parallel=parallel)
        s.v[:, 0] += 0.5 * cf.skin / (period + 0.5) / dt            # the fastest crosses skin / 2 each period
        failure = None if parallel else BondFailure(np.full(bonds.m, np.inf))
        dyn = vv.init(s, bonds, parallel=parallel, failure=failure, contacts=cf)
        vv.step(s, dyn, dt)                                          # compile, first build
        cf.rebuild_time = cf.force_time = 0.0
        cf.rebuilds = 0
        return s, dyn, cf

    s, dyn, cf = build(False)
    n_steps = 5 * period
    t0 = time.perf_counter()
    for _ in range(n_steps):
        vv.step(s, dyn, dt)
    total = time.perf_counter() - t0
    contact = cf.rebuild_time + cf.force_time
    out = {"cstep_serial_ms": 1e3 * total / n_steps, "cstep_rebuilds": cf.rebuilds, "cstep_steps": n_steps,
           "cstep_rebuild_ms": 1e3 * cf.rebuild_time / max(cf.rebuilds, 1),
           "cstep_contacts_ms": 1e3 * contact / n_steps,
           "cstep_rebuild_share_contacts": cf.rebuild_time / contact,
           "cstep_rebuild_share_step": cf.rebuild_time / total}
    old = numba.get_num_threads()
    threads = (1, min(2, numba.config.NUMBA_NUM_THREADS))
    try:
        s, dyn, cf = build(True)
        f, t = np.zeros((s.n, 3)), np.zeros((s.n, 3))
        step = {nt: [] for nt in threads}
        kern = {(what, nt): [] for what in ("bonds", "contacts") for nt in threads}
        for k in range(2 * max(steps, period)):
            nt = threads[(k // 10) % 2]          # blocks of 10 steps: a spinning OpenMP worker outlives its region
            numba.set_num_threads(nt)
            b0 = cf.rebuilds
            t0 = time.perf_counter()
            vv.step(s, dyn, dt)
            if cf.rebuilds == b0:
                step[nt].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            dyn.field.forces(s.x, s.q, f, t)
            t1 = time.perf_counter()
            b0 = cf.rebuilds
            cf.add_forces(s.x, s.v, s.w, f, t, 0.0)
            if cf.rebuilds == b0:
                kern[("contacts", nt)].append(time.perf_counter() - t1)
            kern[("bonds", nt)].append(t1 - t0)
    finally:
        numba.set_num_threads(old)
    med = {k: float(np.median(v)) for k, v in step.items()}
    out.update({"cstep_parallel_1_ms": 1e3 * med[threads[0]], "cstep_parallel_2_ms": 1e3 * med[threads[1]],
                "cstep_speedup_2": med[threads[0]] / med[threads[1]],
                "cstep_bonds_speedup_2": float(np.median(kern[("bonds", 1)]) / np.median(kern[("bonds", threads[1])])),
                "cstep_contacts_speedup_2": float(np.median(kern[("contacts", 1)])
                                                  / np.median(kern[("contacts", threads[1])])),
                "cstep_pairs": int(cf.pairs.shape[0]), "load_average": os.getloadavg()[0],
                "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY") or "unset",
                "threading_layer": numba.threading_layer()})
    return out


def _lammps_one(n: int, steps: int, python: str) -> dict:
    """LAMMPS bpm/rotational on the same particles and bonds, under ``python`` (a venv with lammps)."""
    import os
    import tempfile
    from pathlib import Path

    pk = _cylinder_packing(n)
    path = Path(tempfile.mkdtemp()) / "pack.npz"
    np.savez(path, x=pk.positions, r=pk.radii, pairs=pk.bond_pairs)
    lib = str(Path(python).absolute().parent.parent / "lib")  # the venv of that Python (not resolved: venvs link)
    env = {**os.environ, "LD_LIBRARY_PATH": lib + os.pathsep + os.environ.get("LD_LIBRARY_PATH", "")}
    script = Path(__file__).with_name("bench_lammps.py")
    res = subprocess.run([python, str(script), str(path), str(steps)], capture_output=True, text=True, env=env,
                         check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def bench_dem(sizes=SIZES, steps: int = 50, lammps_python: str | None = None) -> list[dict]:
    """One subprocess per size; returns the rows (see the module docstring).

    With ``lammps_python``, LAMMPS ``bond_style bpm/rotational`` is timed on the same particles
    and bonds in the same run, and ``lammps_ratio`` = LAMMPS step time / our serial step time.
    """
    rows = []
    for n in sizes:
        res = subprocess.run([sys.executable, "-m", "dem_solver.bench", "--one", str(n), "--steps", str(steps)],
                             capture_output=True, text=True, check=True)
        row = json.loads(res.stdout.strip().splitlines()[-1])
        if lammps_python:
            lmp = _lammps_one(n, steps, lammps_python)
            row.update({k: lmp[k] for k in ("lammps_step_ms", "lammps_bond_updates_per_s")})
            row["lammps_ratio"] = lmp["lammps_step_ms"] / row["serial_step_ms"]
        rows.append(row)
    return rows


def growth_exponent(rows: list[dict], key: str = "serial_step_ms") -> float:
    """Fitted p in cost ~ N^p over the sizes measured."""
    n = np.array([r["particles"] for r in rows], float)
    c = np.array([r[key] for r in rows], float)
    return float(np.polyfit(np.log(n), np.log(c), 1)[0])


def format_table(rows: list[dict]) -> str:
    head = ("particles  bonds    step ms (serial)  step ms (parallel)  speed-up  M bond updates/s/core (serial)  "
            "peak RSS MiB  KiB/particle")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['particles']:9d}  {r['bonds']:7d}  {r['serial_step_ms']:16.2f}  {r['parallel_step_ms']:18.2f}"
                     f"  {r['parallel_speedup']:8.2f}  {r['serial_bond_updates_per_s'] / 1e6:30.2f}  "
                     f"{r['peak_rss_MiB']:12.0f}  {r['peak_rss_per_particle_KiB']:12.2f}")
    if any("failure_normal_overhead" in r for r in rows):
        lines.append("")
        lines.append("particles  failure check, beam_stress  failure check, hydrostatic  contacts ms  "
                     "contacts / bonds")
        for r in rows:
            lines.append(f"{r['particles']:9d}  {100 * r['failure_normal_overhead']:+25.1f} %"
                         f"  {100 * r['failure_hydrostatic_overhead']:+25.1f} %  {r['contacts_ms']:11.2f}"
                         f"  {r['contacts_vs_bonds']:16.2f}")
    if any("cstep_serial_ms" in r for r in rows):
        lines.append("")
        lines.append("steps with contacts (a rebuild per ~100 steps)  serial: beam_stress + Hertz;  parallel: elastic "
                     "bonds + Hertz, 1 and 2 threads")
        lines.append("particles  step ms  rebuilds/steps  rebuild ms  rebuild share: contacts  step  "
                     "par. 1 thr ms  2 thr ms  speed-up: step  bonds  contacts  load")
        for r in rows:
            if "cstep_serial_ms" in r:
                lines.append(f"{r['particles']:9d}  {r['cstep_serial_ms']:7.2f}"
                             f"  {r['cstep_rebuilds']:6d}/{r['cstep_steps']:<7d}"
                             f"  {r['cstep_rebuild_ms']:10.2f}  {100 * r['cstep_rebuild_share_contacts']:22.1f} %"
                             f"  {100 * r['cstep_rebuild_share_step']:4.1f} %  {r['cstep_parallel_1_ms']:13.2f}"
                             f"  {r['cstep_parallel_2_ms']:8.2f}  {r['cstep_speedup_2']:15.2f}"
                             f"  {r['cstep_bonds_speedup_2']:5.2f}  {r['cstep_contacts_speedup_2']:8.2f}"
                             f"  {r['load_average']:4.1f}  OMP_WAIT_POLICY {r['omp_wait_policy']}")
    if any("lammps_step_ms" in r for r in rows):
        lines.append("")
        lines.append("particles  LAMMPS bpm/rotational step ms  M bond updates/s/core  LAMMPS / this (step time)")
        for r in rows:
            if "lammps_step_ms" in r:
                lines.append(f"{r['particles']:9d}  {r['lammps_step_ms']:29.2f}  {r['lammps_bond_updates_per_s'] / 1e6:21.2f}"
                             f"  {r['lammps_ratio']:25.2f}")
    if len(rows) >= 2:
        lines.append(f"fitted growth exponent of the serial step time: {growth_exponent(rows):.2f} (linear = 1)")
    return "\n".join(lines)


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="bdcouple bench dem")
    p.add_argument("--one", type=int)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--sizes", type=str, default=",".join(map(str, SIZES)))
    p.add_argument("--json", action="store_true")
    p.add_argument("--lammps", default=None, metavar="PYTHON",
                   help="a Python with the lammps wheel (pip install 'lammps[mpi]'): time it on the same system")
    a = p.parse_args(argv)
    if a.one:
        print(json.dumps(_measure_one(a.one, a.steps)))
        return 0
    rows = bench_dem(tuple(int(s) for s in a.sizes.split(",")), a.steps, a.lammps)
    print(json.dumps(rows, indent=2) if a.json else format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
