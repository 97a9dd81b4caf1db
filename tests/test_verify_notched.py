"""``bdcouple verify notched`` (docs/validation.md section 13.1): the notched box in dynamic tension
(``notched-fracture``), full DEM against the coupled model CNEM | DEM [30, 70] mm | CNEM, over the real
processes, with three packings (``dem.seed`` 0, 1, 2), and the full CNEM saying it cannot fracture.

Per packing the coupled run holds the full DEM's particles in its region (``dem.packing = "body"``): the
first bond to break must be the full DEM's, its time within 5 %, every broken bond in the ligament and none
in a bridging zone, and the energy budget (work = kinetic + elastic + released + contact) closed within 1 %
in both. ``cracks.png``: the two crack patterns of seed 0 side by side. ~2 min.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

EXE = Path(sys.executable).parent / "bdcouple"
CMD = [str(EXE)] if EXE.exists() else [sys.executable, "-m", "common.cli.main"]
SEEDS = (0, 1, 2)


def _run(tmp: Path, model: str, seed: int) -> dict:
    d = tmp / f"{model}-{seed}"
    out = subprocess.run(CMD + ["run", "notched-fracture", "--set", f"model={model}", "--set", f"dem.seed={seed}",
                                "--run-dir", str(d), "--no-progress"], capture_output=True, text=True, timeout=1800)
    assert out.returncode == 0, out.stderr[-3000:]
    rep = subprocess.run(CMD + ["report", str(d), "--json"], capture_output=True, text=True, timeout=600)
    assert rep.returncode == 0, rep.stderr[-2000:]
    return {"dir": d, **json.loads(rep.stdout)}


def test_notched_fracture_coupled_against_full_dem(tmp_path):
    from common.io.fracture import plot_cracks_side_by_side
    from common.io.results import read_run
    from common.io.scene import load_scene

    scene = load_scene("notched-fracture")
    g = scene.geometry
    rows = []
    for seed in SEEDS:
        d, c = _run(tmp_path, "dem", seed), _run(tmp_path, "coupled", seed)
        rows.append((seed, d, c))
        print(f"seed {seed}: first failure dem {d['first_failure_time'] * 1e6:.4g} us at x = "
              f"{d['first_failure_x'] * 1e3:.4g} mm, coupled {c['first_failure_time'] * 1e6:.4g} us at "
              f"{c['first_failure_x'] * 1e3:.4g} mm ({100 * (c['first_failure_time'] / d['first_failure_time'] - 1):+.2f} %); "
              f"broken bonds {d['broken_bonds']} / {c['broken_bonds']}; broken x dem {d['broken_x_range']}, "
              f"coupled {c['broken_x_range']}; energy drift {d['energy_drift']:.2g} / {c['energy_drift']:.2g}; "
              f"wall {d['wall_time_s']:.3g} / {c['wall_time_s']:.3g} s")
        assert c["first_failure_x"] == pytest.approx(d["first_failure_x"], abs=1e-9)  # the same bond
        assert c["first_failure_time"] == pytest.approx(d["first_failure_time"], rel=0.05)
        for r in (d, c):
            lo, hi = r["broken_x_range"]
            near = 0.5 * g.notch_width + 6 * scene.dem.mean_radius   # the ligament and its neighbourhood
            assert g.notch_x - near < lo and hi < g.notch_x + near
            assert r["energy_drift"] < 0.01   # the budget, released and contact energy included
        assert c["crack_in_zone_time"] is None
    cnem = _run(tmp_path, "cnem", 0)
    assert "cannot fracture" in cnem["fracture_note"] and cnem["broken_bonds"] is None
    runs = []
    for model in ("dem", "coupled"):
        dd = read_run(tmp_path / f"{model}-0")["dem"]
        runs.append((f"{model} (seed 0)", dd["fracture/bond_midpoint"], dd["fracture/bond_t_fail"]))
    written = []
    plot_cracks_side_by_side(runs, tmp_path / "cracks.png", written, zones=[z.extent for z in scene.zones],
                             x_range=(0.025, 0.075))
    assert written and (tmp_path / "cracks.png").stat().st_size > 10_000
    print(f"figure: {tmp_path / 'cracks.png'}")
