"""``bdcouple verify fuzz``: the properties of tests/test_fuzz.py on 10^5 cases and more.

The decoder, every message validator and the scene loader, each property on its share of
``BDCOUPLE_FUZZ_CASES`` cases (default 100 000 in all, shared as the default run shares its
~3 000), seeded by ``BDCOUPLE_FUZZ_SEED`` (default 0: the same cases every time; another seed,
other cases). The property of each: only the project's own error of its layer (CodecError,
ProtocolError / ParticipantDied, SceneError), never another exception, and what is valid accepted.
A failure is shrunk by hypothesis to its smallest case and printed with the seed that found it.

    BDCOUPLE_FUZZ_CASES=1000000 BDCOUPLE_FUZZ_SEED=7 bdcouple verify fuzz
"""
from __future__ import annotations

import os
import time

import pytest

pytest.importorskip("hypothesis")
from test_fuzz import PROPERTIES, run_property  # noqa: E402

TOTAL = int(os.environ.get("BDCOUPLE_FUZZ_CASES", "100000"))
SEED = int(os.environ.get("BDCOUPLE_FUZZ_SEED", "0"))
DEFAULT_TOTAL = sum(n for _, _, n in PROPERTIES.values())


def cases(name: str) -> int:
    """The share of TOTAL of property ``name``: its share of the default run."""
    return max(1, round(TOTAL * PROPERTIES[name][2] / DEFAULT_TOTAL))


def test_the_shares_add_up_to_the_total():
    assert abs(sum(cases(n) for n in PROPERTIES) - TOTAL) <= len(PROPERTIES)  # each share rounded


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(PROPERTIES))
def test_property_on_many_cases(name):
    n = cases(name)
    t0 = time.perf_counter()
    run_property(name, n, seed=SEED)  # seeded rather than derandomized: BDCOUPLE_FUZZ_SEED chooses the cases
    print(f"\n{name}: {n} cases (seed {SEED}) in {time.perf_counter() - t0:.1f} s, no unhandled exception")
