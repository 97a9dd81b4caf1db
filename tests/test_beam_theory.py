"""Beam theory against the paper's 'Theory' rows (VALIDATION.md, Tables 4 and 7), and the frequency estimator."""
from __future__ import annotations

import numpy as np
import pytest

from common.numerics.beam_theory import beam_theory, dominant_frequency

SILICA = dict(E=72.5e9, nu=0.17, rho=2200.0)


def test_paper_beam_tension():  # Table 4: 0.087 mm, 71 757 / 215 272 / 358 787 Hz
    th = beam_theory("step", 1000.0, 0.02, 0.002, **SILICA)
    assert th["u_mean"] == pytest.approx(0.087e-3, rel=0.01)  # the table rounds to two digits
    assert (th["f0"], th["f1"], th["f2"]) == pytest.approx((71757, 215272, 358787), abs=1.0)  # whole Hz


@pytest.mark.parametrize("kind,mag,u,f0", [("step", 1000.0, 4.40e-6, 14351), ("transverse", 1000.0, 5.85e-4, 1606),
                                          ("torque", 10.0, 2.05e-3, 9382)])
def test_validation_beams(kind, mag, u, f0):  # Table 7 theory column (three significant digits)
    th = beam_theory(kind, mag, 0.1, 0.02, **SILICA)
    assert th["u_mean"] == pytest.approx(u, rel=5e-3)
    assert th["f0"] == pytest.approx(f0, abs=1.0)


def test_dominant_frequency_of_a_noisy_step_response():
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 5e-4, 4000)  # 7 periods of 14.35 kHz
    y = 4.4e-6 * (1 - np.cos(2 * np.pi * 14351.0 * t)) + 2e-8 * rng.normal(size=t.size)
    # 0.1 %: the windowed, zero-padded peak with parabolic interpolation on 7 periods
    assert dominant_frequency(t, y) == pytest.approx(14351.0, rel=1e-3)
    assert dominant_frequency(t[:8], y[:8]) is None


def test_dominant_frequency_on_two_periods_with_harmonics():
    """A step response with its odd harmonics (a fixed-free bar), only two periods long."""
    t = np.linspace(0.0, 2.0 / 1606.0, 3000)
    w = 2 * np.pi * 1606.0
    y = 5.85e-4 * (1 - np.cos(w * t)) + 2e-5 * np.cos(3 * w * t) + 1e-5 * np.sin(5 * w * t)
    assert dominant_frequency(t, y, refine=False) != pytest.approx(1606.0, rel=5e-3)  # the short-record bias
    assert dominant_frequency(t, y) == pytest.approx(1606.0, rel=2e-3)  # the fit removes it


def test_response_metrics_average_over_whole_periods():
    """A step response recorded over 3.4 periods: the mean over whole periods is the static value."""
    from common.numerics.beam_theory import response_along_load, response_metrics

    t = np.linspace(0.0, 3.4 / 14351.0, 4000)
    u = 4.4e-6 * (1 - np.cos(2 * np.pi * 14351.0 * t))
    disp = np.stack([u, 0 * u, 0 * u], axis=1)
    y = response_along_load("step", disp, None)
    m = response_metrics(t, y)
    assert m["u_mean_periods"] == 3
    assert m["u_mean"] == pytest.approx(4.4e-6, rel=2e-3)  # sampling of the last period's end: ~1/4000
    assert abs(np.mean(u) / 4.4e-6 - 1) > 0.02  # the plain mean over 3.4 periods is biased
    assert response_along_load("torque", disp, np.ones(3)) is not None and response_along_load("step", None, None) is None
