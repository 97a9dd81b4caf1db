"""Malformed scenes stop before any process starts: exit 2, the field named, no traceback.

A table of malformed variants (overrides on a built-in scene, or whole files), each run through
``bdcouple check`` in process; a few through real ``bdcouple check`` / ``bdcouple run`` processes
to show that nothing starts (no run folder) and that no traceback is printed. ``check`` reports
all the errors of a file at once.
"""
from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from common.cli.main import main
from common.errors import SceneError, SceneErrors
from common.io.scene import load_scene

BASE = "chain1d-step"          # 1D coupled, CNEM [0, 12] mm, DEM [10, 20] mm, zone [10, 12] mm
BEAM = "validation-tension"   # 3D, L = 100 mm, D = 20 mm
CP = '{name = "a", model = "dem", x = "15 mm"}'

# (id, scene, overrides, field the message must name)
OVERRIDES = [
    ("name-empty", BASE, ['name=""'], "name"),
    ("name-dash", BASE, ['name="-x"'], "name"),
    ("name-dot", BASE, ['name=".hidden"'], "name"),
    ("name-slash", BASE, ['name="a/b"'], "name"),
    ("name-space", BASE, ['name="a b"'], "name"),
    ("name-65-chars", BASE, ['name="' + "a" * 65 + '"'], "name"),
    ("name-number", BASE, ["name=3"], "name"),
    ("description-number", BASE, ["description=3"], "description"),
    ("model-unknown", BASE, ["model=mixed"], "model"),
    ("model-number", BASE, ["model=1"], "model"),
    ("dim-2", BASE, ["dim=2"], "dim"),
    ("dim-bool", BASE, ["dim=true"], "dim"),
    ("dim-string", BASE, ['dim="3"'], "dim"),
    ("top-unknown", BASE, ["bogus=1"], "bogus"),
    ("section-not-table", BASE, ["geometry=3"], "geometry"),
    ("length-1e300", BASE, ["geometry.length=1e300m"], "geometry.length"),
    ("length-1e300-unchecked", BASE, ["geometry.length=1e300m", "check.plausibility=false"], "geometry.length"),
    ("length-negative", BASE, ["geometry.length=-1mm"], "geometry.length"),
    ("length-zero", BASE, ["geometry.length=0"], "geometry.length"),
    ("length-pressure", BASE, ['geometry.length="20 GPa"'], "geometry.length"),
    ("length-nan", BASE, ["geometry.length=nan"], "geometry.length"),
    ("length-inf", BASE, ["geometry.length=inf"], "geometry.length"),
    ("length-list", BASE, ["geometry.length=[1]"], "geometry.length"),
    ("length-bool", BASE, ["geometry.length=true"], "geometry.length"),
    ("length-text", BASE, ['geometry.length="abc"'], "geometry.length"),
    ("length-20-plain", BASE, ["geometry.length=20"], "geometry.length"),
    ("geometry-kind", BASE, ["geometry.kind=sphere"], "geometry.kind"),
    ("diameter-zero", BASE, ["geometry.diameter=0"], "geometry.diameter"),
    ("E-negative", BASE, ["material.E=-3GPa"], "material.E"),
    ("E-plain-70", BASE, ["material.E=70"], "material.E"),
    ("E-70-Pa", BASE, ['material.E="70 Pa"'], "material.E"),
    ("E-unknown-unit", BASE, ['material.E="72.5 furlongs"'], "material.E"),
    ("E-nan-unit", BASE, ['material.E="nan GPa"'], "material.E"),
    ("nu-half", BASE, ["material.nu=0.5"], "material.nu"),
    ("nu-negative", BASE, ["material.nu=-0.1"], "material.nu"),
    ("rho-tiny", BASE, ["material.rho=1e-300"], "material.rho"),
    ("rho-zero", BASE, ["material.rho=0"], "material.rho"),
    ("rho-g-per-cm3-as-SI", BASE, ["material.rho=2200000"], "material.rho"),
    ("radius-tiny", BASE, ["dem.mean_radius=1e-300"], "dem.mean_radius"),
    ("radius-over-length", BASE, ["dem.mean_radius=5mm"], "dem.mean_radius"),
    ("dispersion", BASE, ["dem.dispersion=0.7"], "dem.dispersion"),
    ("seed-float", BASE, ["dem.seed=1.5"], "dem.seed"),
    ("seed-negative", BASE, ["dem.seed=-1"], "dem.seed"),
    ("seed-huge", BASE, ["dem.seed=99999999999999999999"], "dem.seed"),
    ("E_mu-zero", BASE, ["dem.E_mu=0"], "dem.E_mu"),
    ("r_mu-3", BASE, ["dem.r_mu=3"], "dem.r_mu"),
    ("dem-mass", BASE, ["dem.mass=heavy"], "dem.mass"),
    ("dem-unknown-key", BASE, ["dem.bogus=1"], "dem.bogus"),
    ("h-tiny", BASE, ["cnem.h=1e-300"], "cnem.h"),
    ("h-over-length", BASE, ["cnem.h=10mm"], "cnem.h"),
    ("stabilisation", BASE, ["cnem.stabilisation=2"], "cnem.stabilisation"),
    ("dem_start-outside", BASE, ["regions.dem_start=30mm"], "regions.dem_start"),
    ("dem_lead-huge", BASE, ["regions.dem_lead=1e300"], "regions.dem_lead"),
    ("weight", BASE, ["coupling.weight=quadratic"], "coupling.weight"),
    ("alpha", BASE, ["coupling.alpha=1.5"], "coupling.alpha"),
    ("eps", BASE, ["coupling.eps=0.7"], "coupling.eps"),
    ("l-negative", BASE, ["coupling.l=-1mm"], "coupling.l"),
    ("h_B-over-half-L_B", BASE, ["coupling.h_B=3mm"], "coupling.h_B"),
    ("L_B-too-narrow", BASE, ["coupling.L_B=0.1mm"], "coupling.L_B"),
    ("h_B-below-chain-spacing", BASE, ["coupling.h_B=0.08mm"], "coupling.h_B"),
    ("force-weighting", BASE, ["coupling.force_weighting=x"], "coupling.force_weighting"),
    ("load-kind-number", BASE, ["load.kind=3"], "load.kind"),
    ("load-torque-1d", BASE, ["load.kind=torque", 'load.magnitude="1 N m"'], "load.kind"),
    ("magnitude-1e300", BASE, ["load.magnitude=1e300N"], "load.magnitude"),
    ("magnitude-1e300-unchecked", BASE, ["load.magnitude=1e300N", "check.plausibility=false"], "load.magnitude"),
    ("magnitude-2e9", BASE, ['load.magnitude="2e9 N"'], "load.magnitude"),
    ("magnitude-bool", BASE, ["load.magnitude=true"], "load.magnitude"),
    ("magnitude-length-for-force", BASE, ['load.magnitude="1 m"'], "load.magnitude"),
    ("rise-negative", BASE, ["load.rise_time=-1us"], "load.rise_time"),
    ("rise-huge", BASE, ["load.rise_time=1e300"], "load.rise_time"),
    ("direction-0", BASE, ["load.direction=0"], "load.direction"),
    ("packet-center-outside", "chain1d-reflection", ["load.center=1e300"], "load.center"),
    ("packet-center-past-end", "chain1d-reflection", ["load.center=150mm"], "load.center"),
    ("packet-both-carriers", "chain1d-reflection", ["load.wavelength=2mm"], "load.kh"),
    ("clamped-string", BASE, ['bc.clamped="left"'], "bc.clamped"),
    ("clamped-middle", BASE, ['bc.clamped=["middle"]'], "bc.clamped"),
    ("clamped-loaded-end", BASE, ['bc.clamped=["left", "right"]'], "bc.clamped"),
    ("duration-zero", BASE, ["time.duration=0"], "time.duration"),
    ("duration-plain-10", BASE, ["time.duration=10"], "time.duration"),
    ("duration-1e300", BASE, ["time.duration=1e300"], "time.duration"),
    ("safety-zero", BASE, ["time.safety=0"], "time.safety"),
    ("dt-tiny", BASE, ["time.dt=1e-300"], "time.dt"),
    ("dt-over-duration", BASE, ["time.dt=1ms"], "time.dt"),
    ("allow-unstable-int", BASE, ["time.allow_unstable=1"], "time.allow_unstable"),
    ("interval-zero", BASE, ["outputs.interval=0"], "outputs.interval"),
    ("interval-float", BASE, ["outputs.interval=1.5"], "outputs.interval"),
    ("field-interval-zero", BASE, ["outputs.field_interval=0"], "outputs.field_interval"),
    ("checkpoints-number", BASE, ["outputs.checkpoints=3"], "outputs.checkpoints"),
    ("checkpoints-item", BASE, ["outputs.checkpoints=[3]"], "outputs.checkpoints[0]"),
    ("checkpoint-x-huge", BASE, ['outputs.checkpoints=[{name = "a", model = "dem", x = "1e300 m"}]'],
     "outputs.checkpoints[0].x"),
    ("checkpoint-name-number", BASE, ['outputs.checkpoints=[{name = 3, model = "dem", x = "15 mm"}]'],
     "outputs.checkpoints[0].name"),
    ("checkpoint-name-slash", BASE, ['outputs.checkpoints=[{name = "a/b", model = "dem", x = "15 mm"}]'],
     "outputs.checkpoints[0].name"),
    ("checkpoint-model-list", BASE, ['outputs.checkpoints=[{name = "a", model = [1], x = "15 mm"}]'],
     "outputs.checkpoints[0].model"),
    ("checkpoint-duplicate", BASE, [f"outputs.checkpoints=[{CP}, {CP}]"], "outputs.checkpoints[1].name"),
    ("checkpoint-outside-extent", BASE, ['outputs.checkpoints=[{name = "a", model = "dem", x = "5 mm"}]'],
     "outputs.checkpoints.a.x"),
    ("dir-number", BASE, ["outputs.dir=3"], "outputs.dir"),
    ("dir-empty", BASE, ['outputs.dir=""'], "outputs.dir"),
    ("dir-proc", BASE, ['outputs.dir="/proc/nope"'], "outputs.dir"),
    ("timeout-zero", BASE, ["transport.timeout=0"], "transport.timeout"),
    ("timeout-huge", BASE, ["transport.timeout=1e300"], "transport.timeout"),
    ("affinity", BASE, ["transport.affinity=core0"], "transport.affinity"),
    ("plausibility-int", BASE, ["check.plausibility=3"], "check.plausibility"),
    ("check-unknown-key", BASE, ["check.bogus=1"], "check.bogus"),
    ("override-no-value", BASE, ["novalue"], "--set"),
    ("override-into-value", BASE, ["geometry=3", "geometry.length=1"], "geometry.length"),
    ("beam-h-over-diameter", BEAM, ["model=cnem", "cnem.h=21mm"], "cnem.h"),
    ("beam-packet", BEAM, ["load.kind=packet", 'load.magnitude="1 um"', "load.kh=0.5"], "load.kind"),
    ("beam-radius-over-D6", BEAM, ["dem.mean_radius=4mm"], "dem.mean_radius"),
    ("beam-E_mu-auto-text", BEAM, ['dem.E_mu="automatic"'], "dem.E_mu"),
    ("notched-box-notch-outside-dem", "notched-beam", ["model=coupled", "regions.dem_start=60mm"], "geometry.notch_x"),
]


def _check(args: list[str], caplog) -> tuple[int, str]:
    caplog.clear()
    with caplog.at_level(logging.ERROR, logger="bdcouple"):
        code = main(["check", *args])
    return code, caplog.text


def _sets(overrides: list[str]) -> list[str]:
    return [a for o in overrides for a in ("--set", o)]


def test_the_table_is_large_enough():
    assert len(OVERRIDES) + len(FILES) >= 60


@pytest.mark.parametrize("scene,overrides,field", [o[1:] for o in OVERRIDES], ids=[o[0] for o in OVERRIDES])
def test_malformed_override_exits_2_naming_the_field(scene, overrides, field, caplog, capsys):
    code, text = _check([scene, *_sets(overrides)], caplog)
    assert code == 2, text
    assert f"'{field}'" in text or f"{field} " in text or f"{field}:" in text, text
    assert capsys.readouterr().out == ""  # nothing resolved is printed for a bad scene
    assert len(text) < 5000                # the values are shown cut short


def _long_name(tmp_path: Path) -> Path:
    p = tmp_path / "long.toml"
    p.write_text('name = "' + "x" * 200_000 + '"\n', encoding="utf-8")
    return p


def _file(text: str | bytes, name: str = "s.toml"):
    def make(tmp_path: Path) -> Path:
        p = tmp_path / name
        (p.write_bytes if isinstance(text, bytes) else p.write_text)(text)
        return p
    return make


def _folder(tmp_path: Path) -> Path:
    p = tmp_path / "folder.toml"
    p.mkdir()
    return p


# (id, file maker, field)
FILES = [
    ("non-utf8", _file(b'name = "caf\xe9"\n'), "scene"),
    ("not-toml", _file("name = \n[[[\n"), "scene"),
    ("missing-file", lambda tmp_path: tmp_path / "nope.toml", "scene"),
    ("folder-not-file", _folder, "scene"),
    ("long-name", _long_name, "name"),
    ("date-value", _file("[material]\nE = 1979-05-27\n"), "material.E"),
    ("nested-table", _file("[geometry.sub]\nx = 1\n"), "geometry.sub"),
    ("array-of-tables", _file("[[geometry]]\nlength = 1\n"), "geometry"),
]


@pytest.mark.parametrize("make,field", [f[1:] for f in FILES], ids=[f[0] for f in FILES])
def test_malformed_file_exits_2_naming_the_field(make, field, tmp_path, caplog):
    code, text = _check([str(make(tmp_path))], caplog)
    assert code == 2, text
    assert f"'{field}'" in text, text
    assert len(text) < 5000


def test_check_reports_every_error_of_a_file(tmp_path, caplog):
    """Four independent bad fields: one check names all four (SceneErrors), not only the first."""
    bad = tmp_path / "bad.toml"
    bad.write_text('name = ""\n[material]\nE = 70\nnu = 0.7\n[time]\nduration = "1 furlong"\n', encoding="utf-8")
    code, text = _check([str(bad)], caplog)
    assert code == 2
    for field in ("name", "material.E", "material.nu", "time.duration"):
        assert f"'{field}'" in text, (field, text)
    with pytest.raises(SceneErrors) as info:
        load_scene(bad)
    assert sorted(info.value.fields) == ["material.E", "material.nu", "name", "time.duration"]
    assert isinstance(info.value, SceneError) and info.value.field == "name"  # the single-error API still works


def test_cross_field_errors_are_reported_together():
    """Two independent cross-field rules broken at once (L_B too narrow for h_C, h_B over L_B/2)."""
    with pytest.raises(SceneErrors) as info:
        load_scene(BASE, ["coupling.L_B=0.5mm", "coupling.h_B=0.4mm"])
    assert {"coupling.L_B", "coupling.h_B"} <= set(info.value.fields)


def test_a_single_error_is_a_plain_scene_error():
    with pytest.raises(SceneError) as info:
        load_scene(BASE, ["coupling.alpha=1.7"])
    assert type(info.value) is SceneError and info.value.field == "coupling.alpha"


def test_plausibility_names_the_missing_unit():
    with pytest.raises(SceneError) as info:
        load_scene(BASE, ["material.E=70"])
    assert "did you mean 70 GPa?" in str(info.value)
    with pytest.raises(SceneError, match="did you mean 20 mm"):
        load_scene(BASE, ["geometry.length=20"])
    # the override runs it as written
    s = load_scene(BASE, ["material.E=70", "check.plausibility=false"])
    assert s.material.E == 70.0 and s.check.plausibility is False


# --------------------------------------------------------------------------- real processes
def _cli() -> list[str]:
    exe = Path(sys.executable).parent / "bdcouple"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "common.cli.main"]


@pytest.mark.parametrize("args", [
    ["check", "{non_utf8}"],
    ["run", "{non_utf8}", "--out", "{out}"],
    ["run", "{long}", "--out", "{out}"],
    ["run", BASE, "--set", 'name=""', "--out", "{out}"],
    ["run", BASE, "--set", 'outputs.dir="/proc/nope"'],
    ["run", BASE, "--out", "/proc/nope"],
    ["run", BASE, "--set", "geometry.length=1e300m", "--out", "{out}"],
    ["run", BASE, "--set", "load.magnitude=1e300N", "--out", "{out}"],
    ["run", BASE, "--set", "load.magnitude=1e300N", "--set", "check.plausibility=false", "--out", "{out}"],
], ids=["check-non-utf8", "run-non-utf8", "run-long-name", "run-empty-name", "run-dir-proc", "run-out-proc",
        "run-length-1e300", "run-force-1e300", "run-force-1e300-unchecked"])
def test_real_process_exits_2_without_traceback_and_starts_nothing(args, tmp_path):
    non_utf8 = tmp_path / "latin1.toml"
    non_utf8.write_bytes(b'name = "caf\xe9"\n')
    out = tmp_path / "out"
    subs = {"{non_utf8}": str(non_utf8), "{long}": str(_long_name(tmp_path)), "{out}": str(out)}
    cmd = _cli() + [subs.get(a, a) for a in args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    assert "ERROR" in proc.stderr and len(proc.stderr) < 5000
    assert not out.exists() and not (tmp_path / "runs").exists()  # no run folder: nothing started
