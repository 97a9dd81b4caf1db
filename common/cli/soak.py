"""``bdcouple bench soak``: long coupled runs with the step time and the resident memory sampled.

A benchmark, not a test: it starts ``bdcouple run`` (the real processes on loopback) on a 1D
chain of ~10^5 coupled steps and a small 3D coupled beam of ~10^4 steps, and every
``--period`` seconds reads the step the interface has recorded (an SWMR read of the last row of
its ``step`` series, :func:`common.io.results.last_row`) and the resident set (``VmRSS``) of each
process. What it reports, over the steady part of each run (after the first 10 % of the steps):
the fitted slope of the step time against the step number (the change it makes over 10^4 steps,
relative to the mean step time, with the fit's standard error) and of each process's resident
memory (KiB per 10^4 steps, and over the run). A leak, a growing buffer or a slowing exchange
shows as a slope well outside its error; flat is what a loop that allocates nothing per step gives.

    bdcouple bench soak                       # both runs: ~6 min on the 2-core machine
    python -m common.cli.soak --steps 20000 --steps3d 2000 --json
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common.cli.launcher import bdcouple_command
from common.errors import BdcoupleError
from common.io.results import last_row, read_run_index

ROLES = ("dem", "cnem", "interface")
#: the 1D chain (coupled, 101 particles, 31 CNEM nodes: the messaging-bound case)
CHAIN = ("chain1d-step", ())
#: the small coupled 3D beam of tests/test_checkpoint.py (~110 particles, ~380 CNEM nodes)
BEAM = ("validation-tension", ("model=coupled", "geometry.diameter=20mm", "geometry.length=100mm",
                               "dem.mean_radius=2mm", "cnem.h=5mm", "regions.dem_start=80mm", "coupling.L_B=10mm",
                               "coupling.h_B=5mm", "coupling.weight=cubic", "coupling.eps=0.05", "coupling.l=auto",
                               "regions.dem_lead=0"))
WARM_UP = 0.10  # share of the steps left out of the fits (set-up, caches, the first flushes)


def _rss(pid: int) -> int | None:
    """Resident set of process ``pid``, bytes (None once it has gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _participants(run_dir: Path) -> dict[str, int]:
    """pid of each process of the run whose command line writes into ``run_dir``."""
    found = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            argv = [a.decode(errors="replace") for a in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0") if a]
        except OSError:
            continue
        if "--out" in argv and argv[argv.index("--out") + 1] == str(run_dir):
            role = next((r for r in ROLES if r in argv), None)
            if role:
                found[role] = int(pid)
    return found


def duration_for(scene_name: str, sets: tuple[str, ...], steps: int) -> float:
    """The ``time.duration`` (s) that gives ``steps`` steps at the scene's estimated time step."""
    from common.io.scene import load_scene
    from common.numerics import cost

    est = cost.estimate(load_scene(scene_name, list(sets)))
    return steps * est.dt


def soak_run(scene_name: str, sets: tuple[str, ...], steps: int, period: float = 1.0, keep: Path | None = None) -> dict:
    """One run of ~``steps`` steps, sampled every ``period`` s; the samples and the fitted slopes."""
    duration = duration_for(scene_name, sets, steps)
    work = Path(tempfile.mkdtemp(prefix="bdcouple-soak-")) if keep is None else Path(keep)
    run_dir = work / "run"
    cmd = bdcouple_command() + ["run", scene_name, *[a for s in sets for a in ("--set", s)],
                                "--set", f"time.duration={duration!r}", "--run-dir", str(run_dir),
                                "--no-progress", "--yes", "--force"]
    samples: list[tuple[float, int, dict[str, int]]] = []
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        pids: dict[str, int] = {}
        while proc.poll() is None:
            time.sleep(period)
            if len(pids) < 3:
                pids = _participants(run_dir)
            row = last_row(run_dir / "interface.h5", "step")
            if row is None or not pids:
                continue
            rss = {r: _rss(p) for r, p in pids.items()}
            if any(v is None for v in rss.values()):
                continue  # the run is ending
            samples.append((time.perf_counter() - t0, int(row[1]), rss))
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    wall = time.perf_counter() - t0
    try:
        status = read_run_index(run_dir).get("status")
    except (OSError, BdcoupleError):  # no run index: the exit code and stderr say why
        status = "unknown"
    out = {"scene": scene_name, "overrides": list(sets), "requested_steps": steps, "duration_s": duration,
           "exit_code": proc.returncode, "status": status, "wall_s": wall, "samples": len(samples)}
    if proc.returncode != 0:
        out["error"] = err[-2000:]
    out.update(analyse(samples))
    if keep is None:
        shutil.rmtree(work, ignore_errors=True)
    return out


def _fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Slope of the least-squares line through (x, y) and its standard error."""
    if len(x) < 3:
        return float("nan"), float("nan")
    (slope, _), cov = np.polyfit(x, y, 1, cov=True)
    return float(slope), float(np.sqrt(cov[0, 0]))


def analyse(samples: list[tuple[float, int, dict[str, int]]]) -> dict:
    """Slopes of the step time and of each process's resident memory against the step number,
    over the samples after the first :data:`WARM_UP` of the steps."""
    if len(samples) < 4:
        return {"note": "too few samples for a fit"}
    t = np.array([s[0] for s in samples])
    n = np.array([s[1] for s in samples], dtype=float)
    last = n.max()
    keep = n >= WARM_UP * last
    t, n = t[keep], n[keep]
    rows = [s for s, k in zip(samples, keep) if k]
    dn, dt = np.diff(n), np.diff(t)
    ok = dn > 0
    ok[-1] = False  # the last interval may hold the run's end (the stop, the files' closing)
    step_time = dt[ok] / dn[ok]  # s per step over each sampling interval
    mid = 0.5 * (n[1:] + n[:-1])[ok]
    slope, err = _fit(mid, step_time)
    mean = float(np.sum(dt[ok]) / np.sum(dn[ok]))
    out = {"steps_reached": int(last), "fitted_from_step": int(n.min()),
           "step_time_ms": 1e3 * mean,
           "step_time_first_ms": 1e3 * float(np.median(step_time[:max(1, len(step_time) // 10)])),
           "step_time_last_ms": 1e3 * float(np.median(step_time[-max(1, len(step_time) // 10):])),
           "step_time_slope_pct_per_1e4_steps": 100 * slope * 1e4 / mean,
           "step_time_slope_err_pct_per_1e4_steps": 100 * err * 1e4 / mean, "rss": {}}
    for role in ROLES:
        if role not in rows[0][2]:
            continue
        rss = np.array([s[2][role] for s in rows], dtype=float)
        rs, re = _fit(n, rss)
        out["rss"][role] = {"first_mib": rss[0] / 2**20, "last_mib": rss[-1] / 2**20, "max_mib": rss.max() / 2**20,
                            "slope_kib_per_1e4_steps": rs * 1e4 / 1024, "slope_err_kib_per_1e4_steps": re * 1e4 / 1024,
                            "fitted_change_kib": rs * (n.max() - n.min()) / 1024}
    return out


def format_table(results: list[dict]) -> str:
    lines = []
    for r in results:
        lines.append(f"{r['scene']} ({r['steps_reached'] if 'steps_reached' in r else '?'} steps reached of "
                     f"~{r['requested_steps']}, exit {r['exit_code']}, {r['status']}, {r['wall_s']:.0f} s, "
                     f"{r['samples']} samples)")
        if "step_time_ms" not in r:
            lines.append(f"  {r.get('note', '')} {r.get('error', '')}")
            continue
        lines.append(f"  step time {r['step_time_ms']:.3f} ms (first tenth {r['step_time_first_ms']:.3f}, last "
                     f"{r['step_time_last_ms']:.3f}); slope {r['step_time_slope_pct_per_1e4_steps']:+.2f} "
                     f"+- {r['step_time_slope_err_pct_per_1e4_steps']:.2f} % per 10^4 steps "
                     f"(from step {r['fitted_from_step']})")
        for role, m in r["rss"].items():
            lines.append(f"  {role:9s} RSS {m['first_mib']:7.1f} -> {m['last_mib']:7.1f} MiB (max {m['max_mib']:.1f}); "
                         f"slope {m['slope_kib_per_1e4_steps']:+8.1f} +- {m['slope_err_kib_per_1e4_steps']:.1f} KiB "
                         f"per 10^4 steps, {m['fitted_change_kib']:+.0f} KiB over the fit")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bdcouple bench soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=100_000, help="steps of the 1D chain (default 10^5)")
    p.add_argument("--steps3d", type=int, default=10_000, help="steps of the 3D beam (default 10^4; 0: skip it)")
    p.add_argument("--period", type=float, default=1.0, help="seconds between samples (default 1)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    results = []
    if a.steps:
        results.append(soak_run(*CHAIN, a.steps, a.period))
    if a.steps3d:
        results.append(soak_run(*BEAM, a.steps3d, a.period))
    print(json.dumps(results, indent=2) if a.json else format_table(results))
    return 0 if all(r["exit_code"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
