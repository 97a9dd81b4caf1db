"""The check points' record of what the load drives (common.numerics.sampling): exact on rigid motions."""
from __future__ import annotations

import numpy as np
import pytest

from common.numerics.sampling import load_checkpoints, section_rotation


def _slabs(seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1e-2, 1e-2, size=(60, 3))
    x[:, 0] = np.repeat([0.025, 0.05, 0.075], 20)
    return x, [np.arange(20 * i, 20 * (i + 1)) for i in range(3)], rng


def test_torque_reads_each_slabs_rotation():
    x, slabs, rng = _slabs(3)
    thetas = [1e-3, 2e-3, 3e-3]
    u, v = np.zeros_like(x), np.zeros_like(x)
    for s, th in zip(slabs, thetas):  # small rotations (the LSQ rotation is exact for the linearised field)
        r = x[s] - np.array([0.0, 0.001, -0.002])
        u[s] = np.column_stack([np.zeros(len(s)), -th * r[:, 2], th * r[:, 1]]) + rng.normal(size=3) * 1e-6
        v[s] = 10.0 * u[s]
    w = rng.uniform(0.5, 2.0, size=len(x))
    for weights in (None, w):
        out = load_checkpoints("torque", x, u, v, slabs, weights)
        # 1e-12: round-off of sums of 20 terms; a translation of the slab reads 0 whatever its weights
        np.testing.assert_allclose(out["checkpoints/rotation"], thetas, rtol=1e-12)
        np.testing.assert_allclose(out["checkpoints/rotation_rate"], 10.0 * np.array(thetas), rtol=1e-12)
    assert section_rotation(x[:1], u[:1]) != section_rotation(x[:1], u[:1])  # one point: NaN, nothing to read


def test_transverse_is_the_weighted_mean_and_axial_loads_add_nothing():
    x, slabs, rng = _slabs(4)
    u, v = rng.normal(size=x.shape), rng.normal(size=x.shape)
    w = rng.uniform(0.5, 2.0, size=len(x))
    out = load_checkpoints("transverse", x, u, v, slabs, w)
    for i, s in enumerate(slabs):  # 1e-13: np.average against a dot product, 20 terms of round-off apart
        assert out["checkpoints/transverse_velocity"][i] == pytest.approx(np.dot(w[s], v[s, 1]) / w[s].sum(), rel=1e-13)
        assert out["checkpoints/transverse_displacement"][i] == pytest.approx(
            np.dot(w[s], u[s, 1]) / w[s].sum(), rel=1e-13)
    assert load_checkpoints("step", x, u, v, slabs) == {} and load_checkpoints("pulse", x, u, v, slabs) == {}
