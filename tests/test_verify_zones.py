"""``bdcouple verify zones`` (docs/validation.md section 13): several bridging zones against one.

The validation tension beam (L = 100 mm, D = 20 mm, R = 1 mm, h_C = 4 mm, a 1000 N step) run three
ways over the real processes: the full DEM (the reference), the coupled beam with its DEM at the end
(one zone, [80, 90] mm) and with its DEM in the middle (CNEM [0, 40] | DEM [30, 70] | CNEM [60, 100] mm,
two zones). The two-zone beam must be as near the full DEM as the one-zone beam: static elongation
and first frequency within 2 % (the project's goal for the coupled beams), the free-end history's rel
L2 no more than one and a half times the one zone's, and its energy balance as tight; the linear analysis
(interface_server.linear3d: static elongation and f0 of the assembled system) agrees. ~1.5 min.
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
LAYOUTS = {"dem": ["model=dem"], "one-zone": ["model=coupled"],
           "two-zones": ["model=coupled", "regions.dem_start=30mm", "regions.dem_end=70mm"]}


def _run(tmp: Path, name: str) -> Path:
    out = subprocess.run(CMD + ["run", "validation-tension", "--run-dir", str(tmp / name), "--no-progress"]
                         + [a for s in LAYOUTS[name] for a in ("--set", s)], capture_output=True, text=True,
                         timeout=1800)
    assert out.returncode == 0, out.stderr[-3000:]
    return tmp / name


def test_two_zones_tension_against_the_full_dem(tmp_path):
    from common.io.compare import compare, format_table, plot
    from common.io.report import summarize

    dirs = [_run(tmp_path, n) for n in LAYOUTS]
    res = compare(dirs)
    print(format_table(res))
    plot(res, tmp_path / "compare.png")
    rows = {Path(r["run"]).name: r for r in res["rows"]}
    one, two = rows["one-zone"], rows["two-zones"]
    drift = {n: summarize(tmp_path / n)["energy_drift"] for n in ("one-zone", "two-zones")}
    print(json.dumps({"energy_drift": drift}))
    assert abs(two["u_mean_diff_pct"]) < 2.0 and abs(two["f0_diff_pct"]) < 2.0   # the coupled beams' 2 % goal
    assert two["rel_l2"] < 1.5 * one["rel_l2"]      # as near the full DEM as one zone (measured 2.3 % vs 3.6 %)
    assert drift["two-zones"] < max(3.0 * drift["one-zone"], 1e-4)  # energy: of the one zone's order


def test_two_zones_tension_linear_analysis():
    """The static elongation and the first frequency of the assembled linear systems: the two-zone beam
    within 2 % of the full DEM (measured -1.49 %, +0.22 %; one zone -0.86 %, +0.52 %)."""
    from common.io.scene import load_scene
    from interface_server.linear3d import analyse

    res = {n: analyse(load_scene("validation-tension", LAYOUTS[n])) for n in LAYOUTS}
    for n in ("one-zone", "two-zones"):
        du, df = res[n]["u"] / res["dem"]["u"] - 1, res[n]["f0"] / res["dem"]["f0"] - 1
        print(f"{n}: u {100 * du:+.2f} %, f0 {100 * df:+.2f} % against the full DEM")
        assert abs(du) < 0.02 and abs(df) < 0.02
