"""The unit of every dataset a results file holds (SI, as in the code): written as each dataset's
``units`` attribute by :class:`common.io.results.ResultFile`, documented in docs/results-format.md
(tests/test_dataset_units.py holds the two to each other and checks real runs' files).

Conventions: "1" for a dimensionless quantity or a count (the UDUNITS spelling), "" for data
that are not quantities (names); a unit that depends on the dimension is a pair (3D, 1D).
"""
from __future__ import annotations

DIMENSIONLESS = "1"

UNITS: dict[str, str | tuple[str, str]] = {
    # every process
    "time": "s",
    "step": DIMENSIONLESS,
    # the solvers
    "energy/kinetic": "J",
    "energy/internal": "J",
    "energy/external_work": "J",
    "energy/pure": "J",
    "energy/overlap": "J",
    "energy/released": "J",
    "energy/contact": "J",
    "checkpoints/names": "",
    "checkpoints/position": "m",
    "checkpoints/velocity": "m/s",
    "checkpoints/displacement": "m",
    "checkpoints/transverse_velocity": "m/s",
    "checkpoints/transverse_displacement": "m",
    "checkpoints/rotation_rate": "rad/s",
    "checkpoints/rotation": "rad",
    "free_end/displacement": "m",
    "free_end/rotation": "rad",
    "fields/x": "m",
    "fields/time": "s",
    "fields/u": "m",
    "fields/v": "m/s",
    "fields/damage": DIMENSIONLESS,
    "fields/radius": "m",
    "fracture/broken_bonds": DIMENSIONLESS,
    "fracture/bond_midpoint": "m",
    "fracture/bond_t_fail": "s",
    "contacts/count": DIMENSIONLESS,
    "rear_face/velocity": "m/s",
    "sections/x": "m",
    "sections/momentum": "kg m/s",
    # the interface
    "residual": "m/s",
    "residual_before": "m/s",
    "lambda_norm": ("N/m^3", "N/m"),
    "mediator/x": "m",
    "multipliers/time": "s",
    "multipliers/lambda": ("N/m^3", "N/m"),
}


def units_of(name: str, dim: int | None = None) -> str | None:
    """The unit of dataset ``name`` (None: not a dataset of the format, e.g. the file's own bookkeeping)."""
    u = UNITS.get(name.strip("/"))
    if isinstance(u, tuple):
        return u[1] if dim == 1 else u[0]
    return u
