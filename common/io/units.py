"""Quantities with units, converted to SI once, at the edge (scene parsing).

``parse_quantity("20 mm", "length") == 0.02``; a plain number is taken as SI.
Inside the code every quantity is SI; nothing below the scene parser sees a
unit string.

A unit is looked up in :data:`UNITS` (prefixed base units and the usual composites); a
spelling not listed there is read as a product of prefixed base units with integer powers,
``/`` dividing by everything after it: ``kg m^-3``, ``kg/m^3``, ``kg·m⁻³``, ``kN m``,
``N*mm``, ``mm/µs``. Micro is ``u``, ``µ`` (U+00B5) or ``μ`` (U+03BC).
"""
from __future__ import annotations

import math
import re

from common.errors import UnitError

# unit -> (factor to SI, dimension)
_PREFIXES = {"T": 1e12, "G": 1e9, "M": 1e6, "k": 1e3, "": 1.0, "c": 1e-2, "m": 1e-3, "u": 1e-6, "\u00b5": 1e-6, "\u03bc": 1e-6,
             "n": 1e-9, "p": 1e-12}

_BASE = {
    "m": "length",
    "s": "time",
    "Pa": "pressure",
    "N": "force",
    "Hz": "frequency",
    "g": "mass",
    "J": "energy",
}

UNITS: dict[str, tuple[float, str]] = {}
for _base, _dim in _BASE.items():
    for _p, _f in _PREFIXES.items():
        UNITS[_p + _base] = (_f * (1e-3 if _base == "g" else 1.0), _dim)
# composite units used by scene files
UNITS.update({
    "kg/m^3": (1.0, "density"), "kg/m3": (1.0, "density"), "g/cm^3": (1e3, "density"), "g/cm3": (1e3, "density"),
    "m/s": (1.0, "velocity"), "mm/s": (1e-3, "velocity"), "mm/us": (1e3, "velocity"), "km/s": (1e3, "velocity"),
    "N m": (1.0, "torque"), "N*m": (1.0, "torque"), "Nm": (1.0, "torque"), "N.m": (1.0, "torque"),
    "N mm": (1e-3, "torque"), "N*mm": (1e-3, "torque"),
    "kN m": (1e3, "torque"), "kN*m": (1e3, "torque"), "kNm": (1e3, "torque"), "kN.m": (1e3, "torque"),
    "kg m^-3": (1.0, "density"), "kg*m^-3": (1.0, "density"), "kg.m^-3": (1.0, "density"),
    "rad": (1.0, "angle"), "mrad": (1e-3, "angle"), "deg": (math.pi / 180.0, "angle"),
    "1/m": (1.0, "wavenumber"), "1/mm": (1e3, "wavenumber"), "rad/m": (1.0, "wavenumber"), "rad/mm": (1e3, "wavenumber"),
    "%": (0.01, "dimensionless"),
    "min": (60.0, "time"), "h": (3600.0, "time"),
})

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_QTY = re.compile(rf"^\s*({_NUM})\s*(.*?)\s*$")

# ---- compound spellings: products of prefixed base units with integer powers
# dimension -> exponents of (kg, m, s); angles (rad) are dimensionless here
DIMENSIONS: dict[str, tuple[int, int, int]] = {
    "length": (0, 1, 0), "time": (0, 0, 1), "mass": (1, 0, 0), "pressure": (1, -1, -2),
    "force": (1, 1, -2), "energy": (1, 2, -2), "torque": (1, 2, -2), "frequency": (0, 0, -1),
    "density": (1, -3, 0), "velocity": (0, 1, -1), "wavenumber": (0, -1, 0), "dimensionless": (0, 0, 0),
}
_BASE_EXPONENTS = {"m": (0, 1, 0), "s": (0, 0, 1), "g": (1, 0, 0), "N": (1, 1, -2), "Pa": (1, -1, -2),
                   "J": (1, 2, -2), "Hz": (0, 0, -1)}
_PLAIN_UNITS = {"min": (60.0, (0, 0, 1)), "h": (3600.0, (0, 0, 1)), "rad": (1.0, (0, 0, 0)), "1": (1.0, (0, 0, 0))}
_SUPERSCRIPTS = str.maketrans("⁰¹²³⁴⁵⁶⁷⁸⁹⁻⁺", "0123456789-+")
_FACTOR = re.compile(r"^([A-Za-z\u00b5\u03bc]+|1)(?:\^?([-+]?\d+))?$")


#: the largest power of one unit factor (m^3, s^-2, kg m^-3 ...: no quantity of a scene needs more)
MAX_UNIT_POWER = 6


def _unit_factor(token: str) -> tuple[float, tuple[int, int, int]] | None:
    """One factor such as ``kg``, ``m^-3``, ``cm3``, ``µs``: (SI factor, (kg, m, s) exponents), or None."""
    m = _FACTOR.match(token)
    if not m:
        return None
    name, power = m.group(1), int(m.group(2) or 1)
    if abs(power) > MAX_UNIT_POWER:  # "GPa2200": no quantity has it (and f**power overflows)
        return None
    if name in _PLAIN_UNITS:
        f, e = _PLAIN_UNITS[name]
    else:
        for base, e in _BASE_EXPONENTS.items():
            prefix = name[:-len(base)]
            if name.endswith(base) and prefix in _PREFIXES:
                f = _PREFIXES[prefix] * (1e-3 if base == "g" else 1.0)
                break
        else:
            return None
    return f**power, tuple(power * k for k in e)


def _compound_unit(unit: str) -> tuple[float, tuple[int, int, int]] | None:
    """A product/quotient of unit factors (``kg m^-3``, ``kg/m^3``, ``kN·m``): (SI factor, exponents)."""
    text = unit.translate(_SUPERSCRIPTS).replace("·", " ").replace("*", " ").replace("⋅", " ")
    parts = text.split("/")
    factor, exps = 1.0, (0, 0, 0)
    for i, part in enumerate(parts):
        tokens = [t for t in re.split(r"[\s.]+", part.strip()) if t]
        if not tokens:
            return None
        for tok in tokens:
            got = _unit_factor(tok)
            if got is None:
                return None
            f, e = got
            sign = 1 if i == 0 else -1
            factor *= f**sign
            exps = tuple(a + sign * b for a, b in zip(exps, e))
    return factor, exps


def unit_factor(unit: str, dimension: str) -> float | None:
    """SI factor of ``unit`` if it is one of ``dimension``, else None (table first, then a compound spelling)."""
    if unit in UNITS:
        f, d = UNITS[unit]
        return f if d == dimension else None
    got = _compound_unit(unit)
    if got is None or DIMENSIONS.get(dimension) != got[1]:
        return None
    return got[0]


def parse_quantity(value: object, dimension: str, *, field: str = "") -> float:
    """Return ``value`` in SI units.

    Parameters
    ----------
    value : number or str
        A plain number (taken as SI) or a string ``"<number> [unit]"`` such as
        ``"20 mm"``, ``"30mm"``, ``"72.5 GPa"``, ``"0.5 us"``.
    dimension : str
        The expected dimension (``"length"``, ``"pressure"``, ``"time"``, ...,
        or ``"dimensionless"``); a unit of another dimension is an error.
    field : str
        Scene field name, for the error message.
    """
    where = f" for '{field}'" if field else ""
    if isinstance(value, bool):
        raise UnitError(f"expected a {dimension} quantity{where}, got a boolean {value!r}")
    if isinstance(value, (int, float)):
        out = float(value)
    elif isinstance(value, str):
        m = _QTY.match(value)
        if not m:
            raise UnitError(f"cannot read {value!r}{where} as a number with a unit, e.g. '20 mm'")
        number, unit = float(m.group(1)), m.group(2)
        if unit == "":
            out = number
        else:
            if unit in UNITS:
                factor, dim = UNITS[unit]
                if dim != dimension:
                    raise UnitError(f"{value!r}{where} is a {dim}, expected a {dimension}")
            else:
                got = _compound_unit(unit)
                if got is None:
                    raise UnitError(f"unknown unit {unit!r} in {value!r}{where}; known {dimension} units: "
                                    + ", ".join(u for u, (_, d) in UNITS.items() if d == dimension))
                factor, exps = got
                if DIMENSIONS.get(dimension) != exps:
                    named = [d for d, e in DIMENSIONS.items() if e == exps]
                    raise UnitError(f"{value!r}{where} is a {named[0] if named else 'quantity of another dimension'}"
                                    f", expected a {dimension}")
            out = number * factor
    else:
        raise UnitError(f"expected a {dimension} quantity{where}, got {type(value).__name__} {value!r}")
    if not math.isfinite(out):
        raise UnitError(f"{value!r}{where} is not finite")
    return out


def format_quantity(value: float, unit: str) -> str:
    """Format an SI value in ``unit`` (for messages and reports)."""
    factor, _ = UNITS[unit]
    return f"{value / factor:.6g} {unit}"
