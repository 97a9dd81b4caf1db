"""The fracture speed-accuracy study's error: relative errors against the full DEM, 1 for no fracture."""
from __future__ import annotations

import numpy as np
import pytest

from interface_server.studies.spall_speed import format_table, spall_errors, worst, SpallRow

REF = {"first_failure_time": 8.5e-6, "spall_distance": 6.2e-3, "broken_bonds": 1000, "spall_time": 9e-6}


def _face(scale=1.0):
    t = np.linspace(0.0, 16e-6, 801)
    return t, scale * np.sin(2e5 * t) * (t > 7e-6)


def test_errors_by_hand():
    run = {"first_failure_time": 8.67e-6, "spall_distance": 6.5e-3, "broken_bonds": 1100}
    e = spall_errors(run, REF, _face(1.03), _face())
    assert e["first_failure_time"] == pytest.approx(0.17 / 8.5, rel=1e-12)
    assert e["spall_distance"] == pytest.approx(0.3 / 6.2, rel=1e-12)
    assert e["broken_bonds"] == pytest.approx(0.1, rel=1e-12)
    # a history 3 % larger everywhere (up to the reference's spall time): rel L2 = 3 % (resampling of a smooth
    # history on the common grid: < 1e-3 of it)
    assert e["free_face_rel_l2"] == pytest.approx(0.03, rel=1e-3)
    assert worst(e) == pytest.approx(0.1, rel=1e-12)


def test_a_run_that_cannot_fracture_has_error_one():
    cnem = {"first_failure_time": None, "spall_distance": None, "broken_bonds": None}
    e = spall_errors(cnem, REF, None, _face())
    assert e == {"first_failure_time": 1.0, "spall_distance": 1.0, "broken_bonds": 1.0, "free_face_rel_l2": 1.0}
    assert worst(e) == 1.0
    rows = [SpallRow("full DEM", "dem", [], 4.0, 9000, 1000, 8.5e-6, 6.2e-3, False, {}, 0.0),
            SpallRow("full CNEM", "cnem", [], 1.0, None, None, None, None, False, e, 1.0)]
    table = format_table(rows, "spall-bar")
    assert "| full CNEM | – | 1.0 | 4.00x | – | – | – | 100.0 % / 100.0 % / 100.0 % / 100.0 % | 100.0 % |" in table
