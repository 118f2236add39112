"""Hiera trunk of SAM2 (hieradet): patch embed, windowed position embedding, multi-scale blocks.

Layout NHWC. Params (flax names, torch names in ``keys_encoder``)::

    patch_embed/{kernel (7,7,3,C0), bias}        pos_embed (1,bh,bw,C0)    pos_embed_window (1,w0,w0,C0)
    blocks_{i}/norm1, attn/{qkv (Ci, 3 Co), proj (Co, Co)}, norm2, mlp/{layers_0, layers_1}, [proj (Ci, Co)]

A block is pre-LN: ``x = shortcut + attn(window(norm1 x))``, ``x += mlp(norm2 x)``. At a stage change the
shortcut is ``maxpool2x2(proj(norm1 x))`` and the queries are max-pooled 2x2 inside each window (so the window
shrinks by the stride). Windows pad the bottom/right with zeros when the size does not divide.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from monst3r_jax.sam2.config import HieraConfig
from monst3r_jax.sam2.resize import resize_bicubic

__all__ = ["Hiera", "MultiScaleBlock", "attention", "max_pool2", "window_partition", "window_unpartition"]

HIGHEST = jax.lax.Precision.HIGHEST
_Q_CHUNK = 1024  # query rows per step of a long (global) attention: bounds the (H, chunk, Nk) score block


def _dense(features: int, name: str, dtype) -> nn.Dense:
    return nn.Dense(features, dtype=dtype, param_dtype=jnp.float32, precision=HIGHEST, name=name)


def _norm(name: str, dtype) -> nn.LayerNorm:
    # eps 1e-6 and the two-pass variance, as torch's LayerNorm
    return nn.LayerNorm(epsilon=1e-6, dtype=dtype, param_dtype=jnp.float32, use_fast_variance=False, name=name)


def max_pool2(x: jnp.ndarray, stride: tuple[int, int]) -> jnp.ndarray:
    """(B, H, W, C) -> (B, H // sh, W // sw, C): torch MaxPool2d(kernel=stride, stride, ceil_mode=False)."""
    b, h, w, c = x.shape
    sh, sw = stride
    x = x[:, : h // sh * sh, : w // sw * sw]
    return x.reshape(b, h // sh, sh, w // sw, sw, c).max(axis=(2, 4))


def window_partition(x: jnp.ndarray, ws: int) -> tuple[jnp.ndarray, tuple[int, int]]:
    """(B, H, W, C) -> (B·nh·nw, ws, ws, C) with zero padding at the bottom/right; returns the padded (Hp, Wp)."""
    b, h, w, c = x.shape
    ph, pw = (-h) % ws, (-w) % ws
    if ph or pw:
        x = jnp.pad(x, ((0, 0), (0, ph), (0, pw), (0, 0)))
    hp, wp = h + ph, w + pw
    x = x.reshape(b, hp // ws, ws, wp // ws, ws, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, ws, ws, c), (hp, wp)


def window_unpartition(x: jnp.ndarray, ws: int, pad_hw: tuple[int, int], hw: tuple[int, int]) -> jnp.ndarray:
    """Inverse of ``window_partition``: (B·nh·nw, ws, ws, C) -> (B, H, W, C), padding cropped."""
    hp, wp = pad_hw
    c = x.shape[-1]
    b = x.shape[0] // ((hp // ws) * (wp // ws))
    x = x.reshape(b, hp // ws, wp // ws, ws, ws, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, hp, wp, c)
    return x[:, : hw[0], : hw[1]]


def _attend(q, k, v):
    s = jnp.einsum("bqhd,bkhd->bhqk", q, k, precision=HIGHEST)
    p = jax.nn.softmax(s.astype(jnp.float32), axis=-1).astype(v.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", p, v, precision=HIGHEST)


def attention(q: jnp.ndarray, k: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """softmax(q kᵀ / √hd) v for q (B, Nq, H, hd), k/v (B, Nk, H, hd) -> (B, Nq, H, hd).

    Long queries (the global blocks: 4096 tokens at 1024²) go in chunks of ``_Q_CHUNK`` rows through
    ``lax.map``, so the score block stays (B, H, chunk, Nk) instead of (B, H, Nq, Nk)."""
    q = q * jnp.asarray(q.shape[-1] ** -0.5, q.dtype)
    b, nq, h, d = q.shape
    if nq <= _Q_CHUNK or nq % _Q_CHUNK:
        return _attend(q, k, v)
    qc = q.reshape(b, nq // _Q_CHUNK, _Q_CHUNK, h, d).transpose(1, 0, 2, 3, 4)
    out = jax.lax.map(lambda qi: _attend(qi, k, v), qc)
    return out.transpose(1, 0, 2, 3, 4).reshape(b, nq, h, v.shape[-1])


class MultiScaleAttention(nn.Module):
    """qkv (rows [q | k | v], heads of hd consecutive), optional 2x2 max-pool of q, attention, proj."""

    dim_out: int
    num_heads: int
    q_stride: tuple[int, int] | None = None
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):  # (B, h, w, C) -> (B, h', w', Co)
        b, h, w, _ = x.shape
        qkv = _dense(3 * self.dim_out, "qkv", self.dtype)(x).reshape(b, h * w, 3, self.num_heads, -1)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        if self.q_stride is not None:
            q = max_pool2(q.reshape(b, h, w, -1), self.q_stride)
            h, w = q.shape[1:3]
            q = q.reshape(b, h * w, self.num_heads, -1)
        out = attention(q, k, v).reshape(b, h, w, self.dim_out)
        return _dense(self.dim_out, "proj", self.dtype)(out)


class MultiScaleBlock(nn.Module):
    dim: int
    dim_out: int
    num_heads: int
    window_size: int  # 0: global attention
    q_stride: tuple[int, int] | None = None
    mlp_ratio: float = 4.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):  # (B, H, W, Ci) -> (B, H', W', Co)
        shortcut = x
        x = _norm("norm1", self.dtype)(x)
        if self.dim != self.dim_out:
            shortcut = _dense(self.dim_out, "proj", self.dtype)(x)
            if self.q_stride is not None:
                shortcut = max_pool2(shortcut, self.q_stride)
        ws = self.window_size
        if ws > 0:
            x, _ = window_partition(x, ws)
        x = MultiScaleAttention(self.dim_out, self.num_heads, self.q_stride, self.dtype, name="attn")(x)
        if ws > 0:
            if self.q_stride is not None:
                ws //= self.q_stride[0]
            h, w = shortcut.shape[1:3]
            x = window_unpartition(x, ws, (h + (-h) % ws, w + (-w) % ws), (h, w))
        x = shortcut + x
        y = _norm("norm2", self.dtype)(x)
        y = _Mlp(int(self.dim_out * self.mlp_ratio), self.dim_out, self.dtype, name="mlp")(y)
        return x + y


class _Mlp(nn.Module):
    hidden: int
    out: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = nn.gelu(_dense(self.hidden, "layers_0", self.dtype)(x), approximate=False)  # torch nn.GELU (erf)
        return _dense(self.out, "layers_1", self.dtype)(x)


def _tile_window_embed(pos: jnp.ndarray, win: jnp.ndarray) -> jnp.ndarray:
    reps = (1, pos.shape[1] // win.shape[1], pos.shape[2] // win.shape[2], 1)
    return pos + jnp.tile(win, reps)


class Hiera(nn.Module):
    """Images (B, S, S, 3) -> per-stage features [(B, S/4, S/4, C0), (B, S/8, S/8, 2 C0), ...], stride 4·2^k."""

    cfg: HieraConfig
    dtype: Any = jnp.float32

    def pos_embed(self, hw: tuple[int, int], bkg: jnp.ndarray, win: jnp.ndarray) -> jnp.ndarray:
        """(1, h, w, C): bicubic-resized background embedding + the window embedding tiled (h, w multiples of it)."""
        if hw[0] % win.shape[1] or hw[1] % win.shape[2]:
            raise ValueError(f"Hiera: feature map {hw} is not a multiple of the window embedding {win.shape[1:3]}")
        return _tile_window_embed(resize_bicubic(bkg, hw, axes=(1, 2)), win)

    @nn.compact
    def __call__(self, x):
        c = self.cfg
        e = c.embed_dim
        x = nn.Conv(e, (7, 7), strides=(4, 4), padding=((3, 3), (3, 3)), dtype=self.dtype, param_dtype=jnp.float32,
                    precision=HIGHEST, name="patch_embed")(x.astype(self.dtype))
        bkg = self.param("pos_embed", nn.initializers.zeros, (1, *c.window_pos_embed_bkg_spatial_size, e))
        w0 = c.window_spec[0]
        win = self.param("pos_embed_window", nn.initializers.zeros, (1, w0, w0, e))
        x = x + self.pos_embed(x.shape[1:3], bkg, win).astype(x.dtype)
        outs, ends = [], set(c.stage_ends)
        for i, (din, dout, heads, window, pool) in enumerate(c.blocks()):
            x = MultiScaleBlock(din, dout, heads, window, tuple(c.q_stride) if pool else None, c.mlp_ratio,
                                self.dtype, name=f"blocks_{i}")(x)
            if i in ends:
                outs.append(x)
        return outs
