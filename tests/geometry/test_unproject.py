"""`geometry.unproject`: the JAX function against its numpy twin evaluated in float64, on random cameras."""

from __future__ import annotations

import numpy as np
import pytest

from monst3r_jax.geometry.rotation import rotvec_to_rotmat
from monst3r_jax.geometry.unproject import unproject, unproject_np


@pytest.mark.parametrize("seed", range(4))
def test_jax_unproject_matches_the_float64_twin(seed):
    rng = np.random.default_rng(seed)
    n, h, w = rng.integers(1, 4), rng.integers(2, 9), rng.integers(2, 9)
    depth = rng.uniform(0.1, 20.0, (n, h, w))
    f = rng.uniform(50, 500, (n, 2))
    pp = rng.uniform(0, 1, (n, 2)) * [w, h]
    K = np.zeros((n, 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f[:, 0], f[:, 1], pp[:, 0], pp[:, 1], 1.0
    c2w = np.tile(np.eye(4), (n, 1, 1))
    u_, _, vt = np.linalg.svd(np.asarray(rotvec_to_rotmat(rng.normal(0, 1, (n, 3)).astype(np.float32)), np.float64))
    c2w[:, :3, :3] = u_ @ vt  # exactly orthonormal in float64
    c2w[:, :3, 3] = rng.normal(0, 5, (n, 3))
    ref = unproject_np(depth, K, c2w)
    got = np.asarray(unproject(depth.astype(np.float32), K.astype(np.float32), c2w.astype(np.float32)))
    assert got.shape == (n, h, w, 3) and got.dtype == np.float32
    # float32 inputs and arithmetic: a few ulps of the largest coordinate (|x| <= ~40 here)
    scale = np.abs(ref).max()
    np.testing.assert_allclose(got, ref, rtol=0, atol=4e-6 * scale)
    # the twin is the formula: camera-frame z equals the depth, and re-projection gives the pixel grid back
    cam = np.einsum("nji,nhwj->nhwi", c2w[:, :3, :3], ref - c2w[:, None, None, :3, 3])
    np.testing.assert_allclose(cam[..., 2], depth, rtol=1e-12)
    v, u = np.mgrid[0:h, 0:w]
    np.testing.assert_allclose(cam[..., 0] / cam[..., 2] * f[:, 0, None, None] + pp[:, 0, None, None],
                               np.broadcast_to(u, (n, h, w)), atol=1e-9)
    np.testing.assert_allclose(cam[..., 1] / cam[..., 2] * f[:, 1, None, None] + pp[:, 1, None, None],
                               np.broadcast_to(v, (n, h, w)), atol=1e-9)
