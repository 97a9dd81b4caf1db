"""``bdcouple verify NAME``: the long verification runs (the tests marked ``slow``), by name.

Each name is a verification file ``tests/test_verify_<name>.py``; any other word must be a pytest
keyword that selects at least one slow test (checked by a collection first, so that a typo is an
error and not an empty run that exits 0). ``bdcouple verify`` with no name lists them with their
durations; ``--all`` runs every one, hours on a 2-core machine.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from common.errors import UsageError

#: What each verification checks and its wall time on the 2-core machine of docs/validation.md
#: (the section it regenerates); a first run adds the packings' and calibrations' caches.
VERIFICATIONS = {
    "cnem": ("the full CNEM beams against theory (section 4)", "~1 min"),
    "dem": ("the full DEM beams against theory, linear and in time, the paper beam (sections 5-6)", "~60 min"),
    "coupled": ("the four validation beams coupled against their full DEM and theory (section 7)", "~15 min"),
    "strength": ("the strength calibration on fresh packings, both criteria (section 9)", "5-15 min"),
    "spall": ("the spall bar against the 1D theory (section 9)", "~3 min"),
    "spall_coupled": ("the coupled spall bar against the full DEM at the four sigma0/sigma_t (section 13.2)",
                      "~4 min"),
    "notched": ("the notched box's fracture, coupled (two zones) against the full DEM, three packings "
                "(section 13.1)", "~2 min"),
    "zones": ("the tension beam with its DEM in the middle (two zones) against one zone and the full DEM "
              "(section 13)", "~1 min"),
    "fuzz": ("the decoder, every message validator and the scene loader on 10^5 hypothesis cases "
             "(BDCOUPLE_FUZZ_CASES, BDCOUPLE_FUZZ_SEED)", "~11 min"),
}


def names(tests: Path) -> list[str]:
    """The verification files' names in a tests folder (``test_verify_<name>.py``)."""
    return sorted(p.stem[len("test_verify_"):] for p in tests.glob("test_verify_*.py"))


def listing(tests: Path) -> str:
    rows = []
    for n in names(tests):
        what, how_long = VERIFICATIONS.get(n, ("", "?"))
        rows.append(f"  {n:<10} {how_long:>9}  {what}")
    return "\n".join(rows)


def _pytest(tests: Path, what: str) -> list[str]:
    target = tests / f"test_verify_{what}.py"
    cmd = [sys.executable, "-m", "pytest", str(target if target.is_file() else tests), "-m", "slow", "-o", "addopts="]
    if what != "all" and not target.is_file():
        cmd += ["-k", what]
    return cmd


def run(what: str | None, tests: Path | None, run_all: bool) -> int:
    tests = tests if tests is not None else Path("tests")
    if not tests.is_dir():
        raise UsageError(f"no tests folder at {tests}: run from a source checkout or pass --tests")
    if what is None and not run_all:
        raise UsageError("name a verification, or --all for every one (hours):\n" + listing(tests))
    what = "all" if what is None else what
    cmd = _pytest(tests, what)
    if what not in names(tests) and what != "all":  # a keyword: it must select something
        probe = subprocess.run(cmd + ["--collect-only", "-q"], capture_output=True, text=True)
        if probe.returncode != 0:  # pytest's 5: nothing collected
            raise UsageError(f"'{what}' is neither a verification nor a keyword of a slow test; the verifications:\n"
                             + listing(tests))
    return subprocess.call(cmd + ["-s", "-v"])
