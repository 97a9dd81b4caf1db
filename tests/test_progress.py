"""Set-up progress (common.progress): a cold packing tells the launcher how far it is."""
from __future__ import annotations

import numpy as np

from common import progress
from dem_solver.geometry import Cylinder
from dem_solver.packing import pack


def test_throttle_passes_start_end_and_one_report_a_period():
    t = [0.0]
    seen = []
    th = progress.Throttle(lambda s, f: seen.append((s, f)), period=1.0, clock=lambda: t[0])
    for k in range(21):                     # a report every 0.1 s for 2 s
        t[0] = 0.1 * k
        th("a", k / 20)
    th("b", 0.5)                            # another stage starts: passed at once
    th("a", 1.0)                            # the end: always passed
    # 0.0 (start), then one per second of the clock (1.0, 2.0), the new stage, the end
    assert seen == [("a", 0.0), ("a", 0.5), ("a", 1.0), ("b", 0.5), ("a", 1.0)]


def test_report_without_listeners_does_nothing_and_listening_ends_with_the_block():
    seen = []
    progress.report("x", 0.3)
    with progress.listening(lambda s, f: seen.append((s, f))):
        progress.report("x", 1.5)           # clipped to [0, 1]
    progress.report("x", 0.7)
    assert seen == [("x", 1.0)]


def test_cold_packing_reports_a_rising_fraction_to_one():
    seen = []
    with progress.listening(lambda s, f: seen.append((s, f))):
        pk = pack(Cylinder(length=0.02, diameter=0.02), mean_radius=0.002, seed=3, cache=False, progress=False)
    stages = {s for s, _ in seen}
    fractions = np.array([f for _, f in seen])
    assert stages == {f"packing {len(pk.radii)} spheres"}
    # the packing's phases (growth, relaxation, radius scaling) each map to a part of the bar; the
    # scaling rounds revisit the relaxation's part, which must not move the reported fraction back
    assert len(fractions) > 10 and np.all(np.diff(fractions) >= 0) and fractions[-1] == 1.0
