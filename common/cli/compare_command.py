"""``bdcouple compare`` (a ``bdcouple.commands`` entry point): runs overlaid against the first one,
with rel L2, u_mean, f0 and their differences (:mod:`common.io.compare`)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "overlay runs against the first: rel L2, u_mean, f0 and their differences, one PNG"
EXAMPLES = """examples:
  bdcouple compare runs/beam-a runs/beam-b
  bdcouple compare runs/dem runs/coupled runs/cnem --out cmp.png --json
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EXAMPLES
    p.add_argument("runs", nargs="+", type=Path, help="run folders; the first is the reference")
    p.add_argument("--out", type=Path, default=None, help="the PNG to write (default: compare.png in the first run)")
    p.add_argument("--json", action="store_true", help="print the table as JSON")


def run(a: argparse.Namespace) -> int:
    from common.io.compare import main

    sys.stdout.write(main(a.runs, a.out, a.json))
    return 0
