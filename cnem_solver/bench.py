"""``bdcouple bench cnem``: set-up and step time of the 3D CNEM against the node count, peak memory.

Each size runs in a fresh subprocess (its peak resident memory is its own): the nodes of a
cylinder of length 5 D (:func:`cnem_solver.nodes.cylinder_nodes`, the spacing chosen for
about N nodes), then timed separately

- ``tri``: the Delaunay tetrahedralisation and its adjacency (:class:`~common.numerics.nn3d.Triangulation`);
- ``shape``: the SCNI evaluation points and their Laplace shape functions;
- ``ops``: the smoothed gradient operators of the nodal cells and sub-cells;
- ``K``: the assembled stabilised stiffness (a = 0.5), ~1 240 nonzeros per dof row;
- a velocity-Verlet step (internal force, kick, drift) with the assembled K as CSR (``step_K``),
  as the engines store it, in symmetric 3 x 3 blocks (``step_sym``,
  :class:`~common.numerics.spmv.SymmetricBlockMatrix`), and with the matrix-free G^T D G product
  (``step_mf``, :class:`~common.numerics.scni.ElasticOperator`, which needs no K at all: the set-up
  then ends with ``ops``).

The fitted growth exponent p (cost ~ N^p) of every column comes from the sizes measured.
Ratios are measured in one run on one machine; nothing here is asserted.
"""
from __future__ import annotations

import json
import math
import resource
import subprocess
import sys
import time

import numpy as np

SIZES = (600, 5000, 40000)


def _cylinder_for(n_target: int):
    """Nodes of a cylinder L = 5 D whose spacing gives about n_target nodes (D = 20 mm)."""
    from cnem_solver.nodes import _ring_counts, cylinder_nodes

    D, L = 0.02, 0.1

    def count(h):
        n_x = max(1, int(round(L / h)))
        _, _, counts = _ring_counts(0.5 * D, h)
        return (n_x + 1) * (1 + int(counts.sum()))

    lo, hi = 1e-4, D / 2
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if count(mid) > n_target:
            lo = mid
        else:
            hi = mid
    h = hi if abs(count(hi) - n_target) < abs(count(lo) - n_target) else lo
    return cylinder_nodes(L, D, h, seed=0), h


def _time_steps(apply, m, n_dof: int, steps: int) -> float:
    """Mean wall time (s) of a velocity-Verlet step with the internal force -apply(u)."""
    rng = np.random.default_rng(0)
    u = 1e-9 * rng.standard_normal(n_dof)
    v = np.zeros(n_dof)
    inv_m = 1.0 / m
    acc = -apply(u) * inv_m
    dt = 1e-9
    apply(u)                                               # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        v += 0.5 * dt * acc
        u += dt * v
        acc = -apply(u) * inv_m
        v += 0.5 * dt * acc
    return (time.perf_counter() - t0) / steps


def _measure_one(n: int, steps: int, assemble: bool) -> dict:
    from common.numerics.nn3d import Triangulation
    from common.numerics.scni import ElasticOperator, lumped_mass, scni, stiffness
    from common.numerics.spmv import SymmetricBlockMatrix

    nodes, h = _cylinder_for(n)
    t0 = time.perf_counter()
    tri = Triangulation(nodes.x)
    t_tri = time.perf_counter() - t0
    tim = {}
    ni = scni(tri, timings=tim)
    m = lumped_mass(ni, 2200.0)
    E, nu = 72.5e9, 0.17
    op = ElasticOperator(ni, E, nu, a=0.5)
    row = {"nodes": tri.n_nodes, "h_mm": 1e3 * h, "tets": len(tri.tets), "points": ni.n_points,
           "tri_s": t_tri, "shape_s": tim["shape_functions"], "ops_s": tim["operators"],
           "step_mf_ms": 1e3 * _time_steps(op.matvec, m, 3 * tri.n_nodes, steps),
           "mf_nnz": op.nnz}
    rss_ops = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    row["peak_rss_mf_MiB"] = rss_ops / 1024.0
    if assemble:
        t0 = time.perf_counter()
        K = stiffness(ni, E, nu, a=0.5)
        row["K_s"] = time.perf_counter() - t0
        row["K_nnz_per_row"] = K.nnz / K.shape[0]
        row["step_K_ms"] = 1e3 * _time_steps(lambda u: K @ u, m, 3 * tri.n_nodes, steps)
        S = SymmetricBlockMatrix.from_csr(K)
        row["step_sym_ms"] = 1e3 * _time_steps(lambda u: S.matvec(u).reshape(-1), m, 3 * tri.n_nodes, steps)
    row["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    return row


def bench_cnem(sizes=SIZES, steps: int = 20, max_assembled: int = 60000) -> list[dict]:
    """One subprocess per size; K is assembled up to ``max_assembled`` nodes (its memory grows
    like ~1 240 x 3 N x 12 bytes plus the assembly's temporaries)."""
    rows = []
    for n in sizes:
        cmd = [sys.executable, "-m", "cnem_solver.bench", "--one", str(n), "--steps", str(steps)]
        if n > max_assembled:
            cmd.append("--no-K")
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0:
            raise RuntimeError(f"cnem bench at N = {n} failed:\n{res.stderr[-2000:]}")
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
    return rows


def growth_exponent(rows: list[dict], key: str) -> float | None:
    """Fitted p in cost ~ N^p over the sizes that have ``key``."""
    pts = [(r["nodes"], r[key]) for r in rows if r.get(key)]
    if len(pts) < 2:
        return None
    n, c = np.array(pts, float).T
    return float(np.polyfit(np.log(n), np.log(c), 1)[0])


COLUMNS = (("tri_s", "tetrahedralisation (s)"), ("shape_s", "shape functions (s)"), ("ops_s", "operators (s)"),
           ("K_s", "K assembly (s)"), ("step_K_ms", "step, assembled K (ms)"),
           ("step_sym_ms", "step, symmetric blocks (ms)"),
           ("step_mf_ms", "step, matrix-free (ms)"), ("peak_rss_mf_MiB", "peak RSS without K (MiB)"),
           ("peak_rss_MiB", "peak RSS (MiB)"))


def format_table(rows: list[dict]) -> str:
    head = "| nodes | h (mm) | tets | eval. points | " + " | ".join(t for _, t in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (4 + len(COLUMNS))]
    for r in rows:
        vals = [(f"{r[k]:.3g}" if r.get(k) is not None else "–") for k, _ in COLUMNS]
        lines.append(f"| {r['nodes']} | {r['h_mm']:.3g} | {r['tets']} | {r['points']} | " + " | ".join(vals) + " |")
    exps = [(t, growth_exponent(rows, k)) for k, t in COLUMNS]
    lines.append("")
    lines.append("fitted growth exponents p (cost ~ N^p): " + ", ".join(
        f"{t} {p:.2f}" for t, p in exps if p is not None))
    kn = [r["K_nnz_per_row"] for r in rows if r.get("K_nnz_per_row")]
    if kn:
        per_node = ", ".join(f"{r['mf_nnz'] / r['nodes']:.0f}" for r in rows)
        lines.append(f"K nonzeros per dof row: {', '.join(f'{v:.0f}' for v in kn)}; matrix-free operator "
                     f"nonzeros per node: {per_node}")
    return "\n".join(lines)


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="bdcouple bench cnem")
    p.add_argument("--one", type=int)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--sizes", type=str, default=",".join(map(str, SIZES)))
    p.add_argument("--no-K", action="store_true", help="(with --one) skip the assembled stiffness")
    p.add_argument("--max-assembled", type=int, default=60000,
                   help="largest node count whose K is assembled (memory)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.one:
        print(json.dumps(_measure_one(a.one, a.steps, not a.no_K)))
        return 0
    rows = bench_cnem(tuple(int(s) for s in a.sizes.split(",")), a.steps, a.max_assembled)
    print(json.dumps(rows, indent=2) if a.json else format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
