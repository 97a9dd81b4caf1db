"""``bdcouple advise`` (a ``bdcouple.commands`` entry point): the coupling parameters of a scene,
chosen and explained by :mod:`interface_server.studies.advise`, which it imports only when it runs."""
from __future__ import annotations

import argparse
import sys

HELP = "where the DEM must be, and the coupling parameters (paper section 4.3), chosen and explained"


def add_arguments(ad: argparse.ArgumentParser) -> None:
    ad.add_argument("scene", help="scene name or file (run as model = coupled)")
    ad.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="change a scene field, with its unit (e.g. --set regions.dem_start=80mm); repeatable")
    ad.add_argument("--check", action="store_true", help="a short coupled test run; adjust h_B once by its deviation")
    ad.add_argument("--reference", default="cnem", choices=["cnem", "dem"], help="reference model of --check")
    ad.add_argument("--regions-only", action="store_true",
                    help="where the DEM must be and what it costs (the pre-run), without the coupling parameters")


def run(a: argparse.Namespace) -> int:
    from interface_server.studies.advise import advise

    sys.stdout.write(advise(a.scene, a.overrides, check=a.check, reference=a.reference,
                            coupling=not a.regions_only).text())
    return 0
