"""Several bridging zones in one run (CNEM | DEM | CNEM, or several DEM regions).

Each zone has its own mediator and its own coupler (:class:`~interface_server.coupling.Coupler` in
1D, :class:`~interface_server.coupling3d.Coupler3D` in 3D), built from the bridge dofs nearest to it.
The zones share no dof (the scene keeps a pure part between them), so the Lagrange system of the
whole run is block diagonal, one block per zone: solving each block is solving the whole, and a
dof's correction comes from its own zone only. :class:`ZonedCoupler` offers the single coupler's
interface over the blocks: the multipliers and mediator nodes concatenated zone after zone.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from common.errors import ProtocolError
from common.numerics.weights import nearest_zone
from interface_server.coupling import SideData


def split_side(side: SideData, zones) -> list[np.ndarray]:
    """Indices (into the side's bridge dofs) of the dofs of each zone: those nearest to it along x."""
    which = nearest_zone(side.positions[:, 0], zones)
    return [np.flatnonzero(which == k) for k in range(len(zones))]


def _subset(side: SideData, idx: np.ndarray) -> SideData:
    return replace(side, ids=side.ids[idx], positions=side.positions[idx], masses=side.masses[idx],
                   weights=None if side.weights is None else side.weights[idx])


def spectrum_ends(A) -> tuple[float, float]:
    """(lambda_min, lambda_max) of a symmetric positive semi-definite matrix (dense up to 3000 rows)."""
    n = A.shape[0]
    if n <= 3000:
        ev = sla.eigvalsh(A.toarray() if hasattr(A, "toarray") else np.asarray(A))
        return float(ev[0]), float(ev[-1])
    lmax = float(spla.eigsh(A, k=1, which="LA", return_eigenvectors=False)[0])
    try:
        lmin = float(spla.eigsh(A, k=1, sigma=0, which="LM", return_eigenvectors=False)[0])
    except (RuntimeError, spla.ArpackError, ValueError):  # exactly singular
        lmin = 0.0
    return lmin, lmax


def _block_condition(blocks) -> float:
    """Cond of a block-diagonal matrix: its extreme eigenvalues are the blocks' extremes (inf if singular)."""
    ends = [spectrum_ends(A) for A in blocks]
    lmin, lmax = min(e[0] for e in ends), max(e[1] for e in ends)
    return float("inf") if not lmax > 0 or lmin <= 1e-14 * lmax else lmax / lmin


class ZonedCoupler:
    """One coupler per zone behind the interface of a single one.

    ``make(cnem, dem, zone)`` builds one zone's coupler from its dofs' SideData and its (b0, b1).
    """

    def __init__(self, cnem: SideData, dem: SideData, zones, make, dt: float):
        self.zones = tuple(zones)
        self.dt = dt
        self._idx = {"cnem": split_side(cnem, self.zones), "dem": split_side(dem, self.zones)}
        self._n = {"cnem": cnem.ids.size, "dem": dem.ids.size}
        self._width = 1 if cnem.positions.shape[1] == 1 else 3   # operator columns per dof (3D: x, y, z)
        self.couplers = []
        for k, z in enumerate(self.zones):
            ic, idd = self._idx["cnem"][k], self._idx["dem"][k]
            for role, idx in (("cnem", ic), ("dem", idd)):
                if idx.size < 2:
                    raise ProtocolError(f"{role}: {idx.size} bridge dof(s) near the bridging zone [{z.b0:g}, "
                                        f"{z.b1:g}] m; each zone needs its own")
            self.couplers.append(make(_subset(cnem, ic), _subset(dem, idd), z.extent))
        first = self.couplers[0]
        self.l = first.l
        self.h_B = float(np.mean([c.h_B for c in self.couplers]))
        self.x_B = np.concatenate([c.x_B for c in self.couplers])
        self.volumes = np.concatenate([c.volumes for c in self.couplers])
        # the fraction of the zones' volume the particle hulls leave uncovered (zones of one width L_B: the mean)
        self.volume_lost = float(np.mean([getattr(c, "volume_lost", 0.0) for c in self.couplers]))
        self.cond_A = _block_condition([getattr(c, "_A_solve", c.A) for c in self.couplers])  # 3D: kron(A_s, I_3)
        self.cond_zones = [float(c.cond_A) for c in self.couplers]

    def condition(self, l: float) -> float:
        """Cond(A) of the whole system for junction length ``l`` (m), 3D couplers: the blocks' extreme
        eigenvalues' ratio (:meth:`interface_server.coupling3d.Coupler3D.condition` for one zone)."""
        return _block_condition([c._A(l, c.block_diagonal) for c in self.couplers])

    def _stacked(self, name: str, role: str) -> sp.csr_matrix:
        """The zones' operators stacked over all the side's dofs: rows zone after zone, columns the side's."""
        w, blocks = self._width, []
        for k, c in enumerate(self.couplers):
            op = getattr(c, name).tocoo()
            dof = self._idx[role][k][op.col // w]
            blocks.append(sp.csr_matrix((op.data, (op.row, w * dof + op.col % w)), shape=(op.shape[0], w * self._n[role])))
        return sp.vstack(blocks).tocsr()

    @property
    def C_C(self) -> sp.csr_matrix:
        """C_C of the whole system (sum of the zones' rows, n_B x n_C; 3D: x3), m (paper eq. 70)."""
        return self._stacked("C_C", "cnem")

    @property
    def c_D(self) -> sp.csr_matrix:
        return self._stacked("c_D", "dem")

    @property
    def n_mediator(self) -> int:
        return int(sum(c.n_mediator for c in self.couplers))

    def _parts(self, v_c, v_d):
        for k, c in enumerate(self.couplers):
            yield k, c, v_c[self._idx["cnem"][k]], v_d[self._idx["dem"][k]]

    def _check(self, role: str, v):
        v = np.asarray(v, dtype=float)
        if v.shape[0] != self._n[role]:
            raise ProtocolError(f"{role}: expected velocities of {self._n[role]} bridge dofs, got shape {v.shape}")
        return v

    def residual(self, v_c: np.ndarray, v_d: np.ndarray) -> np.ndarray:
        """Each zone's constraint residual per mediator node (m/s), concatenated zone after zone."""
        v_c, v_d = self._check("cnem", v_c), self._check("dem", v_d)
        return np.concatenate([c.residual(a, b) for _, c, a, b in self._parts(v_c, v_d)])

    def solve(self, v_c: np.ndarray, v_d: np.ndarray, residual: bool = True) -> dict:
        """One step's corrections, each zone solved alone (the blocks of A); the same keys as a single
        coupler's, the residuals the largest over the zones."""
        v_c, v_d = self._check("cnem", v_c), self._check("dem", v_d)
        g_c, g_d = np.zeros_like(v_c), np.zeros_like(v_d)
        lams, before, after = [], [], []
        for k, c, a, b in self._parts(v_c, v_d):
            res = c.solve(a, b, residual=residual)
            g_c[self._idx["cnem"][k]] = res["g_cnem"].reshape(a.shape)
            g_d[self._idx["dem"][k]] = res["g_dem"].reshape(b.shape)
            lams.append(res["lambda"])
            before.append(res["residual_before"])
            after.append(res["residual"])
        return {"g_cnem": g_c, "g_dem": g_d, "lambda": np.concatenate(lams), "residual_before": max(before),
                "residual": max(after) if residual else None}
