"""The printed run summary: deviations against theory in %, named terms, only what the scene defines."""
from __future__ import annotations

import subprocess
import sys

import pytest

from common.io.summary_text import deviation, engineering, format_summary


def test_deviation_and_units():
    assert deviation(101.0, 100.0) == "+1.00 %" and deviation(97.335, 100.0) == "-2.67 %"
    assert deviation(1.0, 0.0) == "" and deviation(None, 1.0) == ""
    assert engineering(5.812e-4, "m") == "581.2 µm" and engineering(2.5e-8, "s") == "25 ns"
    assert engineering(1.5, "m") == "1.5 m" and engineering(0.0, "m") == "0 m"


BEAM = {"model": "coupled", "response": "transverse displacement", "u_mean": 5.812169e-4, "f0": 1591.018,
        "theory_u_mean": 5.853975e-4, "theory_f0": 1606.189, "theory_u_mean_timoshenko": 5.971347e-4,
        "theory_f0_timoshenko": 1573.188, "u_mean_periods": 3, "energy_drift": 6.3e-7,
        "final_energy_fractions": {"dem": 0.25, "cnem": 0.35, "overlap": 0.40}, "max_constraint_residual": 5e-15,
        "cond_A": 71.4, "steps": 36231, "dt": 5.52e-8, "wall_time_s": 90.8,
        "transmission_coefficient": None, "reflection_coefficient": None}


def test_beam_summary_against_timoshenko():
    text = "\n".join(format_summary(BEAM))
    # (5.812169 / 5.971347 - 1) = -2.666 %, (1591.018 / 1573.188 - 1) = +1.133 %: against Timoshenko's beam
    assert "581.2 µm" in text and "Timoshenko" in text and "-2.67 %" in text and "+1.13 %" in text
    assert "Euler-Bernoulli: 585.4 µm" in text
    assert "E_scale = max(|E(0)|" in text                       # the drift's scale is defined where it is printed
    assert "bridging zone 40.00 %" in text and "cond(A) 71.4" in text
    assert "transmission" not in text and "reflection" not in text  # no wave coefficients for a beam


def test_wave_and_fracture_summaries():
    wave = {"model": "coupled", "reflection_coefficient": 0.0402, "transmission_coefficient": 0.9611,
            "coefficient_sum": 1.0013, "reflected_energy_fraction": 0.0016, "transmitted_energy_fraction": 0.991,
            "trapped_energy_fraction": 0.007, "energy_drift": 2.7e-5}
    text = "\n".join(format_summary(wave))
    assert "reflection r = 0.0402" in text and "t + r = 1.0013" in text and "reflected 0.160 %" in text
    assert "free end" not in text and "bridging constraint" not in text
    spall = {"model": "dem", "broken_bonds": 1234, "first_failure_time": 8.6e-6, "spall_distance": 6.6e-3,
             "spall_time": 9.0e-6, "theory_spall_distance": 6.0e-3, "theory_spall_time": 9.0e-6}
    text = "\n".join(format_summary(spall))
    assert "broken bonds 1234, the first at 8.6 µs" in text
    assert "spall plane 6.6 mm from the free face at 9 µs; 1D theory 6 mm at 9 µs (+10.00 %, +0.00 %)" in text


@pytest.mark.integration
def test_a_beam_run_defines_no_wave_coefficients(tmp_path):
    """A real 3D beam run (a coarse full CNEM, ~4 s): its summary leaves the 1D wave's coefficients
    undefined (the report used to give a beam a 'transmission_coefficient') and prints u_mean and f0
    against theory with their deviations."""
    run = tmp_path / "beam"
    p = subprocess.run([sys.executable, "-m", "common.cli.main", "run", "validation-tension", "--set", "model=cnem",
                        "--set", "cnem.h=5mm", "--set", "time.duration=300us", "--run-dir", str(run), "--no-progress"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    from common.io.report import summarize

    s = summarize(run)
    assert s["transmission_coefficient"] is None and s["reflection_coefficient"] is None
    assert "u_mean" in p.stdout and "beam theory" in p.stdout and deviation(s["u_mean"], s["theory_u_mean"]) in p.stdout
