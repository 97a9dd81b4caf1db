"""Symmetric 3 x 3 block storage of the CNEM stiffness (common.numerics.spmv): the numba product
against its plain-Python reference and against the CSR product of the free block."""
import numpy as np
import pytest
import scipy.sparse as sp

from common.numerics.spmv import SymmetricBlockMatrix

# Every comparison is the same sums in another order: round-off relative to the product's size.
ROUND_OFF = 1e-13


def _random_symmetric(n: int, density: float, seed: int) -> sp.csr_matrix:
    """A random symmetric (3n, 3n) matrix with a node-block pattern (some blocks half filled)."""
    rng = np.random.default_rng(seed)
    A = sp.random(3 * n, 3 * n, density=density, random_state=rng, format="csr")
    return (A + A.T + sp.identity(3 * n)).tocsr()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_matches_reference_and_csr(seed):
    n = 23
    K = _random_symmetric(n, 0.15, seed)
    rng = np.random.default_rng(100 + seed)
    dropped = rng.random(n) < 0.2
    scale = rng.uniform(0.05, 1.0, n)
    u = rng.standard_normal((n, 3))
    free = np.flatnonzero(~np.repeat(dropped, 3))
    for row_scale in (None, scale):
        S = SymmetricBlockMatrix.from_csr(K, dropped, row_scale=row_scale)
        want = np.zeros(3 * n)
        want[free] = K[free][:, free] @ u.reshape(-1)[free]
        if row_scale is not None:
            want *= np.repeat(row_scale, 3)
        want = want.reshape(n, 3)
        got, ref = S.matvec(u), S.matvec_reference(u)
        tol = ROUND_OFF * np.abs(want).max()
        assert np.abs(ref - want).max() < tol
        assert np.abs(got - ref).max() < tol
        assert np.all(got[dropped] == 0.0)           # the clamped nodes' rows are not stored
    # the stored blocks are the free block exactly (no row scaling in to_csr)
    S = SymmetricBlockMatrix.from_csr(K, dropped)
    P = sp.diags((~np.repeat(dropped, 3)).astype(float))
    assert abs(S.to_csr() - P @ K @ P).max() == 0.0


def test_nonsymmetric_is_refused():
    K = _random_symmetric(5, 0.3, 7).tolil()
    K[0, 4] += 1.0
    with pytest.raises(ValueError, match="not symmetric"):
        SymmetricBlockMatrix.from_csr(K.tocsr())


def test_cnem_beam_force_matches_the_free_block():
    """The beam's internal force (block product) is -K_ff u on a coupled validation beam, both force
    weightings (the particle form's K = diag(alpha) K0 is not symmetric: K0 stored, rows scaled)."""
    from cnem_solver.beam3d import build_beam
    from common.io.scene import load_scene

    base = ["model=coupled", "cnem.h=5mm", "dem.mean_radius=1mm", "regions.dem_start=80mm", "coupling.L_B=10mm",
            "coupling.h_B=5mm"]
    for weighting in ("bond", "particle"):
        beam = build_beam(load_scene("validation-tension", base + [f"coupling.force_weighting={weighting}"]))
        assert beam.K_op is not None and beam.fixed.any()        # clamped at x = 0
        u = np.random.default_rng(3).standard_normal((beam.n_nodes, 3)) * 1e-6
        want = np.zeros(u.size)
        want[beam._free] = -(beam.K_ff @ u.reshape(-1)[beam._free])
        got = beam.internal_force(u)
        assert np.abs(got.ravel() - want).max() < ROUND_OFF * np.abs(want).max()
        assert np.all(got[beam._fixed_nodes] == 0.0)


@pytest.mark.parametrize("shape", [(7, 19), (31, 5), (0, 4)])
def test_csr3_matches_reference_and_scipy(shape):
    from common.numerics.spmv import Csr3

    rng = np.random.default_rng(shape[0])
    A = sp.random(*shape, density=0.3, random_state=rng, format="csr")
    X = rng.standard_normal((shape[1], 3))
    op = Csr3(A)
    want = A @ X
    got, ref = op.matvec(X), op.matvec_reference(X)
    tol = ROUND_OFF * max(np.abs(want).max(initial=0.0), 1.0)   # (the empty matrix: an absolute floor)
    assert got.shape == ref.shape == (shape[0], 3)
    assert np.abs(ref - want).max(initial=0.0) < tol
    assert np.abs(got - ref).max(initial=0.0) < tol
    with pytest.raises(ValueError):
        op.matvec(X[:, :2])
