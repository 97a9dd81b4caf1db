"""Progress of a long set-up stage (a cold packing takes minutes) told to whoever listens.

A library stage calls :func:`report` with a description and the fraction done; by default nothing
listens. The participant loop installs a listener (:func:`listening`) while it builds its engine,
which logs the stage and publishes it to the launcher (``setup_progress`` on the ``progress`` topic),
so that ``bdcouple run`` shows a cold packing instead of sitting silent before the first step.
"""
from __future__ import annotations

import contextlib
import time
from typing import Callable, Iterator

Listener = Callable[[str, float], None]

_listeners: list[Listener] = []


def report(stage: str, fraction: float) -> None:
    """Stage ``stage`` is ``fraction`` (0..1) done; 1 once it has finished."""
    for fn in list(_listeners):
        fn(stage, min(max(float(fraction), 0.0), 1.0))


@contextlib.contextmanager
def listening(fn: Listener) -> Iterator[None]:
    """Call ``fn(stage, fraction)`` for every report made inside the block."""
    _listeners.append(fn)
    try:
        yield
    finally:
        _listeners.remove(fn)


class Throttle:
    """Passes a report on at most every ``period`` seconds per stage, and always a stage's start and end."""

    def __init__(self, fn: Listener, period: float, clock: Callable[[], float] = time.monotonic):
        self.fn, self.period, self.clock = fn, period, clock
        self.last: dict[str, float] = {}

    def __call__(self, stage: str, fraction: float) -> None:
        now = self.clock()
        first = stage not in self.last
        if first or fraction >= 1.0 or now - self.last[stage] >= self.period:
            self.last[stage] = now
            self.fn(stage, fraction)
