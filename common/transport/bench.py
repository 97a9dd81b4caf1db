"""Benchmark: coupling round trip over Zenoh vs. a sparse solve of the same size.

One coupling time step costs one round trip: a participant publishes its
interface state (n float64 values) and waits for the correction (n float64
values).  :func:`bench_transport` measures that round trip against a real
echo peer running in a separate process, and puts it next to the cost of a
plain in-process sparse solve with n unknowns (tridiagonal SPD matrix,
factorised once with ``scipy.sparse.linalg.splu``, solved every step), so one
can see whether the messaging or the numerics dominates a step.

Command line::

    python -m common.transport.bench [--sizes 100 1000 10000] [--steps 2000] [--warmup 200]
    python -m common.transport.bench --auth [--sizes 100 1000 10000]   (what signing costs a message)
    python -m common.transport.bench --echo --run-id ID --connect tcp/127.0.0.1:PORT   (echo peer)
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from common.errors import BdcoupleError, TransportError
from common.transport.session import Transport, free_tcp_port, local_endpoint

__all__ = ["bench_transport", "format_table", "echo_peer"]

_STEP, _CORR = "step/x", "corr/x"
_BENCH_ROLE, _ECHO_ROLE = "bench", "echo"
# Generous: the echo child needs ~0.3 s to import numpy/zenoh and connect.
_STARTUP_TIMEOUT = 30.0
# Per round trip; a healthy one takes < 5 ms, so this only catches a hang.
_RTT_TIMEOUT = 10.0
# The echo peer gives up if the benchmark goes silent this long.
_ECHO_IDLE_TIMEOUT = 120.0

_PROJECT_ROOT = Path(__file__).resolve().parents[2]


def echo_peer(run_id: str, connect: str, idle_timeout: float = _ECHO_IDLE_TIMEOUT) -> None:
    """Reply to every message on "step/x" with its array on "corr/x" until a stop message.

    Subscribes before declaring its token (``subscribe=``), so the benchmark
    can publish as soon as it sees the token.  Exits with ParticipantDied if
    the benchmark process disappears.
    """
    with Transport(run_id, _ECHO_ROLE, connect=[connect], timeout=idle_timeout,
                   subscribe=[_STEP]) as t:
        t.watch([_BENCH_ROLE])
        while True:
            msg = t.recv(_STEP)
            if msg.get("stop"):
                return
            t.publish(_CORR, {"i": msg["i"], "x": msg["x"]})


def _spawn_echo(run_id: str, endpoint: str) -> subprocess.Popen:
    """Start ``python -m common.transport.bench --echo`` with the project on its path."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(_PROJECT_ROOT), env.get("PYTHONPATH", "")) if p
    )
    return subprocess.Popen(
        [sys.executable, "-m", "common.transport.bench", "--echo",
         "--run-id", run_id, "--connect", endpoint],
        cwd=_PROJECT_ROOT, env=env, stdout=subprocess.DEVNULL,
    )


def _stats_us(samples_ns: list[int]) -> tuple[float, float]:
    """Median and 99th percentile of durations in ns, returned in microseconds."""
    a = np.asarray(samples_ns, dtype=np.float64) * 1e-3
    return float(np.median(a)), float(np.percentile(a, 99))


def _time_rtt(n: int, steps: int, warmup: int, rng: np.random.Generator) -> tuple[float, float]:
    """Round trips of n float64 against an echo subprocess: (median, p99) in us."""
    run_id = f"bench-{os.getpid()}-{uuid.uuid4().hex[:8]}-{n}"
    endpoint = local_endpoint(free_tcp_port())
    x = rng.standard_normal(n)
    with Transport(run_id, _BENCH_ROLE, listen=[endpoint], timeout=_RTT_TIMEOUT,
                   subscribe=[_CORR]) as t:
        child = _spawn_echo(run_id, endpoint)
        try:
            t.watch([_ECHO_ROLE])
            t.wait_for([_ECHO_ROLE], timeout=_STARTUP_TIMEOUT)
            samples: list[int] = []
            clock = time.perf_counter_ns
            for i in range(warmup + steps):
                t0 = clock()
                t.publish(_STEP, {"i": i, "x": x})
                reply = t.recv(_CORR)
                dt = clock() - t0
                if reply["i"] != i or reply["x"].shape != (n,):
                    raise TransportError(f"echo reply {reply['i']} does not match request {i}")
                if i >= warmup:
                    samples.append(dt)
            t.unwatch([_ECHO_ROLE])  # its token goes away on the clean stop below
            t.publish(_STEP, {"stop": True})
            child.wait(timeout=_STARTUP_TIMEOUT)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
    return _stats_us(samples)


def _time_solve(n: int, steps: int, warmup: int, rng: np.random.Generator) -> tuple[float, float]:
    """Solves of a factorised n x n tridiagonal SPD system: (median, p99) in us."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    # 1-D Laplacian plus a small shift: SPD and well conditioned, the same
    # sparsity pattern as a chain of coupled dofs.
    main = np.full(n, 2.0 + 1e-3)
    off = np.full(n - 1, -1.0)
    a = sp.diags([off, main, off], [-1, 0, 1], format="csc")
    lu = splu(a)
    b = rng.standard_normal(n)
    samples: list[int] = []
    clock = time.perf_counter_ns
    for i in range(warmup + steps):
        t0 = clock()
        lu.solve(b)
        dt = clock() - t0
        if i >= warmup:
            samples.append(dt)
    return _stats_us(samples)


def bench_transport(sizes=(100, 1000, 10000), steps: int = 2000, warmup: int = 200) -> list[dict]:
    """Time coupling round trips and same-size sparse solves for each payload size.

    For each n in ``sizes`` (number of float64 values each way), an echo
    peer is started in a subprocess on a fresh run id and loopback port, and
    ``steps`` round trips (after ``warmup`` untimed ones) are timed:
    publish n float64 on "step/x", receive n float64 on "corr/x".  Then
    ``steps`` solves of a factorised tridiagonal SPD system of n unknowns
    are timed in-process.  Returns one row per size with keys ``dofs``,
    ``rtt_median_us``, ``rtt_p99_us``, ``solve_median_us``,
    ``solve_p99_us`` and ``ratio`` (= rtt median / solve median).
    """
    if steps < 1 or warmup < 0:
        raise ValueError(f"need steps >= 1 and warmup >= 0, got steps={steps}, warmup={warmup}")
    rng = np.random.default_rng(0)
    rows = []
    for n in sizes:
        n = int(n)
        if n < 2:
            raise ValueError(f"payload size must be >= 2 dofs, got {n}")
        rtt_med, rtt_p99 = _time_rtt(n, steps, warmup, rng)
        sol_med, sol_p99 = _time_solve(n, steps, warmup, rng)
        rows.append({
            "dofs": n,
            "rtt_median_us": rtt_med,
            "rtt_p99_us": rtt_p99,
            "solve_median_us": sol_med,
            "solve_p99_us": sol_p99,
            "ratio": rtt_med / sol_med,
        })
    return rows


def bench_auth(sizes=(100, 1000, 10000), repeats: int = 2000, blocks: int = 20) -> list[dict]:
    """What signing costs a message: the sign + check of the run key (AES-GCM tag) against the
    encode + decode every message pays anyway, in-process, for a ``step`` of (nb, 3) float64 per
    nb in ``sizes``. Paired: blocks of ``repeats // blocks`` signed and unsigned round trips in
    turn on one keyed Transport, so the machine's load moves both alike. Returns one row per size
    with ``nb``, ``bytes``, ``codec_us`` (encode + decode), ``auth_us`` (sign + check, the extra)
    and ``ratio`` (auth / codec), medians over the blocks."""
    from common.transport import codec
    from common.transport import protocol as P
    from common.transport.auth import KEY_BYTES

    rng = np.random.default_rng(0)
    rows = []
    with Transport(f"bench-auth-{os.getpid()}", _BENCH_ROLE, listen=[local_endpoint(free_tcp_port())],
                   key=bytes(rng.integers(0, 256, KEY_BYTES, dtype=np.uint8))) as t:
        for nb in sizes:
            msg = P.step(1, rng.standard_normal((int(nb), 3)))
            per = max(1, repeats // blocks)
            plain, signed = [], []
            for _ in range(blocks):
                t0 = time.perf_counter_ns()
                for _ in range(per):
                    codec.decode(codec.encode(msg))
                t1 = time.perf_counter_ns()
                for _ in range(per):
                    if t._decode(t._sign(_STEP, codec.encode(msg)), _STEP) is None:
                        raise TransportError("a message signed by this session failed its own check")
                t2 = time.perf_counter_ns()
                plain.append((t1 - t0) / per * 1e-3)
                signed.append((t2 - t1) / per * 1e-3)
            codec_us = float(np.median(plain))
            extra = float(np.median(np.asarray(signed) - np.asarray(plain)))
            rows.append({"nb": int(nb), "bytes": len(codec.encode(msg)), "codec_us": codec_us, "auth_us": extra,
                         "ratio": extra / codec_us})
    return rows


def format_table(rows: list[dict]) -> str:
    """Render :func:`bench_transport` rows as a plain-text table."""
    head = ("dofs", "bytes", "rtt median us", "rtt p99 us", "solve median us", "solve p99 us", "rtt/solve")
    body = [
        (
            f"{r['dofs']:d}", f"{8 * r['dofs']:d}",
            f"{r['rtt_median_us']:.1f}", f"{r['rtt_p99_us']:.1f}",
            f"{r['solve_median_us']:.1f}", f"{r['solve_p99_us']:.1f}",
            f"{r['ratio']:.2f}",
        )
        for r in rows
    ]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))  # noqa: E731
    out = [line(head), "  ".join("-" * w for w in widths)]
    out += [line(b) for b in body]
    return "\n".join(out)


def _main(argv: list[str] | None = None) -> int:
    """Command-line entry: run the benchmark, or act as its echo peer."""
    p = argparse.ArgumentParser(prog="python -m common.transport.bench", description=__doc__.split("\n")[0])
    p.add_argument("--echo", action="store_true", help="run as the echo peer (internal)")
    p.add_argument("--run-id", help="run id (echo peer)")
    p.add_argument("--connect", help="endpoint to connect to (echo peer)")
    p.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--auth", action="store_true", help="the cost of signing and checking a message (run key)")
    args = p.parse_args(argv)
    try:
        if args.echo:
            if not (args.run_id and args.connect):
                p.error("--echo needs --run-id and --connect")
            echo_peer(args.run_id, args.connect)
            return 0
        if args.auth:
            for r in bench_auth(args.sizes, args.steps):
                sys.stdout.write(f"nb {r['nb']:6d} ({r['bytes']:8d} B): encode+decode {r['codec_us']:8.1f} us, "
                                 f"sign+check +{r['auth_us']:7.1f} us ({100 * r['ratio']:.0f} %)\n")
            return 0
        rows = bench_transport(args.sizes, args.steps, args.warmup)
        sys.stdout.write(format_table(rows) + "\n")
        return 0
    except BdcoupleError as exc:
        sys.stderr.write(f"bench: {exc}\n")
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(_main())
