"""Confidence clean-up of the aligned point cloud (official ``clean_pointcloud``, PIPELINE.md §5.12).

A pixel of frame i is "bad" when, seen from another camera j, it lies in front of what camera j
reconstructs at that pixel (depth < (1 - tol) * D_j) while being less confident than j's pixel: it
would float in front of a surface that j sees better. Its confidence is clipped to ``bad_conf``.
Frames are visited in order and the confidences already lowered are the ones compared next, as in the
official loop. Only confidences change, never poses or depths.
"""

from __future__ import annotations

import numpy as np


def clean_pointcloud(conf: np.ndarray, K: np.ndarray, c2w: np.ndarray, depths: np.ndarray, pts3d: np.ndarray,
                     tol: float = 0.001, bad_conf: float = 0.0) -> np.ndarray:
    """conf (N,H,W), K (N,3,3), c2w (N,4,4), depths (N,H,W), pts3d (N,H,W,3) world -> cleaned conf (N,H,W)."""
    res = np.array(conf, dtype=np.float32, copy=True)
    n, h, w = res.shape
    w2c = np.linalg.inv(np.asarray(c2w, np.float64))
    K = np.asarray(K, np.float64)
    # K [R | t] in one product: its third row is [R | t]'s (K's is (0, 0, 1)), so it also gives the depth in j
    M = K @ w2c[:, :3, :3]  # (N, 3, 3)
    b = np.einsum("nij,nj->ni", K, w2c[:, :3, 3])  # (N, 3)
    pts = np.asarray(pts3d, np.float64).reshape(n, -1, 3)
    flat_depth, flat_conf = np.asarray(depths).reshape(n, -1), res.reshape(n, -1)  # views: res updates show
    for i in range(n):
        ci = flat_conf[i]
        for j in range(n):
            if i == j:
                continue
            uvz = pts[i] @ M[j].T + b[j]  # (P, 3): (u z, v z, z) of frame i's points in camera j
            z = uvz[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.round(uvz[:, 0] / z)
                v = np.round(uvz[:, 1] / z)
            idx = np.flatnonzero((z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h))
            lin = (v[idx] * w + u[idx]).astype(np.intp)  # flat pixel index in j (1-D gathers are faster)
            bad = (z[idx] < (1 - tol) * flat_depth[j][lin]) & (ci[idx] < flat_conf[j][lin])
            sel = idx[bad]
            ci[sel] = np.minimum(ci[sel], bad_conf)
    return res
