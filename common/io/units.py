"""Quantities with units, converted to SI once, at the edge (scene parsing).

``parse_quantity("20 mm", "length") == 0.02``; a plain number is taken as SI.
Inside the code every quantity is SI; nothing below the scene parser sees a
unit string.
"""
from __future__ import annotations

import math
import re

from common.errors import UnitError

# unit -> (factor to SI, dimension)
_PREFIXES = {"G": 1e9, "M": 1e6, "k": 1e3, "": 1.0, "c": 1e-2, "m": 1e-3, "u": 1e-6, "µ": 1e-6, "n": 1e-9, "p": 1e-12}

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
    "rad": (1.0, "angle"), "mrad": (1e-3, "angle"), "deg": (math.pi / 180.0, "angle"),
    "1/m": (1.0, "wavenumber"), "1/mm": (1e3, "wavenumber"), "rad/m": (1.0, "wavenumber"), "rad/mm": (1e3, "wavenumber"),
    "%": (0.01, "dimensionless"),
    "min": (60.0, "time"), "h": (3600.0, "time"),
})

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_QTY = re.compile(rf"^\s*({_NUM})\s*(.*?)\s*$")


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
            if unit not in UNITS:
                raise UnitError(f"unknown unit {unit!r} in {value!r}{where}; known {dimension} units: "
                                + ", ".join(u for u, (_, d) in UNITS.items() if d == dimension))
            factor, dim = UNITS[unit]
            if dim != dimension:
                raise UnitError(f"{value!r}{where} is a {dim}, expected a {dimension}")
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
