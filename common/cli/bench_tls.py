"""``bdcouple bench transport --tls``: the coupled step time with and without TLS, in one run.

A scene (default chain1d-step, messaging-bound: the costliest case for TLS) is run by hand on
loopback as the deployment runs it: ``bdcouple router`` and the three processes as its clients,
once over plain TCP and once with mutual TLS and the processes' passwords (a `bdcouple certs`
folder made for the purpose), alternating, ``repeats`` times each. Each run's step time is the
interface's (its loop over the steps divided by the steps, from the results' time split) and the
round trip the slowest solver waits; the table gives their medians and the TLS / TCP ratio.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common.errors import BdcoupleError
from common.transport.session import free_tcp_port

__all__ = ["bench_tls", "format_tls_table"]

ROLES = ("interface", "dem", "cnem")
_RUN_TIMEOUT = 900.0  # s, one run: only catches a hang


def _bdcouple() -> list[str]:
    found = Path(sys.executable).parent / "bdcouple"
    return [str(found)] if found.exists() else [sys.executable, "-m", "common.cli.main"]


def _one_run(scene: str, folder: Path, tls: Path | None, tag: str) -> dict:
    """A run through a router on loopback; its interface step and slowest solver's round trip (s)."""
    from common.cli.launcher import BLAS_THREAD_VARIABLES, index_run
    from common.io.report import summarize

    port = free_tcp_port()
    scheme = "tls" if tls else "tcp"
    endpoint = f"{scheme}/127.0.0.1:{port}" if not tls else f"tls/localhost:{port}"
    secure = ["--tls", str(tls), "--tls-mutual"] if tls else []
    out = folder / tag
    logs = folder / f"{tag}-logs"
    logs.mkdir(parents=True)
    env = {**os.environ, **dict.fromkeys(BLAS_THREAD_VARIABLES, "1")}  # as bdcouple run gives its processes
    procs: dict[str, subprocess.Popen] = {}
    try:
        with open(logs / "router.log", "wb") as fh:
            procs["router"] = subprocess.Popen(
                _bdcouple() + ["router", "--listen", f"{scheme}/127.0.0.1:{port}"] + secure
                + (["--users", str(tls / "users.txt")] if tls else []), stdout=fh, stderr=subprocess.STDOUT, env=env)
        for role in ROLES:
            with open(logs / f"{role}.log", "wb") as fh:
                procs[role] = subprocess.Popen(
                    _bdcouple() + [role, "--scene", scene, "--run-id", tag, "--out", str(out), "--mode", "client",
                                   "--connect", endpoint] + secure
                    + (["--password-file", str(tls / f"{role}.password")] if tls else []),
                    stdout=fh, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + _RUN_TIMEOUT
        while any(procs[r].poll() is None for r in ROLES) and time.monotonic() < deadline:
            time.sleep(0.05)
        codes = {r: procs[r].poll() for r in ROLES}
        if codes != dict.fromkeys(ROLES, 0):
            raise BdcoupleError(f"bench run {tag} failed: exit codes {codes} (logs in {logs})")
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    index_run(out)
    ts = summarize(out)["time_split"]
    slow = ts["slowest_solver"]
    return {"step_s": ts["interface"]["step_s"], "round_trip_s": ts[slow].get("round_trip_s", float("nan"))}


def bench_tls(scene: str = "chain1d-step", repeats: int = 2, folder: str | os.PathLike | None = None) -> dict:
    """Alternate plain and TLS runs of ``scene``, ``repeats`` each; medians (ms) and the ratio."""
    from common.transport.certs import make_certificates

    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    with tempfile.TemporaryDirectory(prefix="bdcouple-bench-tls-", dir=folder) as tmp:
        tmp = Path(tmp)
        certs = tmp / "certs"
        make_certificates(certs)
        runs: dict[str, list[dict]] = {"tcp": [], "tls": []}
        for i in range(repeats):
            for kind in ("tcp", "tls"):
                runs[kind].append(_one_run(scene, tmp, certs if kind == "tls" else None, f"{kind}{i}"))
    med = {k: {q: 1e3 * statistics.median(r[q] for r in v) for q in ("step_s", "round_trip_s")}
           for k, v in runs.items()}
    best = {k: 1e3 * min(r["step_s"] for r in v) for k, v in runs.items()}  # the least disturbed run
    return {"scene": scene, "repeats": repeats, "topology": "router, clients on loopback",
            "tcp_step_ms": med["tcp"]["step_s"], "tls_step_ms": med["tls"]["step_s"],
            "tcp_round_trip_ms": med["tcp"]["round_trip_s"], "tls_round_trip_ms": med["tls"]["round_trip_s"],
            "step_ratio": med["tls"]["step_s"] / med["tcp"]["step_s"],
            "tcp_best_step_ms": best["tcp"], "tls_best_step_ms": best["tls"], "best_step_ratio": best["tls"] / best["tcp"],
            "runs": {k: [{q.replace("_s", "_ms"): 1e3 * r[q] for q in r} for r in v] for k, v in runs.items()}}


def format_tls_table(r: dict) -> str:
    lines = [f"{r['scene']}: {r['topology']}, {r['repeats']} runs each, alternating (medians)",
             f"  {'':6s} {'step ms':>10s} {'round trip ms':>14s}",
             f"  {'tcp':6s} {r['tcp_step_ms']:10.4f} {r['tcp_round_trip_ms']:14.4f}",
             f"  {'tls':6s} {r['tls_step_ms']:10.4f} {r['tls_round_trip_ms']:14.4f}",
             f"  TLS (mutual, with passwords) / TCP step time: {r['step_ratio']:.3f} (medians), "
             f"{r['best_step_ratio']:.3f} (fastest runs: {r['tls_best_step_ms']:.4f} / {r['tcp_best_step_ms']:.4f} ms)",
             "  every run (ms): " + json.dumps(r["runs"])]
    return "\n".join(lines)
