"""Natural-neighbour interpolation in 1D.

In 1D the natural neighbours of a point are the two nodes bracketing it, and
both the Laplace and the Sibson coordinates reduce to the piecewise-linear
hat functions; this module is the 1D member of the interpolation family the
3D solvers share (the CNEM nodes, the mediator nodes and the interpolant over
the particle centres, paper eqs. 70–72).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from common.errors import SolverError


class Interpolant1D:
    """Piecewise-linear natural-neighbour interpolant on sorted nodes ``x`` (m)."""

    def __init__(self, x: np.ndarray):
        x = np.asarray(x, dtype=float)
        if x.ndim != 1 or x.size < 2:
            raise SolverError(f"a 1D interpolant needs at least 2 nodes, got shape {x.shape}")
        if np.any(np.diff(x) <= 0):
            raise SolverError("1D interpolation nodes must be strictly increasing")
        self.x = x

    def matrices(self, q: np.ndarray, tol: float = 1e-12) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """Shape functions and their derivatives at points ``q``.

        Returns ``(Phi, dPhi)``, sparse (len(q), len(x)): ``Phi[p, J] = phi_J(q_p)``
        and ``dPhi[p, J] = phi_J'(q_p)`` (1/m). A point outside the node hull by
        more than ``tol`` times its length is an error; a point on a node takes the
        derivative of the segment to its right (left for the last node).
        """
        q = np.asarray(q, dtype=float)
        x = self.x
        span = x[-1] - x[0]
        if q.size and (q.min() < x[0] - tol * span or q.max() > x[-1] + tol * span):
            raise SolverError(f"interpolation point outside the node hull [{x[0]:g}, {x[-1]:g}] m: "
                              f"[{q.min():g}, {q.max():g}]")
        seg = np.clip(np.searchsorted(x, q, side="right") - 1, 0, x.size - 2)
        h = x[seg + 1] - x[seg]
        t = (q - x[seg]) / h
        rows = np.repeat(np.arange(q.size), 2)
        cols = np.stack([seg, seg + 1], axis=1).ravel()
        phi = np.stack([1.0 - t, t], axis=1).ravel()
        dphi = np.stack([-1.0 / h, 1.0 / h], axis=1).ravel()
        shape = (q.size, x.size)
        return (sp.csr_matrix((phi, (rows, cols)), shape=shape),
                sp.csr_matrix((dphi, (rows, cols)), shape=shape))


def gauss_on_breakpoints(a: float, b: float, *node_sets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two-point Gauss rule on [a, b] split at every node of every set.

    Exact for products of piecewise-linear functions whose kinks are among
    the breakpoints, which is what the coupling operators integrate. Returns
    ``(points, weights)`` in m.
    """
    pts = [np.array([a, b], dtype=float)]
    for s in node_sets:
        s = np.asarray(s, dtype=float)
        pts.append(s[(s > a) & (s < b)])
    br = np.unique(np.concatenate(pts))
    # merge breakpoints closer than round-off so no zero-length interval survives
    br = br[np.concatenate([[True], np.diff(br) > 1e-12 * (b - a)])]
    lo, hi = br[:-1], br[1:]
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    g = 1.0 / np.sqrt(3.0)
    points = np.stack([mid - g * half, mid + g * half], axis=1).ravel()
    weights = np.repeat(half, 2)
    return points, weights
