"""Scene files: one TOML file for the whole run, parsed into frozen dataclasses.

A scene has a section per concern (geometry, material, dem, cnem, regions,
coupling, load, bc, time, outputs, transport, check). Quantities may carry units
(``"20 mm"``, ``"72.5 GPa"``, ``"0.5 us"``) or be plain SI numbers; they are
converted to SI here, once. Validation names the bad field, its value and the
allowed range (:class:`common.errors.SceneError`); every field is checked and all
the errors of a file are reported at once (:class:`common.errors.SceneErrors`), the
cross-field rules once every field is valid. Physical quantities outside plausible
ranges (a forgotten unit) are refused too (:mod:`common.io.plausibility`) unless
``check.plausibility = false``.

Built-in scenes live in ``common/io/scenes/*.toml``. ``--set section.key=value``
overrides are applied to the raw table before validation, so they are checked
exactly like the file.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
from importlib import resources
from pathlib import Path
from typing import Any

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from common.errors import SceneError, SceneErrors, UnitError
from common.io.scene_sections import (  # noqa: F401 (the scene's names, importable from here)
    BC, Check, CheckPoint, CNEM, CONTACTS, Coupling, DEM, DEM_ENGINES, FAILURES, FORCE_WEIGHTINGS,
    GEOMETRIES, Geometry, Load, LOAD_KINDS, Material, MODELS, Outputs, PACKET_CLEARANCE, Regions,
    Scene, Time, Transport, WEIGHTS)
from common.io.units import parse_quantity
from common.numerics.model1d import default_packet_center


# --------------------------------------------------------------------------- schema
# field -> (dimension or python type, allowed description)
_Q = "quantity"

_SCHEMA: dict[str, dict[str, tuple[str, str]]] = {
    "geometry": {"kind": ("choice:" + ",".join(GEOMETRIES), ""), "length": ("length", ">0"),
                 "diameter": ("length", ">0"), "width": ("length", ">0"), "height": ("length", ">0"),
                 "notch_x": ("length", ">0"), "notch_width": ("length", ">0"), "notch_depth": ("length", ">0"),
                 "notch_sides": ("choice:top,both", "")},
    "material": {"E": ("pressure", ">0"), "nu": ("dimensionless", "[0,0.5)"), "rho": ("density", ">0"),
                 "tensile_strength": ("pressure|auto", ">0")},
    "dem": {"mean_radius": ("length", ">0"), "dispersion": ("dimensionless", "[0,0.5)"),
            "seed": ("int", "[0,4294967295]"),
            "bond_gap": ("dimensionless", "[0,0.5)"), "E_mu": ("pressure|auto", ">0"),
            "nu_mu": ("dimensionless", "[0,0.5)"), "r_mu": ("dimensionless|auto", "(0,2)"), "mass": ("choice:uniform,inertia", ""),
            "failure": ("choice:" + ",".join(FAILURES), ""), "failure_stress": ("choice:normal,von_mises", ""),
            "strength": ("pressure|auto", ">0"), "contacts": ("choice:" + ",".join(CONTACTS), ""),
            "friction": ("dimensionless", "[0,10]"), "engine": ("choice:" + ",".join(DEM_ENGINES), ""),
            "ranks": ("int", "[1,4096]"), "packing": ("choice:region,body", "")},
    "cnem": {"h": ("length", ">0"), "stabilisation": ("dimensionless", "[0,1]"),
             "mass": ("choice:inertia,lumped", "")},
    "regions": {"dem_start": ("length", ">=0"), "dem_lead": ("length|auto", ">=0"), "dem_end": ("length|auto", ">0"),
                "dem_regions": ("list", ""),
                "dem": ("choice:given,auto", ""), "auto_threshold": ("dimensionless", "(0,1]"),
                "auto_record": ("str", "")},
    "coupling": {"weight": ("choice:" + ",".join(WEIGHTS), ""), "alpha": ("dimensionless", "(0,1)"),
                 "eps": ("dimensionless", "(0,0.5)"), "l": ("length|auto", ">=0"), "h_B": ("length|auto", ">0"),
                 "L_B": ("length|auto", ">0"), "force_weighting": ("choice:" + ",".join(FORCE_WEIGHTINGS), ""),
                 "on_crack_in_zone": ("choice:stop,warn", "")},
    "load": {"kind": ("choice:" + ",".join(LOAD_KINDS), ""), "magnitude": ("any", ""),
             "rise_time": ("time", ">=0"), "center": ("length|auto", ""), "width": ("length|auto", ">0"),
             "wavelength": ("length|auto", ">0"), "kh": ("dimensionless|auto", ">=0"), "direction": ("int", "-1 or 1"),
             "pulse_duration": ("time", ">0"), "face": ("choice:auto,end,start", "")},
    "bc": {"clamped": ("list", "")},
    "time": {"duration": ("time", ">0"), "safety": ("dimensionless", "(0,1]"), "dt": ("time|auto", ">0"),
             "allow_unstable": ("bool", "")},
    "outputs": {"interval": ("int", "[1,1000000000]"), "field_interval": ("int", "[1,1000000000]"),
                "checkpoints": ("list", ""), "dir": ("path", ""),
                "checkpoint_interval": ("steps|time", "0 (off), steps in [1,1000000000], or a time > 0")},
    "transport": {"timeout": ("time", "(0,604800]"), "handshake_timeout": ("time", "(0,604800]"),
                  "setup_timeout": ("time", "(0,604800]"), "affinity": ("choice:auto,none,dem-core", ""),
                  "mode": ("choice:peer,client", ""), "tls": ("path", ""), "tls_mutual": ("bool", ""),
                  "password_file": ("path", "")},
    "check": {"plausibility": ("bool", "")},
}
_TOP = {"name", "description", "model", "dim"}
# a scene name becomes the run id's prefix (a folder name and a Zenoh key expression): short and plain
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,63}")
NAME_RULE = "1-64 characters of A-Z a-z 0-9 . _ -, not starting with '.' or '-'"
MAX_DESCRIPTION = 10_000  # characters
MAX_PATH = 4096  # characters of outputs.dir
# every quantity's magnitude (SI) lies in [MIN_MAGNITUDE, MAX_MAGNITUDE] or is 0, whatever check.plausibility
# says: beyond it the solvers' products of a few quantities (energies, stiffnesses squared) leave float64
MIN_MAGNITUDE, MAX_MAGNITUDE = 1e-30, 1e30
_LOAD_MAGNITUDE_DIM = {"packet": "length", "step": "force", "transverse": "force", "torque": "torque",
                       "velocity": "velocity", "none": "dimensionless", "pulse": "pressure"}


class _Errors(list):
    """SceneErrors collected over a file, raised together: one as itself, several as SceneErrors."""

    def run(self, fn, *args):
        """Call ``fn(*args)``; a SceneError it raises is recorded (returns None) instead of propagating."""
        try:
            return fn(*args)
        except SceneErrors as exc:
            self.extend(exc.errors)
        except SceneError as exc:
            self.append(exc)
        return None

    def raise_if_any(self) -> None:
        if len(self) == 1:
            raise self[0]
        if self:
            raise SceneErrors(list(self))


def _check_range(fieldname: str, raw: object, v: float, rule: str) -> None:
    ok = True
    if rule == ">0":
        ok = v > 0
    elif rule == ">=0":
        ok = v >= 0
    elif rule == ">=1":
        ok = v >= 1
    elif rule.startswith(("(", "[")):
        lo, hi = (float(t) for t in rule[1:-1].split(","))
        ok = (v > lo if rule[0] == "(" else v >= lo) and (v < hi if rule[-1] == ")" else v <= hi)
    if not ok:
        raise SceneError(fieldname, raw, f"must be {rule}")


def _check_magnitude(fieldname: str, raw: object, v: float) -> None:
    """The hard limit of every quantity (not lifted by check.plausibility = false)."""
    if v != 0.0 and not MIN_MAGNITUDE <= abs(v) <= MAX_MAGNITUDE:
        raise SceneError(fieldname, raw, f"a magnitude between {MIN_MAGNITUDE:g} and {MAX_MAGNITUDE:g} in SI units "
                         "(or 0 where zero is allowed): beyond it the solvers' arithmetic overflows")


def _steps_or_time(fname: str, raw: object) -> int | float:
    """An integer: steps (0: off); \"off\": 0; a time with its unit (\"50 us\"; a plain number in a string is
    SI): seconds, a float."""
    allowed = "0 (off), an integer number of steps in [1,1000000000], or a time > 0 with its unit (e.g. \"50 us\")"
    if isinstance(raw, bool) or not isinstance(raw, (int, str)):
        raise SceneError(fname, raw, allowed)
    if isinstance(raw, int):
        if not 0 <= raw <= 1_000_000_000:
            raise SceneError(fname, raw, allowed)
        return raw
    if raw.strip() in ("off", "0"):
        return 0
    try:
        v = parse_quantity(raw, "time", field=fname)
    except UnitError as exc:
        raise SceneError(fname, raw, f"{allowed}: {exc}") from None
    if not v > 0:
        raise SceneError(fname, raw, allowed)
    _check_magnitude(fname, raw, v)
    return float(v)


def _convert(section: str, key: str, raw: object) -> Any:
    kind, rule = _SCHEMA[section][key]
    fname = f"{section}.{key}"
    if kind == "steps|time":
        return _steps_or_time(fname, raw)
    if kind.startswith("choice:"):
        choices = kind[len("choice:"):].split(",")
        if not isinstance(raw, str) or raw not in choices:
            raise SceneError(fname, raw, "one of " + ", ".join(choices))
        return raw
    if kind == "int":
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise SceneError(fname, raw, "an integer " + rule)
        if rule == "-1 or 1":
            if raw not in (-1, 1):
                raise SceneError(fname, raw, rule)
        else:
            _check_range(fname, raw, raw, rule)
        return raw
    if kind == "bool":
        if not isinstance(raw, bool):
            raise SceneError(fname, raw, "true or false")
        return raw
    if kind == "str":
        if not isinstance(raw, str):
            raise SceneError(fname, raw, "a string")
        return raw
    if kind == "path":
        if not isinstance(raw, str) or not raw.strip() or "\0" in raw or len(raw) > MAX_PATH:
            raise SceneError(fname, raw, f"a folder path: a non-empty string of at most {MAX_PATH} characters")
        return raw
    if kind in ("list", "any"):
        return raw
    auto = kind.endswith("|auto")
    dim = kind.split("|")[0]
    if auto and raw == "auto":
        return None
    try:
        v = parse_quantity(raw, dim, field=fname)
    except UnitError as exc:
        raise SceneError(fname, raw, str(exc) + (" (or \"auto\")" if auto else "")) from None
    if rule:
        _check_range(fname, raw, v, rule)
    _check_magnitude(fname, raw, v)
    return v


def _defaults(cls) -> dict:
    return {f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()
            for f in dataclasses.fields(cls)}


def _top_level(raw: dict, errs: _Errors) -> tuple[str, str, str, int]:
    """name, description, model, dim (each error recorded; a bad one replaced by its default)."""
    name = raw.get("name", "unnamed")
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        errs.append(SceneError("name", name, NAME_RULE))
        name = "unnamed"
    description = raw.get("description", "")
    if not isinstance(description, str) or len(description) > MAX_DESCRIPTION:
        errs.append(SceneError("description", description, f"a string of at most {MAX_DESCRIPTION} characters"))
        description = ""
    model = raw.get("model", "coupled")
    if not isinstance(model, str) or model not in MODELS:
        errs.append(SceneError("model", model, "one of " + ", ".join(MODELS)))
        model = "coupled"
    dim = raw.get("dim", 1)
    if isinstance(dim, bool) or dim not in (1, 3) or not isinstance(dim, int):
        errs.append(SceneError("dim", dim, "1 or 3"))
        dim = 1
    return name, description, model, dim


def _dem_regions(items: object, errs: _Errors) -> tuple[tuple[float, float], ...]:
    """``regions.dem_regions = [["20 mm", "40 mm"], ["60 mm", "80 mm"]]``: several DEM regions, SI, in order."""
    rule = 'a list of [start, end] pairs of lengths, e.g. [["20 mm", "40 mm"], ["60 mm", "80 mm"]]'
    if not isinstance(items, list) or not 1 <= len(items) <= 64:
        errs.append(SceneError("regions.dem_regions", items, rule + " (1 to 64 of them)"))
        return ()
    out = []
    for i, it in enumerate(items):
        if not isinstance(it, list) or len(it) != 2:
            errs.append(SceneError(f"regions.dem_regions[{i}]", it, rule))
            return ()
        fname, pair = f"regions.dem_regions[{i}]", []
        for v in it:
            try:
                q = parse_quantity(v, "length", field=fname)
                _check_range(fname, v, q, ">=0")
                _check_magnitude(fname, v, q)
            except UnitError as exc:
                errs.append(SceneError(fname, it, str(exc)))
                return ()
            except SceneError as exc:
                errs.append(exc)
                return ()
            pair.append(q)
        if not pair[0] < pair[1]:
            errs.append(SceneError(f"regions.dem_regions[{i}]", it, "start < end"))
            return ()
        if out and pair[0] <= out[-1][1]:
            errs.append(SceneError(f"regions.dem_regions[{i}]", it, "after the previous region, not overlapping it"))
            return ()
        out.append((float(pair[0]), float(pair[1])))
    return tuple(out)


def _checkpoints(items: object, errs: _Errors) -> tuple[CheckPoint, ...]:
    if not isinstance(items, (list, tuple)):
        errs.append(SceneError("outputs.checkpoints", items, "a list of tables {name = \"...\", model = \"dem\"|\"cnem\", "
                               "x = \"<length>\"}"))
        return ()
    cps, names = [], set()
    for i, cp in enumerate(items):
        fname = f"outputs.checkpoints[{i}]"
        if not isinstance(cp, dict) or set(cp) != {"name", "model", "x"}:
            errs.append(SceneError(fname, cp, "a table {name = \"...\", model = \"dem\"|\"cnem\", x = \"<length>\"}"))
            continue
        ok = True
        if not isinstance(cp["name"], str) or not NAME_PATTERN.fullmatch(cp["name"]) or cp["name"] in names:
            errs.append(SceneError(fname + ".name", cp["name"], NAME_RULE + ", each checkpoint's its own"))
            ok = False
        if not isinstance(cp["model"], str) or cp["model"] not in ("dem", "cnem"):
            errs.append(SceneError(fname + ".model", cp["model"], "dem or cnem"))
            ok = False
        try:
            x = parse_quantity(cp["x"], "length", field=fname + ".x")
            _check_magnitude(fname + ".x", cp["x"], x)
        except UnitError as exc:
            errs.append(SceneError(fname + ".x", cp["x"], str(exc)))
            ok = False
        except SceneError as exc:
            errs.append(exc)
            ok = False
        if ok:
            names.add(cp["name"])
            cps.append(CheckPoint(cp["name"], cp["model"], x))
    return tuple(cps)


def build_scene(raw: dict, text: str = "") -> Scene:
    """Validate a raw scene table (as read from TOML) and return the :class:`Scene`.

    Every field is checked and every error recorded; a file with one error raises that
    :class:`SceneError`, with several a :class:`SceneErrors` holding them all. The cross-field
    rules (:func:`_check_consistency`) run once every field is valid (on defaults standing in
    for bad fields they would report errors the file does not have)."""
    if not isinstance(raw, dict):
        raise SceneError("<scene>", type(raw).__name__, "a TOML table")
    errs = _Errors()
    for key in raw:
        if key not in _TOP and key not in _SCHEMA:
            errs.append(SceneError(key, raw[key], "unknown section or key; known: "
                                   + ", ".join(sorted(_TOP | set(_SCHEMA)))))
    name, description, model, dim = _top_level(raw, errs)

    conv: dict[str, dict] = {}
    raw_tables: dict[str, dict] = {}
    for section, keys in _SCHEMA.items():
        table = raw.get(section, {})
        if not isinstance(table, dict):
            errs.append(SceneError(section, table, "a table [" + section + "]"))
            table = {}
        raw_tables[section] = table
        out = {}
        for key, value in table.items():
            if key not in keys:
                errs.append(SceneError(f"{section}.{key}", value, "unknown key; known: " + ", ".join(keys)))
                continue
            v = errs.run(_convert, section, key, value)
            if v is not None or (value == "auto" and _SCHEMA[section][key][0].endswith("|auto")):
                out[key] = v  # None: "auto" where the field takes it (a refused "auto" keeps the default)
        conv[section] = out

    # load magnitude: its dimension depends on the load kind
    load_kind = conv["load"].get("kind", Load.kind)
    if load_kind == "none":
        conv["load"].pop("magnitude", None)  # no load: a leftover magnitude is ignored
    elif "magnitude" in conv["load"]:
        rawmag = raw_tables["load"]["magnitude"]
        try:
            mag = parse_quantity(rawmag, _LOAD_MAGNITUDE_DIM[load_kind], field="load.magnitude")
            _check_magnitude("load.magnitude", rawmag, mag)
            conv["load"]["magnitude"] = mag
        except UnitError as exc:
            errs.append(SceneError("load.magnitude", rawmag, str(exc)))
            del conv["load"]["magnitude"]
        except SceneError as exc:
            errs.append(exc)
            del conv["load"]["magnitude"]

    clamped = conv["bc"].get("clamped", list(BC.clamped))
    if not isinstance(clamped, (list, tuple)) or any(not isinstance(c, str) or c not in ("left", "right")
                                                     for c in clamped):
        errs.append(SceneError("bc.clamped", clamped, "a list of \"left\" and/or \"right\""))
        clamped = BC.clamped
    conv["bc"]["clamped"] = tuple(clamped)
    conv["outputs"]["checkpoints"] = _checkpoints(conv["outputs"].get("checkpoints", []), errs)
    if "dem_regions" in conv["regions"]:
        conv["regions"]["dem_regions"] = _dem_regions(conv["regions"]["dem_regions"], errs)

    if conv["check"].get("plausibility", Check.plausibility):
        from common.io.plausibility import check_fields

        errs.extend(check_fields(conv, raw_tables))
    errs.raise_if_any()

    _resolve_auto_coupling(conv)
    _resolve_auto_lead(conv)
    if conv["load"].get("face") == "auto":
        conv["load"]["face"] = "start" if model == "coupled" and load_kind == "pulse" else "end"

    scene = Scene(
        name=name, description=description, model=model, dim=dim,
        geometry=Geometry(**{**_defaults(Geometry), **conv["geometry"]}),
        material=Material(**{**_defaults(Material), **conv["material"]}),
        dem=DEM(**{**_defaults(DEM), **conv["dem"]}),
        cnem=CNEM(**{**_defaults(CNEM), **conv["cnem"]}),
        regions=Regions(**{**_defaults(Regions), **conv["regions"]}),
        coupling=Coupling(**{**_defaults(Coupling), **conv["coupling"]}),
        load=Load(**{**_defaults(Load), **conv["load"]}),
        bc=BC(**{**_defaults(BC), **conv["bc"]}),
        time=Time(**{**_defaults(Time), **conv["time"]}),
        outputs=Outputs(**{**_defaults(Outputs), **conv["outputs"]}),
        transport=Transport(**{**_defaults(Transport), **conv["transport"]}),
        check=Check(**{**_defaults(Check), **conv["check"]}),
        text=text,
    )
    _check_consistency(scene)
    return scene


def _resolve_auto_coupling(conv: dict) -> None:
    """Replace ``"auto"`` (None) h_B and L_B by the paper section 4.3 rules (SI), from h_C and the
    mean particle radius; ``coupling.auto`` records which were chosen (l stays None = h_B)."""
    from common.numerics.coupling_rules import resolve

    cp = conv["coupling"]
    auto = tuple(k for k in ("h_B", "L_B", "l") if k in cp and cp[k] is None)
    if not {"h_B", "L_B"} & set(auto):
        if auto:
            cp["auto"] = auto
        return
    ch = resolve(cp.get("h_B", Coupling.h_B), cp.get("L_B", Coupling.L_B), None,
                 h_C=conv["cnem"].get("h", CNEM.h), h_D=conv["dem"].get("mean_radius", DEM.mean_radius))
    for k in ("h_B", "L_B"):
        if k in auto:
            cp[k] = ch[k].value
    cp["auto"] = auto


def _resolve_auto_lead(conv: dict) -> None:
    """``regions.dem_lead = "auto"`` (None): DEM_LEAD_RADII mean particle radii (SI)."""
    from common.numerics.coupling_rules import DEM_LEAD_RADII

    reg = conv["regions"]
    if "dem_lead" in reg and reg["dem_lead"] is None:
        reg["dem_lead"] = DEM_LEAD_RADII * conv["dem"].get("mean_radius", DEM.mean_radius)


def _check_notched_box(s: Scene, errs: _Errors) -> None:
    """The notched box is a 3D specimen; the notch must leave a ligament and miss the ends; coupled, it must lie
    in the pure part of a DEM region (the CNEM's parts are plain boxes)."""
    g = s.geometry
    if s.dim != 3:  # dim missing (it defaults to 1) or wrong: the field to fix is dim
        errs.append(SceneError("dim", s.dim, "3 for geometry.kind = 'notched-box' (dim defaults to 1: write dim = 3 "
                                             "at the top of the file)"))
        return
    x1, x2 = g.notch_x - g.notch_width / 2, g.notch_x + g.notch_width / 2
    if s.model == "coupled":
        L, L_B = g.length, s.coupling.L_B
        pure = [(a + (L_B if a > 0 else 0.0), b - (L_B if b < L else 0.0)) for a, b in s.dem_regions]
        if not any(a <= x1 and x2 <= b for a, b in pure):
            errs.append(SceneError("geometry.notch_x", g.notch_x, f"a notch [{x1:g}, {x2:g}] m inside the pure part of "
                                   "a DEM region (" + ", ".join(f"[{a:g}, {b:g}] m" for a, b in pure)
                                   + "): the continuum's parts are plain boxes"))
    if s.model != "cnem" and 2 * s.dem.mean_radius > min(g.notch_width, g.notch_depth):
        errs.append(SceneError("dem.mean_radius", s.dem.mean_radius, f"at most half the notch's width and depth "
                               f"({min(g.notch_width, g.notch_depth) / 2:g} m): particles must resolve it"))
    if s.model == "dem":
        return
    if not (s.cnem.h <= x1 and x2 <= g.length - s.cnem.h):
        errs.append(SceneError("geometry.notch_x", g.notch_x, f"a notch [{x1:g}, {x2:g}] m at least cnem.h = "
                               f"{s.cnem.h:g} m from both ends of [0, {g.length:g}] m"))
    deep = g.height / 2 if g.notch_sides == "both" else g.height
    if not g.notch_depth < deep - s.cnem.h / 2:
        errs.append(SceneError("geometry.notch_depth", g.notch_depth, f"< {deep:g} m - h/2 (a ligament must remain)"))
    if s.cnem.h > min(g.width, g.height):
        errs.append(SceneError("cnem.h", s.cnem.h, f"at most min(width, height) = {min(g.width, g.height):g} m"))


def _check_consistency(s: Scene) -> None:
    """Cross-field rules (each error names one field; all of them are reported)."""
    errs = _Errors()
    L = s.geometry.length
    r = 2 * s.dem.mean_radius
    expected_geometry = "bar1d" if s.dim == 1 else "cylinder"
    if s.geometry.kind == "notched-box":
        _check_notched_box(s, errs)
    elif s.dim == 1 and s.geometry.kind == "cylinder":  # a 3D scene without its dim (which defaults to 1)
        errs.append(SceneError("dim", s.dim, "3 for geometry.kind = 'cylinder' (dim defaults to 1: write dim = 3 "
                                             "at the top of the file)"))
    elif s.geometry.kind != expected_geometry:
        errs.append(SceneError("geometry.kind", s.geometry.kind, f"{expected_geometry} for dim = {s.dim}"))
    if s.load.kind == "pulse":
        if s.dim != 3:
            raise SceneError("load.kind", s.load.kind, "packet, step, velocity or none in 1D (a pulse needs dim = 3)")
        if not s.load.pulse_duration > s.load.rise_time:
            raise SceneError("load.pulse_duration", s.load.pulse_duration,
                             f"> load.rise_time = {s.load.rise_time:g} s (the pulse rises, then decays to zero)")
    if s.load.face != "end":
        if s.load.kind != "pulse":
            errs.append(SceneError("load.face", s.load.face, f"end for a {s.load.kind} load (only a pulse strikes "
                                   "the face x = 0)"))
        elif "left" in s.bc.clamped:
            errs.append(SceneError("bc.clamped", list(s.bc.clamped), "without \"left\": load.face = start strikes x = 0"))
        if s.dem.engine != "builtin" and s.model != "cnem":
            errs.append(SceneError("load.face", s.load.face, "end with dem.engine = " + s.dem.engine))
    if s.dem.failure != "none" or s.dem.contacts != "none":
        if s.dim != 3:
            raise SceneError("dem.failure" if s.dem.failure != "none" else "dem.contacts",
                             s.dem.failure if s.dem.failure != "none" else s.dem.contacts, "none in 1D (3D DEM only)")
    if s.dem.engine != "builtin" and s.dim != 3 and s.model != "cnem":
        errs.append(SceneError("dem.engine", s.dem.engine, "builtin in 1D (the other engines are 3D)"))
    if s.dem.ranks != 1 and s.dem.engine == "builtin":
        errs.append(SceneError("dem.ranks", s.dem.ranks, "1 with dem.engine = builtin (it runs on one process)"))
    if s.dem.failure != "none" and s.dem.strength is None and s.material.tensile_strength is None:
        raise SceneError("dem.strength", "auto", "a micro strength (e.g. \"150 MPa\"), or \"auto\" with "
                         "material.tensile_strength given")
    if s.dim == 1 and s.load.kind in ("transverse", "torque"):
        errs.append(SceneError("load.kind", s.load.kind, "packet, step, velocity or none in 1D"))
    if s.dim == 3:
        if s.load.kind == "packet":
            errs.append(SceneError("load.kind", s.load.kind, "step, transverse, torque, velocity or none in 3D"))
        if s.geometry.kind == "cylinder" and s.dem.mean_radius > s.geometry.diameter / 6 and s.model != "cnem":
            errs.append(SceneError("dem.mean_radius", s.dem.mean_radius, f"at most diameter/6 = "
                                   f"{s.geometry.diameter / 6:g} m (three particles across the radius)"))
        if s.geometry.kind == "cylinder" and s.model != "dem" and s.cnem.h > s.geometry.diameter:
            errs.append(SceneError("cnem.h", s.cnem.h, f"at most the diameter {s.geometry.diameter:g} m "
                                   "(one ring of nodes at least)"))
    if s.model != "cnem" and r > L / 4:
        errs.append(SceneError("dem.mean_radius", s.dem.mean_radius, f"at most length/8 = {L / 8:g} m"))
    if s.model != "dem" and s.cnem.h > L / 4:
        errs.append(SceneError("cnem.h", s.cnem.h, f"at most length/4 = {L / 4:g} m"))
    if s.model == "coupled":
        _check_zones(s, errs, r)
    if s.load.kind in ("step", "transverse", "torque") and "right" in s.bc.clamped:
        errs.append(SceneError("bc.clamped", list(s.bc.clamped), f"the loaded end x = length free: a {s.load.kind} "
                               "load at a clamped end does nothing (clamp \"left\" only, or load.kind = velocity/none)"))
    if s.load.kind == "packet":
        _check_packet(s, errs)
    if s.time.dt is not None and s.time.dt > s.time.duration:
        errs.append(SceneError("time.dt", s.time.dt, f"<= time.duration = {s.time.duration:g} s"))
    for cp in s.outputs.checkpoints:
        exts = list(s.dem_extents) if cp.model == "dem" else list(s.cnem_extents)
        if exts and not any(e[0] <= cp.x <= e[1] for e in exts):
            errs.append(SceneError(f"outputs.checkpoints.{cp.name}.x", cp.x, f"inside the {cp.model} extent "
                                   + " or ".join(f"[{e[0]:g}, {e[1]:g}] m" for e in exts)))
    errs.raise_if_any()


def _check_zones(s: Scene, errs: _Errors, r: float) -> None:
    """A coupled scene's DEM regions and bridging zones: each zone inside the body with a pure CNEM part of
    2 h_C beside it, both models having dofs in it, a pure DEM part between a region's zones, the leads
    clear of each other."""
    L, L_B, h_C, lead = s.geometry.length, s.coupling.L_B, s.cnem.h, s.regions.dem_lead
    lb, hb = (f"auto = {v:g} m (paper 4.3 rule; set it by hand)" if k in s.coupling.auto else v
              for k, v in (("L_B", L_B), ("h_B", s.coupling.h_B)))
    several = bool(s.regions.dem_regions)
    regs = s.dem_regions
    if several:   # the regions' own fields: the start / end checks below name them
        where = "regions.dem_regions"
        start_f = end_f = where
        if regs[-1][1] > L:
            errs.append(SceneError(where, [list(x) for x in regs], f"inside [0, length = {L:g} m]"))
            return
    else:
        start_f, end_f = "regions.dem_start", "regions.dem_end"
        a, b = regs[0]
        if s.regions.dem_end is not None and not a < b <= L:
            errs.append(SceneError("regions.dem_end", b, f"in (dem_start = {a:g} m, length = {L:g} m]"))
            return
        if not a < L:
            errs.append(SceneError("regions.dem_start", a, f"inside (0, length = {L:g} m)"))
            return
    if regs[0][0] <= 0 and regs[-1][1] >= L and len(regs) == 1:
        errs.append(SceneError(start_f, regs[0][0], f"inside (0, length = {L:g} m), or 0 with regions.dem_end "
                               "below the length (a DEM at the body's start)"))
        return
    for a, b in regs:
        n_z = (a > 0) + (b < L)
        if (b - a) - L_B * n_z < 2 * r:
            errs.append(SceneError("coupling.L_B", lb, (f"leaves no pure DEM part in [{a:g}, {b:g}] m ({n_z} "
                                   f"zone(s) of L_B); make it smaller" + (" or the DEM region longer"
                                                                           if n_z > 1 else ""))))
        if 0 < a < 2 * h_C:
            errs.append(SceneError(start_f, a, f">= 2 h_C = {2 * h_C:g} m (a pure CNEM part)"))
        if b < L and L - b < 2 * h_C:
            errs.append(SceneError(end_f, b, f"<= length - 2 h_C = {L - 2 * h_C:g} m (a pure CNEM part)"))
        if a > 0 and lead >= a:
            errs.append(SceneError("regions.dem_lead", lead, f"below dem_start = {a:g} m (the DEM's start)"))
        if b < L and lead >= L - b:
            errs.append(SceneError("regions.dem_lead", lead, f"below length - the DEM's end = {L - b:g} m"))
    for (_, b), (a2, _) in zip(regs, regs[1:]):   # a CNEM part between two regions
        if a2 - b < 2 * h_C:
            errs.append(SceneError("regions.dem_regions", [list(x) for x in regs],
                                   f"regions {2 * h_C:g} m (2 h_C, a pure CNEM part) apart at least: [{b:g}, {a2:g}] m "
                                   "lies between two"))
        if 2 * lead >= a2 - b:
            errs.append(SceneError("regions.dem_lead", lead, f"below half the gap [{b:g}, {a2:g}] m between two DEM "
                                   "regions (their packings must not meet)"))
    if s.coupling.L_B < 2 * max(r, h_C):
        errs.append(SceneError("coupling.L_B", lb, f">= 2 max(particle spacing, h_C) = {2 * max(r, h_C):g} m "
                               "so both models have dofs in it"))
    if s.coupling.h_B > s.coupling.L_B / 2:
        errs.append(SceneError("coupling.h_B", hb, f"<= L_B/2 = {s.coupling.L_B / 2:g} m (two mediator cells "
                               "at least)"))
    if s.dim == 1 and s.coupling.h_B < r * (1 - 1e-9):
        errs.append(SceneError("coupling.h_B", hb, f">= the chain's spacing 2 dem.mean_radius = {r:g} m in 1D "
                               "(a finer mediator has more nodes than the particles it couples: A is singular)"))


def _check_packet(s: Scene, errs: _Errors) -> None:
    """A wave packet: its carrier given once, its centre inside the bar, clear of the bridging zone."""
    ld, L = s.load, s.geometry.length
    if ld.wavelength is not None and ld.kh is not None:
        errs.append(SceneError("load.kh", ld.kh, "give either load.wavelength or load.kh, not both"))
        return
    if ld.wavelength is None and ld.kh is None:
        errs.append(SceneError("load.wavelength", None, "a packet needs load.wavelength or load.kh"))
        return
    if ld.kh == 0 and ld.width is None:
        errs.append(SceneError("load.width", None, "a plain Gaussian pulse (load.kh = 0) needs load.width"))
        return
    if ld.center is not None and not 0.0 <= ld.center <= L:
        errs.append(SceneError("load.center", ld.center, f"inside the bar [0, {L:g}] m"))
        return
    if s.model == "coupled":
        # the envelope must be negligible (< 5e-6) in the zone: the packet starts in one pure part
        k = 2 * math.pi / ld.wavelength if ld.wavelength is not None else ld.kh / s.cnem.h
        width = ld.width if ld.width is not None else 2 * math.pi / k
        x0 = ld.center if ld.center is not None else default_packet_center(s)
        for z in s.zones:
            if float(z.distance(x0)) < PACKET_CLEARANCE * width:
                errs.append(SceneError("load.center", ld.center if ld.center is not None else "auto",
                                       f"at least {PACKET_CLEARANCE} widths ({PACKET_CLEARANCE * width:g} m) from "
                                       f"the bridging zone [{z.b0:g}, {z.b1:g}] m"))


# --------------------------------------------------------------------------- files, overrides
_SCENE_DIR = "scenes"


def builtin_scenes() -> dict[str, str]:
    """Names of the built-in scenes -> their description line."""
    out = {}
    for entry in sorted(resources.files("common.io").joinpath(_SCENE_DIR).iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml"):
            raw = tomllib.loads(entry.read_text(encoding="utf-8"))
            out[entry.name[:-5]] = str(raw.get("description", ""))
    return out


def builtin_scene_text(name: str) -> str:
    """TOML text of a built-in scene."""
    entry = resources.files("common.io").joinpath(_SCENE_DIR, name + ".toml")
    if not entry.is_file():
        raise SceneError("scene", name, "a built-in scene (" + ", ".join(builtin_scenes()) + ") or a .toml file")
    return entry.read_text(encoding="utf-8")


def parse_override(item: str) -> tuple[list[str], Any]:
    """Parse ``section.key=value``; the value is read as a TOML value when it is
    one (``0.3``, ``"30 mm"``, ``true``, ``[...]``), else as a plain string (``30mm``)."""
    if "=" not in item:
        raise SceneError("--set", item, "section.key=value")
    path, value = item.split("=", 1)
    keys = path.strip().split(".")
    if not all(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k) for k in keys):
        raise SceneError("--set", item, "section.key=value with a dotted key path")
    value = value.strip()
    try:
        parsed = tomllib.loads("v = " + value)["v"]
    except tomllib.TOMLDecodeError:
        parsed = value
    return keys, parsed


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """Return a copy of ``raw`` with ``--set`` overrides applied (validated later by build_scene)."""
    out = copy.deepcopy(raw)
    for item in overrides:
        keys, value = parse_override(item)
        node = out
        for k in keys[:-1]:
            nxt = node.setdefault(k, {})
            if not isinstance(nxt, dict):
                raise SceneError(".".join(keys), value, f"'{k}' is not a section")
            node = nxt
        node[keys[-1]] = value
    return out


MAX_SCENE_BYTES = 10_000_000  # a scene file is a few kB; anything this large is not one


def _read_scene_file(p: Path) -> str:
    """The file's text; unreadable, oversized or non-UTF-8 files are SceneErrors naming the problem."""
    try:
        size = p.stat().st_size
        if size > MAX_SCENE_BYTES:
            raise SceneError("scene", str(p), f"a scene file of at most {MAX_SCENE_BYTES} bytes (this one has {size})")
        data = p.read_bytes()
    except OSError as exc:
        raise SceneError("scene", str(p), f"a readable file ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise SceneError("scene", str(p), f"a UTF-8 text file (byte {exc.start} on line {line} is "
                         f"{data[exc.start:exc.start + 1]!r}, not UTF-8)") from None


def load_scene(name_or_path: str | Path, overrides: list[str] | None = None) -> Scene:
    """Load a built-in scene by name or a TOML file by path, apply overrides, validate."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise SceneError("scene", str(p), "an existing .toml file or a built-in scene name")
        text = _read_scene_file(p)
    else:
        text = builtin_scene_text(str(name_or_path))
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError("scene", str(name_or_path), f"valid TOML ({exc})") from None
    raw = apply_overrides(raw, overrides or [])
    resolved = dumps_toml(raw)
    return build_scene(raw, text=resolved)


def loads_scene(text: str) -> Scene:
    """Build a scene from TOML text (used by the processes on the launcher's resolved scene)."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError("scene", "<text>", f"valid TOML ({exc})") from None
    return build_scene(raw, text=text)


# --------------------------------------------------------------------------- tiny TOML writer
def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def _toml_value(v: Any, where: str = "<scene>") -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        # a TOML basic string: JSON's escapes of quotes, backslashes and controls are TOML's too (DEL is not JSON's)
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x, where) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x, f'{where}.{k}')}" for k, x in v.items()) + "}"
    raise SceneError(where, v, "a number, string, boolean, list or table (dates and times are not scene values)")


def dumps_toml(raw: dict) -> str:
    """Write a scene table back as TOML (top-level keys first, then one [section] each)."""
    lines = [f"{_toml_key(k)} = {_toml_value(v, k)}" for k, v in raw.items() if not isinstance(v, dict)]
    for k, v in raw.items():
        if isinstance(v, dict):
            lines.append("")
            lines.append(f"[{_toml_key(k)}]")
            lines.extend(f"{_toml_key(kk)} = {_toml_value(vv, f'{k}.{kk}')}" for kk, vv in v.items())
    return "\n".join(lines) + "\n"
