"""The report's check-point panels: one per place, sorted by x, both models overlaid where both are,
named as people name them, and the same order whatever order the files list their check points."""
from __future__ import annotations

import numpy as np

from common.io.report_plots import checkpoint_panels, scale


def _role(names, positions, seed):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1e-4, 50)
    return {"attrs": {}, "time": t, "checkpoints/names": np.array(names), "checkpoints/position": np.array(positions),
            "checkpoints/velocity": rng.normal(size=(t.size, len(names)))}


def test_panels_by_place():
    # a coupled run: the DEM lists its check points in another order than the CNEM; the overlap at 85 mm is in both
    run = {"roles": ["cnem", "dem"],
           "dem": _role(["DemCheckPoint", "OverlapDemCheckPoint"], [0.0925, 0.085], 1),
           "cnem": _role(["OverlapCnemCheckPoint", "CnemCheckPoint"], [0.085, 0.02667], 2)}
    panels = checkpoint_panels(run, ["dem", "cnem"], "velocity")
    assert [p[0] for p in panels] == ["x = 26.67 mm, CNEM", "x = 85 mm, DEM and CNEM", "x = 92.5 mm, DEM"]
    assert [[c.role for c in cps] for _, cps in panels] == [["cnem"], ["dem", "cnem"], ["dem"]]
    # the histories are the files' own columns (not re-ordered or mixed up)
    np.testing.assert_array_equal(panels[1][1][0].values, run["dem"]["checkpoints/velocity"][:, 1])
    np.testing.assert_array_equal(panels[1][1][1].values, run["cnem"]["checkpoints/velocity"][:, 0])


def test_a_full_model_shows_one_slab_once():
    # a full CNEM carries the overlap's two names at one x: one slab, one panel, one curve
    run = {"roles": ["cnem"], "cnem": _role(["CnemCheckPoint", "OverlapCnemCheckPoint", "OverlapDemCheckPoint",
                                              "DemCheckPoint"], [0.025, 0.05, 0.05, 0.075], 3)}
    panels = checkpoint_panels(run, ["dem", "cnem"], "velocity")
    assert [p[0] for p in panels] == ["x = 25 mm, CNEM", "x = 50 mm, CNEM", "x = 75 mm, CNEM"]
    assert all(len(cps) == 1 for _, cps in panels)


def test_engineeringscale():
    assert scale([np.array([0.02, -0.03])], "m/s") == (1e-3, "mm/s")
    assert scale([np.array([5e-4])], "m") == (1e-6, "µm")
    assert scale([np.array([2.0])], "m/s") == (1.0, "m/s")
