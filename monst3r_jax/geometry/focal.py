"""Focal length from a camera-frame pointmap (PIPELINE §5.9; dust3r ``estimate_focal_knowing_depth``).

Pixels are the integer grid centred on pp: p = (u - cx, v - cy). With r = (x/z, y/z) (NaN / +-inf -> 0):
* 'weiszfeld': f0 = mean(r.p)/mean(r.r), then 10 IRLS steps with w = 1/max(||p - f r||, 1e-8),
  f = mean(w r.p)/mean(w r.r)  (the L1 fit of p ~ f r).
* 'median': torch.nanmedian (the **lower** median for an even count) of the votes u z/x and v z/y.
Finally f is clipped to [min_focal, max_focal] * focal_base, focal_base = max(H, W) / (2 tan 30deg).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from monst3r_jax.geometry.camera import pixel_grid
from monst3r_jax.geometry.median import masked_median

__all__ = ["estimate_focal_knowing_depth", "focal_base"]


def focal_base(H: int, W: int) -> float:
    """max(H, W) / (2 tan(60deg / 2)): the focal of a 60 degree field of view on the long side."""
    return max(H, W) / (2.0 * math.tan(math.radians(60.0) / 2.0))


def _nanmedian_lower(v):
    """torch.nanmedian along the last axis: lower median of the non-NaN values (NaN if none)."""
    return masked_median(v, ~jnp.isnan(v), mode="lower")


def estimate_focal_knowing_depth(
    pts3d, pp, mode: str = "weiszfeld", min_focal: float = 0.0, max_focal: float = math.inf, n_iter: int = 10
):
    """pts3d (B, H, W, 3) camera-frame points, pp (B, 2) = (cx, cy) -> focal (B,) in pixels."""
    pts3d = jnp.asarray(pts3d)
    if pts3d.ndim != 4 or pts3d.shape[-1] != 3:
        raise ValueError(f"estimate_focal_knowing_depth: pts3d must be (B, H, W, 3), got {pts3d.shape}")
    B, H, W, _ = pts3d.shape
    pp = jnp.asarray(pp, pts3d.dtype)
    if pp.shape != (B, 2):
        raise ValueError(f"estimate_focal_knowing_depth: pp must be ({B}, 2), got {pp.shape}")
    pix = pixel_grid(H, W).astype(pts3d.dtype).reshape(1, H * W, 2) - pp[:, None, :]  # (B, HW, 2)
    P = pts3d.reshape(B, H * W, 3)
    if mode == "median":
        u, v = pix[..., 0], pix[..., 1]
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        votes = jnp.concatenate([u * z / x, v * z / y], -1)  # (B, 2HW), inf/NaN as torch makes them
        f = _nanmedian_lower(votes)
    elif mode == "weiszfeld":
        r = jnp.nan_to_num(P[..., :2] / P[..., 2:3], nan=0.0, posinf=0.0, neginf=0.0)  # (B, HW, 2)
        dot_rp = jnp.sum(r * pix, -1)
        dot_rr = jnp.sum(r * r, -1)
        f = jnp.mean(dot_rp, 1) / jnp.mean(dot_rr, 1)

        def irls(_, f):
            res = pix - f[:, None, None] * r
            dis = jnp.sqrt(jnp.sum(res * res, -1))
            w = 1.0 / jnp.maximum(dis, 1e-8)
            return jnp.mean(w * dot_rp, 1) / jnp.mean(w * dot_rr, 1)

        # a loop, not n_iter unrolled copies: the PairViewer program compiles faster, runs the same
        f = jax.lax.fori_loop(0, n_iter, irls, f)
    else:
        raise ValueError(f"estimate_focal_knowing_depth: mode must be 'weiszfeld' or 'median', got {mode!r}")
    fb = focal_base(H, W)
    return jnp.clip(f, min_focal * fb, max_focal * fb)
