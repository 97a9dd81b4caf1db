"""Mediator space, coupling operators and the per-step Lagrange solve (paper eqs. 70–77).

The multiplier field lambda(x) = sum_k psi_k(x) lambda_k lives on its own
node set of spacing h_B over the bridging zone (paper configuration 22d: no
coincidence with particles or CNEM nodes). With the H1 junction of paper
eq. (45) (eta1 = eta2 = 1, junction length l; l = 0 is L2 coupling):

    C_C[k, I] = int_B psi_k phi_I + l^2 grad psi_k . grad phi_I
    c_D[k, i] = the same with the interpolant over the particle centres (eq. 70)

Both sides are integrated with the *same* quadrature, so that identical
linear fields leave no residual (docs/physics.md section 3). Per step, with the
predicted velocities v*:

    A lambda = C_C v*_C - c_D v*_D,   A = dt/2 (C_C M^-1 C_C^T + c_D m^-1 c_D^T)   (eq. 76)
    g_C = -M^-1 C_C^T lambda,   g_D = +m^-1 c_D^T lambda

and v = v* + dt/2 g satisfies C_C v_C = c_D v_D. A is symmetric positive
definite and constant: it is factorised once.
"""
from __future__ import annotations

import math

import logging
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from common.errors import ProtocolError, SolverError
from common.numerics.nn1d import Interpolant1D, gauss_on_breakpoints

log = logging.getLogger(__name__)


def mediator_nodes(b0: float, b1: float, h_B: float) -> np.ndarray:
    """Mediator node positions: uniform over [b0, b1], spacing as close to h_B as fits (m)."""
    n_cells = max(1, int(round((b1 - b0) / h_B)))
    return np.linspace(b0, b1, n_cells + 1)


def coupling_operator(psi: Interpolant1D, phi: Interpolant1D, q: np.ndarray, w: np.ndarray,
                      l: float) -> sp.csr_matrix:
    """C[k, J] = sum_q w_q (psi_k phi_J + l^2 psi_k' phi_J')(x_q), sparse (n_B, n_J), units m."""
    P, dP = psi.matrices(q)
    F, dF = phi.matrices(q)
    W = sp.diags(w)
    return (P.T @ W @ F + (l * l) * (dP.T @ W @ dF)).tocsr()


def condition_number(A: sp.spmatrix) -> float:
    """Cond(A) = ||A||_2 ||A^-1||_2 (paper eq. 77): dense SVD-free eigenvalues of the SPD matrix;
    inf when A is singular to working precision (lambda_min <= 1e-14 lambda_max, a round-off
    negative eigenvalue included), never a negative or meaningless ratio."""
    n = A.shape[0]
    if n <= 3000:
        ev = sla.eigvalsh(A.toarray())
        lmax, lmin = float(ev[-1]), float(ev[0])
    else:
        lmax = float(spla.eigsh(A, k=1, which="LA", return_eigenvectors=False)[0])
        try:
            lmin = float(spla.eigsh(A, k=1, sigma=0, which="LM", return_eigenvectors=False)[0])
        except (RuntimeError, spla.ArpackError, ValueError):  # exactly singular: the LU breaks down
            return math.inf
    if not lmax > 0 or lmin <= 1e-14 * lmax:
        return math.inf
    return lmax / lmin


@dataclass
class SideData:
    """One model's bridging description as received in the handshake."""

    ids: np.ndarray  # (nb,) int
    positions: np.ndarray  # (nb, dim) m
    masses: np.ndarray  # (nb,) kg, weighted
    dt_crit: float  # s
    weights: np.ndarray | None = None  # (nb,) the dofs' weights (protocol version 2; None: not sent)

    @classmethod
    def from_message(cls, role: str, msg: dict) -> "SideData":
        try:
            ids = np.asarray(msg["ids"], dtype=np.int64)
            pos = np.asarray(msg["positions"], dtype=float)
            m = np.asarray(msg["masses"], dtype=float)
            dt = float(msg["dt_crit"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"{role}: bad bridge description ({exc})") from None
        if pos.ndim != 2 or pos.shape[0] != ids.size or m.shape != (ids.size,):
            raise ProtocolError(f"{role}: bridge description shapes ids {ids.shape}, positions {pos.shape}, "
                                f"masses {m.shape} do not agree")
        if ids.size < 2:
            raise ProtocolError(f"{role}: needs at least 2 dofs in the bridging zone, got {ids.size}")
        if np.any(m <= 0) or not np.all(np.isfinite(m)):
            raise ProtocolError(f"{role}: weighted masses must be positive and finite")
        if not dt > 0:
            raise ProtocolError(f"{role}: critical time step must be positive, got {dt}")
        w = msg.get("weights")
        if w is not None:
            w = np.asarray(w, dtype=float)
            if w.shape != (ids.size,):
                raise ProtocolError(f"{role}: bridge weights of shape {w.shape}, ids {ids.shape}")
        return cls(ids, pos, m, dt, w)


class Coupler:
    """The interface's per-step solver for one bridging zone (1D)."""

    def __init__(self, cnem: SideData, dem: SideData, zone: tuple[float, float], h_B: float, l: float, dt: float):
        b0, b1 = zone
        if cnem.positions.shape[1] != 1 or dem.positions.shape[1] != 1:
            raise ProtocolError("this interface build couples 1D models only")
        self.zone = (b0, b1)
        self.l = l
        self.dt = dt
        self.x_B = mediator_nodes(b0, b1, h_B)
        self.h_B = (b1 - b0) / (self.x_B.size - 1)  # the spacing used, m
        xc = cnem.positions[:, 0]
        xd = dem.positions[:, 0]
        for name, xs in (("cnem", xc), ("dem", xd)):
            if xs.min() > b0 + 1e-12 * (b1 - b0) or xs.max() < b1 - 1e-12 * (b1 - b0):
                raise ProtocolError(f"{name} bridge dofs [{xs.min():g}, {xs.max():g}] m do not cover the zone "
                                    f"[{b0:g}, {b1:g}] m")
        oc, od = np.argsort(xc), np.argsort(xd)
        self._perm_c, self._perm_d = oc, od
        psi = Interpolant1D(self.x_B)
        phi_c = Interpolant1D(xc[oc])
        phi_d = Interpolant1D(xd[od])
        q, w = gauss_on_breakpoints(b0, b1, self.x_B, xc, xd)
        # operators in the order the solvers sent their dofs
        Cc = coupling_operator(psi, phi_c, q, w, l)
        Cd = coupling_operator(psi, phi_d, q, w, l)
        inv_c, inv_d = np.empty_like(oc), np.empty_like(od)
        inv_c[oc] = np.arange(oc.size)
        inv_d[od] = np.arange(od.size)
        self.C_C = Cc[:, inv_c].tocsr()
        self.c_D = Cd[:, inv_d].tocsr()
        self.Minv_C = 1.0 / cnem.masses
        self.minv_D = 1.0 / dem.masses
        self.volumes = np.asarray(psi.matrices(q)[0].T @ w).ravel()  # int psi_k, m
        A = 0.5 * dt * (self.C_C @ sp.diags(self.Minv_C) @ self.C_C.T + self.c_D @ sp.diags(self.minv_D) @ self.c_D.T)
        self.A = sp.csc_matrix(A)
        try:
            self._lu = spla.splu(self.A)
        except RuntimeError as exc:  # singular
            raise SolverError(f"the coupling matrix A is singular ({exc}); check h_B against the dof spacings") from None
        self.cond_A = condition_number(self.A)
        log.info("mediator: %d nodes, h_B = %.4g m, l = %.4g m, Cond(A) = %.4g", self.x_B.size,
                 (b1 - b0) / (self.x_B.size - 1), l, self.cond_A)

    @property
    def n_mediator(self) -> int:
        return self.x_B.size

    def residual(self, v_c: np.ndarray, v_d: np.ndarray) -> np.ndarray:
        """Constraint residual per mediator node, as a velocity (m/s): (C_C v_C - c_D v_D)_k / int psi_k."""
        return (self.C_C @ v_c - self.c_D @ v_d) / self.volumes

    def solve(self, v_c: np.ndarray, v_d: np.ndarray, residual: bool = True) -> dict:
        """One step's correction from predicted velocities (nb,) m/s.

        Returns g_cnem, g_dem (m/s^2), lambda (N/m^... per mediator node), and the
        velocity residual (m/s) before and after the correction (after: None unless
        ``residual``; the process asks for it on the steps it records).
        """
        r = self.C_C @ v_c - self.c_D @ v_d
        lam = self._lu.solve(r)
        g_c = -self.Minv_C * (self.C_C.T @ lam)
        g_d = self.minv_D * (self.c_D.T @ lam)
        after = None
        if residual:
            after = float(np.max(np.abs(self.residual(v_c + 0.5 * self.dt * g_c, v_d + 0.5 * self.dt * g_d))))
        return {"g_cnem": g_c, "g_dem": g_d, "lambda": lam,
                "residual_before": float(np.max(np.abs(r / self.volumes))), "residual": after}
