"""The notched box's speed-accuracy study (``bdcouple study speed-accuracy --scene notched-fracture``): its error
against the full DEM, the accuracy test, the Pareto front, the regions placed about the notch, on synthetic
rows; and one small real study over the processes (slow)."""
from __future__ import annotations

import json

import pytest

from common.errors import BdcoupleError
from common.io.scene import load_scene
from interface_server.studies.notched_speed import (NotchedRow, best_coupled, coupled_settings, format_table, meets,
                                                    notched_errors, plot, study_runs, verdict)
from interface_server.studies.spall_speed import worst

# the full DEM of docs/validation.md 13.1, seed 0: 13.35 us, the first bond at x = 48.27 mm, 80 broken bonds
REF = {"first_failure_time": 13.35e-6, "first_failure_x": 48.27e-3, "broken_bonds": 80}
D = 2e-3  # the mean diameter at R = 1 mm


def test_errors_by_hand():
    run = {"first_failure_time": 13.50e-6, "first_failure_x": 48.27e-3, "broken_bonds": 78}
    e = notched_errors(run, REF, D)
    assert e["first_failure_time"] == pytest.approx(0.15 / 13.35, rel=1e-12)
    assert e["first_bond"] == 0.0
    assert e["broken_bonds"] == pytest.approx(2 / 80, rel=1e-12)
    assert worst(e) == pytest.approx(2 / 80, rel=1e-12)   # the count is the larger of the two here
    assert meets(e)


def test_another_first_bond_is_an_error_of_one():
    near = {"first_failure_time": 13.35e-6, "first_failure_x": 48.27e-3 + 0.99 * D, "broken_bonds": 80}
    far = dict(near, first_failure_x=48.27e-3 - 1.01 * D)  # the other side of the ligament
    assert notched_errors(near, REF, D)["first_bond"] == 0.0
    e = notched_errors(far, REF, D)
    assert e == {"first_failure_time": 0.0, "first_bond": 1.0, "broken_bonds": 0.0}
    assert worst(e) == 1.0 and not meets(e)


def test_tolerances_of_the_accuracy():
    # first failure 5 % is the bound (inclusive), broken bonds 10 %: just past either fails
    ok = notched_errors({"first_failure_time": 13.35e-6 * 1.049, "first_failure_x": 48.27e-3,
                         "broken_bonds": 88}, REF, D)
    late = notched_errors({"first_failure_time": 13.35e-6 * 1.051, "first_failure_x": 48.27e-3,
                           "broken_bonds": 80}, REF, D)
    many = notched_errors({"first_failure_time": 13.35e-6, "first_failure_x": 48.27e-3, "broken_bonds": 89}, REF, D)
    assert meets(ok) and not meets(late) and not meets(many)


def test_a_run_that_cannot_fracture_has_error_one():
    cnem = {"first_failure_time": None, "first_failure_x": None, "broken_bonds": None}
    e = notched_errors(cnem, REF, D)
    assert e == {"first_failure_time": 1.0, "first_bond": 1.0, "broken_bonds": 1.0}
    assert worst(e) == 1.0 and not meets(e)
    # nothing broken at all in a coupled run: the same
    assert notched_errors({"first_failure_time": None, "first_failure_x": None, "broken_bonds": 0}, REF, D) == e


def test_a_reference_without_fracture_is_refused():
    with pytest.raises(BdcoupleError, match="did not fracture"):
        notched_errors(REF, {"first_failure_time": None, "first_failure_x": None, "broken_bonds": 0}, D)


def _row(label, model, wall, errors, est=None):
    e = worst(errors) if errors else 0.0
    return NotchedRow(label, model, [], wall, wall, est, 300, None, None, None, 80, 13.35e-6, 48.27e-3, 0.0, False,
                      errors, e, None if not errors else meets(errors))


def _rows():
    good = {"first_failure_time": 0.01, "first_bond": 0.0, "broken_bonds": 0.03}
    wrong = {"first_failure_time": 0.0, "first_bond": 1.0, "broken_bonds": 0.0}
    return [_row("full DEM", "dem", 40.0, {}, 50.0),
            _row("full CNEM", "cnem", 3.0, {"first_failure_time": 1.0, "first_bond": 1.0, "broken_bonds": 1.0}),
            _row("A", "coupled", 10.0, good, 12.5),
            _row("B", "coupled", 4.0, wrong, 4.0),            # faster, but another bond broke first
            _row("C", "coupled", 8.0, {"first_failure_time": 0.04, "first_bond": 0.0, "broken_bonds": 0.02}, 10.0),
            _row("D", "coupled", 9.0, {"first_failure_time": 0.002, "first_bond": 0.0, "broken_bonds": 0.0}, 10.0)]


def test_pareto_front_and_best_coupled_run():
    rows = _rows()
    table = format_table(rows, "notched-fracture")
    pareto = {line.split(" | ")[0][2:] for line in table.splitlines()
              if line.startswith("| ") and line.rstrip().endswith("| yes |")}
    # by wall time: CNEM (3 s, 100 %), C (8 s, 4 %), D (9 s, 0.2 %), the full DEM (0); B (4 s, 100 %) ties the
    # CNEM's error at a larger time, A (10 s, 3 %) is beaten by D
    assert pareto == {"full CNEM", "C", "D", "full DEM"}
    assert best_coupled(rows).label == "C"
    v = verdict(rows)
    assert "40.0 s: 5.00x faster" in v and "missed by a factor 1.60" in v and "predicted 5.00x" in v
    rows[4].wall_s = 80.0  # slower than the full DEM: said so
    assert "2.00x slower (a speed-up of 0.50x)" in verdict([rows[0], rows[4]])
    rows[4].wall_s = 5.0  # 8x exactly
    assert "goal is met" in verdict(rows)
    assert verdict(rows[:2]) == "No coupled run meets the accuracy."
    # the CNEM's row: drawn with 100 % on all three, not left out
    assert "| full CNEM | – | – | – | 300 | – / – | 3.0 | – | 13.33x | 80 | 13.35 us | 48.27 mm | 100.0 % / 100.0 % / 100.0 % | " \
           "100.0 % | no |" in table


def test_chart_is_written(tmp_path):
    p = plot(_rows(), tmp_path / "c.png", "notched-fracture", "synthetic")
    assert p.stat().st_size > 20_000   # a readable 11 x 6 in figure at 110 dpi, not an empty canvas


def test_regions_about_the_notch_and_refused_ones():
    long = load_scene("notched-fracture", ["model=dem", "geometry.length=300mm", "geometry.notch_x=150mm"])
    got = [(label, [o for o in ov if o.startswith("regions.dem_")], round(frac, 4))
           for label, ov, frac in coupled_settings(long)]
    assert got[0] == ("coupled, DEM on [130, 170] mm", ["regions.dem_start=130mm", "regions.dem_end=170mm"], 0.1333)
    assert got[2][1] == ["regions.dem_start=135mm", "regions.dem_end=165mm"] and got[2][2] == pytest.approx(0.1)
    runs = study_runs("notched-fracture")
    assert [r[0] for r in runs[:2]] == ["full DEM", "full CNEM (cannot fracture)"]
    assert all("dem.packing=body" in ov for _, ov, _ in runs)
    assert all("coupling.on_crack_in_zone=warn" in ov for label, ov, _ in runs if label.startswith("coupled"))
    # a region of half-length 11 mm with 10 mm zones puts a zone over the notch [48, 52] mm: refused up front
    with pytest.raises(BdcoupleError, match="notch"):
        study_runs("notched-fracture", settings=((11e-3, [], ""),))


@pytest.mark.slow
def test_small_real_study(tmp_path):
    """The full DEM, the full CNEM and one coupled region on the scene itself, over the real processes: the
    coupled run holds the full DEM's particles, so its first bond is the full DEM's (docs/validation.md 13.1)."""
    from interface_server.studies.notched_speed import run_notched_speed

    rows = run_notched_speed(tmp_path / "s", settings=((20e-3, [], ""),))
    assert [r.model for r in rows] == ["dem", "cnem", "coupled"]
    assert rows[1].error == 1.0 and rows[1].broken_bonds is None
    c = rows[2]
    assert c.errors["first_bond"] == 0.0 and c.first_bond_distance == pytest.approx(0.0, abs=1e-12)
    assert c.errors["first_failure_time"] < 0.05   # measured +1.1 % (13.1)
    assert rows[0].particles > c.particles
    data = json.loads((tmp_path / "s" / "results.json").read_text())
    assert len(data) == 3 and (tmp_path / "s" / "speed_accuracy.png").stat().st_size > 20_000


def test_dispatch(tmp_path):
    from interface_server.studies.notched_speed import is_notched_scene
    from interface_server.studies.speed import speed_accuracy

    assert is_notched_scene("notched-fracture")
    assert not is_notched_scene("notched-beam")   # the elastic notch (dem.failure = none): not a fracture study
    assert not is_notched_scene("spall-bar") and not is_notched_scene("no-such-scene")
    # --set is the notched study's only: refused elsewhere before any run starts
    with pytest.raises(BdcoupleError, match="--set"):
        speed_accuracy(tmp_path, scene="validation-tension", overrides=["dem.seed=1"])
