"""The soak benchmark's arithmetic (``bdcouple bench soak``, common/cli/soak.py) on samples whose
slopes are known, and the SWMR poll of a results file it follows a run with."""
from __future__ import annotations

import numpy as np
import pytest

from common.cli.soak import WARM_UP, analyse
from common.io.results import ResultFile, last_row


def samples(n_steps, step_s, rss0, rss_per_step, jitter=0.0, seed=0):
    """One sample a second of a run of step time step_s(n) and memory rss0 + rss_per_step * n."""
    rng = np.random.default_rng(seed)
    out, t, n = [], 0.0, 0
    while n < n_steps:
        t += 1.0
        n += int(1.0 / step_s(n))
        rss = rss0 + rss_per_step * n + jitter * rng.standard_normal()
        out.append((t, n, {"dem": int(rss), "cnem": int(rss0), "interface": int(rss0)}))
    return out


def test_flat_runs_give_zero_slopes():
    r = analyse(samples(100_000, lambda n: 2e-3, 80 * 2**20, 0.0))
    assert r["step_time_ms"] == pytest.approx(2.0, rel=1e-3)  # 500 steps a second: exact
    assert abs(r["step_time_slope_pct_per_1e4_steps"]) < 1e-6  # constant: a zero slope to rounding
    assert abs(r["rss"]["dem"]["slope_kib_per_1e4_steps"]) < 1e-6
    assert r["fitted_from_step"] >= WARM_UP * 100_000


def test_a_leak_and_a_slowdown_are_measured_as_made():
    leak = 100 * 1024 / 1e4  # 100 KiB per 10^4 steps
    # step time 2 ms growing 1 % per 10^4 steps: the relative slope at the mean is ~1 %
    r = analyse(samples(100_000, lambda n: 2e-3 * (1 + 0.01 * n / 1e4), 80 * 2**20, leak, jitter=2048.0))
    # within 2 KiB per 10^4 steps: 2 KiB of noise per sample over ~450 samples fits the slope to well under that
    assert r["rss"]["dem"]["slope_kib_per_1e4_steps"] == pytest.approx(100, abs=2)
    assert r["rss"]["cnem"]["slope_kib_per_1e4_steps"] == pytest.approx(0, abs=1e-6)
    # the int() of the steps per second quantises the step time by ~0.2 %: 0.1 % per 10^4 steps of slack
    mean_ms = r["step_time_ms"]
    assert 100 * 2e-3 * 0.01 / (mean_ms * 1e-3) == pytest.approx(r["step_time_slope_pct_per_1e4_steps"], abs=0.1)


def test_too_few_samples_are_said_not_fitted():
    assert "note" in analyse(samples(1_500, lambda n: 2e-3, 1.0, 0.0))  # 3 samples


def test_last_row_follows_a_file_while_it_is_written(tmp_path):
    path = tmp_path / "interface.h5"
    assert last_row(path, "step") is None  # not there yet
    rf = ResultFile(path, "interface", {})
    rf.series("step", dtype="i8")
    rf.start()
    assert last_row(path, "step") is None  # no row yet
    for n in range(1, 6):
        rf.append("step", n)
    rf.flush()
    rows, value = last_row(path, "step")
    assert (rows, int(value)) == (5, 5)
    rf.close({"status": "ok"})
