"""Free-free eigen-analysis of a CNEM cube: plain against stabilised SCNI, next to linear FE.

The unit cube [0, 1]^3, E = 1 Pa, nu = 0.3, rho = 1 kg/m^3 (eigenvalues omega^2 in
rad^2/s^2). CNEM: a jittered n^3 grid of nodes (seeded), Laplace shape functions, SCNI with
the sub-cell stabilisation a (:func:`common.numerics.scni.stiffness`), lumped mass.
Reference: trilinear hexahedra with consistent mass on 16^3 and 24^3 elements,
Richardson-extrapolated in h^2 (Q1 converges from above at O(h^2); the 20 lowest
non-rigid values move by < 0.2 % between the two extrapolations 12/24 and 16/24).
Shift-invert Lanczos (``eigsh``, sigma < 0) for the lowest modes; the count of non-rigid
eigenvalues below 0.95 lambda_1^ref (the spurious low-energy modes) by the inertia of
the shifted matrix (a dense LDL^T, up to 6000 dofs; beyond, from the computed list:
exact when it reaches above the threshold, else a lower bound).

``python -m cnem_solver.eigen [--sizes 8,12,16,20] [--out DIR]`` writes ``table.md``,
``results.json`` and ``eigen.png`` (the slow test ``tests/test_cnem_eigen.py`` runs it).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.sparse.linalg import eigsh

from common.numerics.nn3d import Triangulation, jitter_nodes
from common.numerics.scni import lumped_mass, scni, stiffness

log = logging.getLogger(__name__)

E, NU, RHO = 1.0, 0.3, 1.0
N_MODES = 20
STABILISATIONS = (0.0, 0.5, 1.0)


def q1_free_cube(ne: int, k: int = N_MODES + 6) -> np.ndarray:
    """Lowest k eigenvalues (rad^2/s^2) of the free unit cube, ne^3 trilinear hexahedra, consistent mass."""
    lam = E * NU / ((1 + NU) * (1 - 2 * NU))
    mu = E / (2 * (1 + NU))
    D = np.zeros((6, 6))
    D[:3, :3] = lam
    D[range(3), range(3)] += 2 * mu
    D[range(3, 6), range(3, 6)] = mu
    h = 1.0 / ne
    corners = np.array([[i, j, k_] for k_ in (0, 1) for j in (0, 1) for i in (0, 1)], float)
    Ke, Me = np.zeros((24, 24)), np.zeros((24, 24))
    gp = 0.5 + np.array([-0.5, 0.5]) / np.sqrt(3.0)
    for xi in np.array(np.meshgrid(gp, gp, gp)).reshape(3, -1).T:
        f = np.where(corners == 1, xi, 1 - xi)
        N = f.prod(axis=1)
        dN = np.empty((8, 3))
        for d in range(3):
            g = f.copy()
            g[:, d] = np.where(corners[:, d] == 1, 1.0, -1.0)
            dN[:, d] = g.prod(axis=1) / h
        B = np.zeros((6, 24))
        for a in range(8):
            B[0, 3 * a], B[1, 3 * a + 1], B[2, 3 * a + 2] = dN[a]
            B[3, 3 * a + 1], B[3, 3 * a + 2] = dN[a, 2], dN[a, 1]
            B[4, 3 * a], B[4, 3 * a + 2] = dN[a, 2], dN[a, 0]
            B[5, 3 * a], B[5, 3 * a + 1] = dN[a, 1], dN[a, 0]
        Nm = np.kron(N[None, :], np.eye(3))
        Ke += h**3 / 8 * B.T @ D @ B
        Me += h**3 / 8 * RHO * Nm.T @ Nm
    nn = ne + 1
    i, j, l = (a.ravel() for a in np.meshgrid(*[np.arange(ne)] * 3, indexing="ij"))
    conn = np.stack([(i + c[0]) + nn * ((j + c[1]) + nn * (l + c[2])) for c in corners.astype(int)], axis=1)
    dof = (3 * conn[:, :, None] + np.arange(3)).reshape(-1, 24)
    r, c = np.repeat(dof, 24, axis=1).ravel(), np.tile(dof, (1, 24)).ravel()
    n = 3 * nn**3
    Kg = sp.csr_matrix((np.tile(Ke.ravel(), len(conn)), (r, c)), shape=(n, n))
    Mg = sp.csr_matrix((np.tile(Me.ravel(), len(conn)), (r, c)), shape=(n, n))
    v0 = np.random.default_rng(0).standard_normal(n)
    return np.sort(eigsh(Kg, k=k, M=Mg, sigma=-0.5, which="LM", v0=v0, return_eigenvectors=False))


#: :func:`reference` (16, 24), rad^2/s^2, stored (it takes ~2-6 min); its first value is
#: tests/test_scni.py's LAMBDA1_REF. The slow test checks it against a cheaper 12/16 extrapolation.
REFERENCE = np.array([3.13738, 3.13738, 5.68931, 5.68931, 5.68931, 5.88392, 5.88392, 5.88392, 7.59240, 7.59240,
                      7.59204, 8.04289, 8.04289, 8.04289, 8.83431, 8.83431, 8.83431, 11.32185, 11.32185, 11.69753])


def reference(coarse: int = 16, fine: int = 24) -> np.ndarray:
    """The N_MODES lowest non-rigid eigenvalues, Q1 on coarse^3 and fine^3, Richardson in h^2."""
    lc, lf = q1_free_cube(coarse)[6:], q1_free_cube(fine)[6:]
    return (fine**2 * lf - coarse**2 * lc) / (fine**2 - coarse**2)


def cube_nodes(n: int, seed: int = 0) -> np.ndarray:
    g = np.linspace(0.0, 1.0, n)
    x = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T.copy()
    return jitter_nodes(x, 1.0 / (n - 1), np.random.default_rng(seed))


def cnem_spectra(n: int, stabilisations=STABILISATIONS, *, seed: int = 0, lam_ref1: float | None = None,
                 count_below: bool = True) -> dict:
    """Lowest N_MODES + 6 eigenvalues of the free n^3-node CNEM cube for each a, the number of
    zero modes (|lambda| < 1e-8 max(lambda_computed, 1)), the count of non-rigid eigenvalues
    below 0.95 lam_ref1 (module doc), and the set-up / solve times."""
    t0 = time.perf_counter()
    tri = Triangulation(cube_nodes(n, seed))
    ni = scni(tri)
    t_setup = time.perf_counter() - t0
    m = lumped_mass(ni, RHO)
    out = {"n": n, "nodes": tri.n_nodes, "setup_s": t_setup, "a": {}}
    M = sp.diags(m).tocsc()
    for a in stabilisations:
        t1 = time.perf_counter()
        K = stiffness(ni, E, NU, a=a).tocsc()
        v0 = np.random.default_rng(1).standard_normal(K.shape[0])
        ev = np.sort(eigsh(K, k=N_MODES + 6, M=M, sigma=-0.05, which="LM", v0=v0, return_eigenvectors=False))
        zero = int(np.sum(np.abs(ev) < 1e-8 * max(ev.max(), 1.0)))
        below, exact = None, False
        if lam_ref1 is not None:
            thr = 0.95 * lam_ref1
            below = int(np.sum(ev[6:] < thr))
            exact = below < len(ev) - 6                        # the list reaches above the threshold
            if count_below and not exact and K.shape[0] <= 6000:
                # Sylvester: negative eigenvalues of the LDL^T of K - thr M = eigenvalues below thr
                _, d, _ = sla.ldl((K - thr * M).toarray(), lower=True)
                below = int(np.sum(np.linalg.eigvalsh(d) < 0)) - 6      # d: 1x1 and 2x2 blocks
                exact = True
        out["a"][a] = {"eigenvalues": ev.tolist(), "zero_modes": zero, "below_095_ref": below,
                       "below_exact": exact,
                       "solve_s": time.perf_counter() - t1}
        log.info("cube %d^3, a = %g: zero modes %d, lambda_7 %.4f, %s below 0.95 ref, %.1f s", n, a, zero, ev[6],
                 below, time.perf_counter() - t1)
    return out


def study(sizes=(8, 12, 16, 20), out_dir: Path | None = None, *, recompute_reference: bool = False,
          stabilisations: dict | None = None) -> dict:
    """Run the comparison; write table.md, results.json and eigen.png into ``out_dir`` (if given).

    ``stabilisations`` maps a size to the a values run there (default: all of
    :data:`STABILISATIONS` on every size)."""
    t0 = time.perf_counter()
    ref = reference() if recompute_reference else REFERENCE
    log.info("Q1 reference (%.1f s): lambda_1 = %.5f ... lambda_20 = %.5f", time.perf_counter() - t0, ref[0], ref[-1])
    rows = [cnem_spectra(n, (stabilisations or {}).get(n, STABILISATIONS), lam_ref1=float(ref[0])) for n in sizes]
    res = {"reference": ref.tolist(), "reference_method": "Q1 hexahedra, consistent mass, 16^3 and 24^3, "
           "Richardson in h^2", "runs": rows}
    table = format_table(res)
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "table.md").write_text(table + "\n", encoding="utf-8")
        (out_dir / "results.json").write_text(json.dumps(res, indent=1, default=float) + "\n", encoding="utf-8")
        plot(res, out_dir / "eigen.png")
    return res


def summary(res: dict) -> list[dict]:
    ref = np.asarray(res["reference"])
    out = []
    for r in res["runs"]:
        for a, d in r["a"].items():
            ev = np.asarray(d["eigenvalues"])
            rel = ev[6:6 + N_MODES] / ref[:N_MODES] - 1
            out.append({"n": r["n"], "nodes": r["nodes"], "a": float(a), "zero_modes": d["zero_modes"],
                        "first": float(ev[6]), "max_abs_err": float(np.max(np.abs(rel))),
                        "min_err": float(rel.min()), "max_err": float(rel.max()),
                        "below": d["below_095_ref"], "below_exact": d.get("below_exact", True),
                        "rel": rel.tolist()})
    return out


def format_table(res: dict) -> str:
    ref = res["reference"]
    lines = [f"Free unit cube, E = 1, nu = 0.3, rho = 1: reference lambda_1..20 = {ref[0]:.4f} .. {ref[19]:.4f} "
             f"({res['reference_method']})", "",
             "| nodes | a | zero modes | lambda_7 (first non-rigid) | error of lowest 20 (min .. max) | "
             "max abs error | non-rigid below 0.95 lambda_1^ref |",
             "|---|---|---|---|---|---|---|"]
    for s in summary(res):
        below = "–" if s["below"] is None else (str(s["below"]) if s["below_exact"] else f">= {s['below']}")
        lines.append(f"| {s['n']}^3 = {s['nodes']} | {s['a']:g} | {s['zero_modes']} | {s['first']:.4f} | "
                     f"{s['min_err']:+.1%} .. {s['max_err']:+.1%} | {s['max_abs_err']:.1%} | {below} |")
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = np.asarray(res["reference"])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    idx = np.arange(1, N_MODES + 1)
    for s in summary(res):
        style = {0.0: ":", 0.5: "-", 1.0: "--"}.get(s["a"], "-.")
        ev = ref * (1 + np.asarray(s["rel"]))
        ax[0].plot(idx, ev, style, marker="o", ms=3, label=f"{s['n']}^3, a = {s['a']:g}")
        ax[1].plot(idx, 100 * np.asarray(s["rel"]), style, marker="o", ms=3, label=f"{s['n']}^3, a = {s['a']:g}")
    ax[0].plot(idx, ref, "k-", lw=2, label="Q1 FE (extrapolated)")
    ax[0].set_xlabel("non-rigid mode")
    ax[0].set_ylabel("omega^2 (rad^2/s^2)")
    ax[0].set_yscale("log")
    ax[1].axhspan(-5, 5, color="0.9")
    ax[1].set_xlabel("non-rigid mode")
    ax[1].set_ylabel("error against reference (%)")
    ax[1].set_ylim(-100, 20)
    for a_ in ax:
        a_.grid(alpha=0.3)
    ax[1].legend(fontsize=7, ncol=2)
    fig.suptitle("Free CNEM cube: plain (a = 0) against stabilised SCNI")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cnem_solver.eigen", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="8,12,16,20", help="comma-separated nodes per cube edge")
    p.add_argument("--out", default="results/cnem-eigen", help="output folder")
    p.add_argument("--recompute-reference", action="store_true", help="Q1 FE on 16^3 and 24^3 again")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    res = study(tuple(int(s) for s in a.sizes.split(",")), Path(a.out), recompute_reference=a.recompute_reference)
    print(format_table(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
