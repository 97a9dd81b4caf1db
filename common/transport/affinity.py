"""CPU placement of a coupled run's processes on one host (Linux ``sched_setaffinity``).

A coupled step is as fast as its slowest solver, the DEM in every 3D scene:
the CNEM and the interface work in its shadow. On a few cores, though, their
work and the threads that carry the messages (zenoh's receive and transmit
threads in every process, woken several times a step) are scheduled onto the
DEM's core too and take it from the DEM's stepping thread in slices. With
``transport.affinity = "dem-core"`` the DEM's stepping thread gets a core of
its own and every other thread of the run (the DEM process's zenoh threads
included) the other cores the processes may use; ``"auto"`` (the default)
does so in 3D coupled runs started together by ``bdcouple run`` (which marks
its processes with ``BDCOUPLE_SAME_HOST=1``) and leaves to the scheduler 1D
runs, whose steps are a few microseconds of arithmetic and messaging-bound,
and processes started by hand, which may each be on another host.

Measured on the 2-core machine (R = 0.4 mm validation beam coupled, DEM on
1/5, h_C = 2.5 mm, 1 767 steps; runs alternating): DEM step 11.91 / 11.79 /
16.57 ms with ``dem-core`` against 12.87 / 16.25 / 16.95 ms without; the
default scene (paper-beam-reduced, interface-bound): 7.04 / 7.74 against
8.08 / 8.28 ms.

Each process places only its own threads, within the CPUs it is allowed
(``os.sched_getaffinity``), so a process in a container with one CPU is left
as it is (and says so in its log). The placement knows nothing of other
runs: two coupled runs at once on one host would share the DEM's CPU, so
such runs take ``transport.affinity = "none"``.
"""
from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)

MODES = ("auto", "none", "dem-core")


SAME_HOST_ENV = "BDCOUPLE_SAME_HOST"  # set to "1" by the launcher in the processes it starts


def resolve(mode: str, dim: int) -> str:
    """The mode ``auto`` stands for in a scene of dimension ``dim``: dem-core in 3D when the launcher
    started the processes together on this host, none otherwise."""
    if mode == "auto":
        return "dem-core" if dim == 3 and os.environ.get(SAME_HOST_ENV) == "1" else "none"
    return mode


def split_cpus(allowed: set[int]) -> tuple[int, set[int]] | None:
    """(the DEM's core, the others) of the allowed CPUs; None when there are fewer than two."""
    cpus = sorted(allowed)
    if len(cpus) < 2:
        return None
    return cpus[-1], set(cpus[:-1])


def _threads() -> list[int]:
    """Native ids of this process's threads."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [threading.get_native_id()]


def place(role: str, mode: str, dim: int = 3) -> str:
    """Place this process's threads for ``mode`` (``auto``: :func:`resolve` by ``dim``); return
    what was done (for the log).

    ``dem-core``: in the ``dem`` process the calling (stepping) thread alone on the last allowed
    CPU and every other thread on the rest; in any other process every thread on the rest.
    Threads started later inherit their creator's placement, so call this once the transport
    (and its threads) is open and from the stepping thread."""
    if mode not in MODES:
        raise ValueError(f"affinity mode must be one of {MODES}, got {mode!r}")
    mode = resolve(mode, dim)
    if mode == "none":
        return "affinity: left to the scheduler"
    if not hasattr(os, "sched_setaffinity"):
        return "affinity: not supported on this platform, left to the scheduler"
    split = split_cpus(os.sched_getaffinity(0))
    if split is None:
        return "affinity: one CPU allowed, left to the scheduler"
    dem_cpu, others = split
    me = threading.get_native_id()
    for tid in _threads():
        target = {dem_cpu} if (role == "dem" and tid == me) else others
        try:
            os.sched_setaffinity(tid, target)
        except OSError as exc:  # a thread that has just exited, or a restricted container
            log.debug("affinity of thread %d not set: %s", tid, exc)
    if role == "dem":
        return f"affinity: stepping thread on CPU {dem_cpu}, the other threads on {sorted(others)}"
    return f"affinity: all threads on CPUs {sorted(others)} (CPU {dem_cpu} is the DEM's)"
