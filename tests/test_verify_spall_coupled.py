"""``bdcouple verify spall_coupled``: the coupled spall bar against the full DEM at the four sigma0 / sigma_t.

For each ratio of tests/test_verify_spall.py (R = 0.2 mm, ~9 000 particles in the full DEM) two runs over
the real processes, both struck at x = 0 (the coupled bar's face): the full DEM and the coupled bar (CNEM on
[0, 18] mm, DEM on [8, 40] mm, the scene's) holding the full DEM's own particles (``dem.packing = body``).
The coupled one must give the spall plane within one mean diameter, the broken bonds within 10 % and the free
face's velocity up to the spall within 3 % (rel L2) at every ratio; the first failure within 2 % and no bond
broken in the zone where the full DEM's first failure lies in the coupled bar's pure DEM part. At the higher
ratios the blow itself breaks bonds near the struck end first (the full DEM at 2 us, x = 8 mm, sigma0/sigma_t
= 3; 5.8 mm at 4), where the coupled bar has its zone or its continuum: there it must say so (bonds broken in
the zone, ``coupling.on_crack_in_zone``). Writes the table and ``spall_distance_coupled.png`` (measured
against predicted x_s, both models) into $BDCOUPLE_VERIFY_OUT (default: a temporary folder). ~4 min.
"""
from __future__ import annotations

import h5py
import numpy as np
import pytest

from common.io.units import parse_quantity
from common.numerics.histories import rel_l2
from test_integration import bdcouple, summary
from test_verify_spall import DIAMETER, RADIUS, RATIOS, SIGMA_T, STRENGTH, _out

pytestmark = [pytest.mark.slow, pytest.mark.timeout(4 * 3600)]

MODELS = {"dem": ["model=dem", "load.face=start"],
          "coupled": ["model=coupled", "dem.packing=body", "coupling.on_crack_in_zone=warn"]}


def _run(out, ratio: float, model: str) -> dict:
    run = out / f"{model}-{ratio:g}"
    sets = [f"dem.mean_radius={RADIUS}", f"load.magnitude={ratio * SIGMA_T / 1e6:g}MPa", f"dem.strength={STRENGTH}",
            f"geometry.diameter={DIAMETER}"] + MODELS[model]
    res = bdcouple("run", "spall-bar", *[a for s in sets for a in ("--set", s)], "--run-dir", str(run),
                   "--no-progress", "--yes", timeout=4 * 3600)
    assert res.returncode == 0, res.stdout + res.stderr
    s = summary(run)
    with h5py.File(run / "dem.h5", "r") as f:
        s["_t"], s["_v"] = f["time"][:], f["rear_face/velocity"][:]
        tf, mid = f["fracture/bond_t_fail"][-1], f["fracture/bond_midpoint"][:]
    b = np.isfinite(tf)
    s["_x_first"] = float(mid[b][np.argmin(tf[b]), 0]) if b.any() else None
    return s


def test_coupled_spall_series_against_full_dem():
    from common.io.figures import new_figure

    out = _out()
    diameter = 2 * parse_quantity(RADIUS, "length")
    lines = ["| sigma0 / sigma_t | first failure, DEM / coupled (us) | diff | spall plane, DEM / coupled (mm) | "
             "diff (diameters) | broken bonds, DEM / coupled | diff | free face rel L2 | bonds in the zone | "
             "full DEM's first failure x (mm) | wall, DEM / coupled (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    rows = []
    for ratio in RATIOS:
        d, c = _run(out, ratio, "dem"), _run(out, ratio, "coupled")
        keep_d, keep_c = d["_t"] <= d["spall_time"], c["_t"] <= d["spall_time"]
        face = rel_l2(c["_t"][keep_c], c["_v"][keep_c], d["_t"][keep_d], d["_v"][keep_d])
        e = {"first": c["first_failure_time"] / d["first_failure_time"] - 1,
             "plane": (c["spall_distance"] - d["spall_distance"]) / diameter,
             "bonds": c["broken_bonds"] / d["broken_bonds"] - 1, "face": face}
        rows.append((ratio, d, c, e))
        lines.append(f"| {ratio:g} | {1e6 * d['first_failure_time']:.3f} / {1e6 * c['first_failure_time']:.3f} | "
                     f"{e['first']:+.2%} | {1e3 * d['spall_distance']:.2f} / {1e3 * c['spall_distance']:.2f} | "
                     f"{e['plane']:+.2f} | {d['broken_bonds']} / {c['broken_bonds']} | {e['bonds']:+.1%} | "
                     f"{face:.2%} | {c.get('crack_in_zone_bonds') or 0} | {1e3 * d['_x_first']:.2f} | "
                     f"{d['wall_time_s']:.1f} / {c['wall_time_s']:.1f} |")
    text = "\n".join(lines)
    (out / "spall_coupled.md").write_text(text + "\n")
    fig = new_figure(5.5, 5.0)
    ax = fig.subplots()
    for k, (name, marker) in enumerate((("dem", "o"), ("coupled", "s"))):
        xt = [1e3 * r[1 + k]["theory_spall_distance"] for r in rows]
        xm = [1e3 * r[1 + k]["spall_distance"] for r in rows]
        ax.plot(xt, xm, marker, mfc="none" if k else None, ms=8 if k else 6,
                label="full DEM" if k == 0 else "coupled (DEM on [8, 40] mm)")
    lim = (0.0, 1.15 * max(1e3 * r[1]["theory_spall_distance"] for r in rows))
    ax.plot(lim, lim, color="0.5", lw=1.0, ls="--", label="measured = predicted")
    ax.set_xlim(lim)
    ax.set_ylim(lim)
    ax.set_xlabel("predicted spall distance x_s (mm, 1D theory)")
    ax.set_ylabel("measured spall distance (mm)")
    ax.set_title("First spall plane from the free end: full DEM and coupled")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.savefig(out / "spall_distance_coupled.png", dpi=110)
    print("\n" + text + f"\n(table and figure in {out})")
    from common.io.scene import load_scene

    scene = load_scene("spall-bar", ["model=coupled"])
    pure_from = max(z.b1 for z in scene.zones)   # the coupled bar's pure DEM part starts there
    for ratio, d, c, e in rows:
        assert abs(e["plane"]) <= 1.0, ratio        # the bounds
        assert abs(e["bonds"]) < 0.10, ratio
        assert e["face"] < 0.03, ratio
        assert max(d["energy_drift"], c["energy_drift"]) < 0.01, ratio
        if d["_x_first"] > pure_from:               # the first crack is the coupled DEM's to make
            assert abs(e["first"]) < 0.02, ratio
            assert not c.get("crack_in_zone_bonds"), ratio
        else:                                       # it is not: the coupled run must say so
            assert c.get("crack_in_zone_bonds"), ratio
