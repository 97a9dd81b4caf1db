"""``bdcouple compare``: real runs of a linear-elastic model against each other.

A linear model's response scales with its load, so a run at 1.01 times the load differs from the
reference by exactly 1 % in every history (rel L2) and in u_mean, and not at all in f0: the
comparison's numbers are known in advance, up to the round-off of the runs (1e-9 relative)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

BDCOUPLE = [sys.executable, "-m", "common.cli.main"]
# a full CNEM of the validation beam, coarse (h 5 mm, 300 us: ~4 s a run) -- a 3D beam with a free end
BEAM = ["validation-tension", "--set", "model=cnem", "--set", "cnem.h=5mm", "--set", "time.duration=300us"]


def _run(tmp_path, name, *extra):
    d = tmp_path / name
    p = subprocess.run(BDCOUPLE + ["run", *extra, "--run-dir", str(d), "--no-progress"], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return d


@pytest.fixture(scope="module")
def beam_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compare")
    return tmp, _run(tmp, "ref", *BEAM), _run(tmp, "load101", *BEAM, "--set", "load.magnitude=1010N")


def test_linear_scaling_is_one_percent(beam_runs):
    tmp, ref, scaled = beam_runs
    png = tmp / "cmp.png"
    p = subprocess.run(BDCOUPLE + ["compare", str(ref), str(scaled), "--json", "--out", str(png)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout)
    assert out["basis"] == "free-end axial displacement"
    a, b = out["rows"]
    assert a["rel_l2"] == 0.0 and a["u_mean_diff_pct"] == 0.0
    assert b["rel_l2"] == pytest.approx(0.01, rel=1e-6)  # exact scaling; 1e-6: the runs' round-off, resampled
    assert b["u_mean_diff_pct"] == pytest.approx(1.0, rel=1e-6)
    assert b["f0_diff_pct"] == pytest.approx(0.0, abs=1e-6)  # the frequency does not depend on the load
    assert set(b["checkpoint_rel_l2"]) == set(out["shared_checkpoints"]) and out["shared_checkpoints"]
    assert all(v == pytest.approx(0.01, rel=1e-6) for v in b["checkpoint_rel_l2"].values())
    assert png.stat().st_size > 20_000  # a real figure (several panels), not an empty canvas


def test_table_and_errors(beam_runs, tmp_path):
    tmp, ref, scaled = beam_runs
    p = subprocess.run(BDCOUPLE + ["compare", str(ref), str(scaled)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "+1.000 %" in p.stdout and "ref" in p.stdout, p.stdout
    # one run only, or a folder that does not exist: a clean error (exit 2), no traceback
    for args in ([str(ref)], [str(ref), str(tmp_path / "nothere")]):
        q = subprocess.run(BDCOUPLE + ["compare", *args], capture_output=True, text=True, timeout=60)
        assert q.returncode == 2 and "Traceback" not in q.stderr, q.stderr
        assert ("at least two" in q.stderr) or ("not found" in q.stderr), q.stderr


def test_rel_l2_reference_values():
    """The history distance itself: 0 for equal histories, the amplitude ratio for a scaled one, and
    resampling-independent for a smooth history (two different sample grids)."""
    import numpy as np

    from common.numerics.histories import rel_l2

    t = np.linspace(0.0, 1e-3, 501)
    y = np.sin(2e4 * t)
    assert rel_l2(t, y, t, y) == 0.0
    assert rel_l2(t, 0.97 * y, t, y) == pytest.approx(0.03, rel=1e-9)
    t2 = np.linspace(0.0, 1e-3, 1703)
    assert rel_l2(t2, np.sin(2e4 * t2), t, y) < 1e-3  # linear interpolation of 2 us samples of a 314 us period
