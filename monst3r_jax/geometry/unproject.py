"""Depth maps to world points: the JAX function and its numpy twin (same formula, any float dtype).

Pixel (u, v) on the integer grid (the optimiser's convention), z-depth D, intrinsics K, camera-to-world
``c2w``: ``X_world = R (D (u - cx) / fx, D (v - cy) / fy, D) + t``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def unproject(depths, K, c2w) -> jnp.ndarray:
    """(..., H, W) z-depth, (..., 3, 3) intrinsics, (..., 4, 4) camera-to-world -> (..., H, W, 3) world points."""
    depths = jnp.asarray(depths)
    h, w = depths.shape[-2:]
    v, u = jnp.meshgrid(jnp.arange(h, dtype=depths.dtype), jnp.arange(w, dtype=depths.dtype), indexing="ij")
    K = jnp.asarray(K, depths.dtype)
    c2w = jnp.asarray(c2w, depths.dtype)
    x = (u - K[..., 0, 2, None, None]) / K[..., 0, 0, None, None] * depths
    y = (v - K[..., 1, 2, None, None]) / K[..., 1, 1, None, None] * depths
    cam = jnp.stack([x, y, depths], -1)
    return jnp.einsum("...ij,...hwj->...hwi", c2w[..., :3, :3], cam) + c2w[..., None, None, :3, 3]


def unproject_np(depths: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """numpy twin of `unproject` (computed in the dtype of ``depths``: float64 in, float64 reference out);
    (N, H, W), (N, 3, 3), (N, 4, 4) -> (N, H, W, 3)."""
    n, h, w = depths.shape
    v, u = np.mgrid[0:h, 0:w].astype(depths.dtype)
    x = (u[None] - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None] * depths
    y = (v[None] - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None] * depths
    cam = np.stack([x, y, depths], -1)  # (N, H, W, 3)
    return np.einsum("nij,nhwj->nhwi", c2w[:, :3, :3], cam) + c2w[:, None, None, :3, 3]
