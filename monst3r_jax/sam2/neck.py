"""SAM2 FPN neck and the 2-D sine position encoding.

Params: ``convs_{k}/{kernel (1,1,C,d), bias}``; conv k is the lateral of the k-th deepest trunk level (torch
``neck.convs.{k}.conv``). Top-down: from the deepest level up, a level listed in ``fpn_top_down_levels`` adds
the ×2 nearest upsample of the level below it (sum, or mean for ``fuse_type='avg'``); the others are their
lateral alone. Every level gets the sine encoding of its size.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.sam2.config import NeckConfig

__all__ = ["FpnNeck", "sine_position_encoding"]


@functools.lru_cache(maxsize=32)
def _sine_table(h: int, w: int, num_pos_feats: int, temperature: float) -> np.ndarray:
    # float32 step by step as torch's PositionEmbeddingSine(normalize=True, scale=2π) computes it
    f32 = np.float32
    n = num_pos_feats // 2
    scale = f32(2 * np.pi)
    y = np.arange(1, h + 1, dtype=f32) / (f32(h) + f32(1e-6)) * scale
    x = np.arange(1, w + 1, dtype=f32) / (f32(w) + f32(1e-6)) * scale
    dim_t = f32(temperature) ** ((2 * (np.arange(n, dtype=f32) // 2)) / f32(n))

    def enc(v):  # (L,) -> (L, n): sin at even slots, cos at odd slots, each pair one frequency
        a = v[:, None] / dim_t
        return np.stack([np.sin(a[:, 0::2]), np.cos(a[:, 1::2])], axis=-1).reshape(len(v), n)

    ey, ex = enc(y), enc(x)
    out = np.concatenate([np.broadcast_to(ey[:, None], (h, w, n)), np.broadcast_to(ex[None], (h, w, n))], -1)
    out = out.astype(f32)
    out.setflags(write=False)
    return out


def sine_position_encoding(h: int, w: int, num_pos_feats: int, temperature: float = 10000.0) -> jnp.ndarray:
    """(h, w, num_pos_feats) float32: y channels first, then x; coordinates 1..n over (n + 1e-6), times 2π."""
    if num_pos_feats % 4:
        raise ValueError(f"sine position encoding needs num_pos_feats divisible by 4, got {num_pos_feats}")
    return jnp.asarray(_sine_table(int(h), int(w), int(num_pos_feats), float(temperature)))


def _upsample2_nearest(x: jnp.ndarray) -> jnp.ndarray:
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


class FpnNeck(nn.Module):
    """Trunk levels (finest first, NHWC) -> (features, pos): lists of (B, h_l, w_l, d_model), finest first."""

    cfg: NeckConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, xs):
        c = self.cfg
        n = len(c.backbone_channel_list) - 1
        if len(xs) != n + 1:
            raise ValueError(f"FpnNeck: expected {n + 1} trunk levels, got {len(xs)}")
        if c.fpn_interp_model != "nearest" or c.fuse_type not in ("sum", "avg"):
            raise ValueError(f"FpnNeck: unsupported interp {c.fpn_interp_model!r} / fuse {c.fuse_type!r}")
        feats: list = [None] * (n + 1)
        pos: list = [None] * (n + 1)
        prev = None
        for i in range(n, -1, -1):
            lat = nn.Conv(c.d_model, (1, 1), dtype=self.dtype, param_dtype=jnp.float32,
                          precision=jax.lax.Precision.HIGHEST, name=f"convs_{n - i}")(xs[i])
            if i in c.fpn_top_down_levels and prev is not None:
                # the official upsamples in float32, then sums in the lateral's dtype
                prev = lat + _upsample2_nearest(prev.astype(jnp.float32)).astype(lat.dtype)
                if c.fuse_type == "avg":
                    prev = prev / 2
            else:
                prev = lat
            feats[i] = prev
            b, h, w, _ = prev.shape
            pe = sine_position_encoding(h, w, c.num_pos_feats, c.temperature)
            pos[i] = jnp.broadcast_to(pe[None], (b, h, w, c.num_pos_feats)).astype(prev.dtype)
        return feats, pos
