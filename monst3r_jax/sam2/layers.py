"""Small building blocks shared by the SAM2 heads: dense/conv wrappers, LayerNorm2d, the SAM MLP, attention
with optional axial RoPE (adjacent-pair rotation), all NHWC / (B, L, C) and float32 at HIGHEST precision.

Parameter names mirror the torch modules (``q_proj``, ``layers_0`` ...) so `keys_video.video_spec` maps
one-to-one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

HIGHEST = jax.lax.Precision.HIGHEST
# attention score blocks above this many elements are computed in query chunks (bounded memory on long
# clips: hiera-l cross-attention of 4096 queries against ~33 memory frames is 5.5e8 scores)
_MAX_SCORES = 1 << 25
_RAW_VALUES = True


def gelu(x):
    """torch.nn.GELU() (exact erf form; jax's default is the tanh approximation)."""
    return jax.nn.gelu(x, approximate=False)


def dense(features: int, name: str, use_bias: bool = True) -> nn.Dense:
    return nn.Dense(features, use_bias=use_bias, precision=HIGHEST, name=name)


def conv(features: int, k: int, name: str, stride: int = 1, pad: int = 0, groups: int = 1) -> nn.Conv:
    return nn.Conv(features, (k, k), strides=(stride, stride), padding=((pad, pad), (pad, pad)),
                   feature_group_count=groups, precision=HIGHEST, name=name)


def layer_norm(name: str, eps: float = 1e-5) -> nn.LayerNorm:
    """torch LayerNorm over the last axis (LayerNorm2d of SAM2 is the same over channels, eps 1e-6)."""
    return nn.LayerNorm(epsilon=eps, name=name)


class ConvTransposeK(nn.Module):
    """torch ConvTranspose2d with kernel == stride (no overlap): (B, h, w, Cin) -> (B, k*h, k*w, Cout).

    kernel (k, k, Cin, Cout) = torch (Cin, Cout, k, k).transpose(2, 3, 0, 1) (the "convT" kind)."""

    features: int
    k: int

    @nn.compact
    def __call__(self, x):
        b, h, w, c = x.shape
        kern = self.param("kernel", nn.initializers.lecun_normal(), (self.k, self.k, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        y = jnp.einsum("bhwc,xyco->bhxwyo", x, kern, precision=HIGHEST)
        return y.reshape(b, h * self.k, w * self.k, self.features) + bias


class MLP(nn.Module):
    """SAM's MLP: `num_layers` linears (`layers_i`), ReLU between, optional sigmoid on the output."""

    hidden_dim: int
    output_dim: int
    num_layers: int
    sigmoid_output: bool = False

    @nn.compact
    def __call__(self, x):
        for i in range(self.num_layers):
            last = i == self.num_layers - 1
            x = dense(self.output_dim if last else self.hidden_dim, f"layers_{i}")(x)
            if not last:
                x = jax.nn.relu(x)
        return jax.nn.sigmoid(x) if self.sigmoid_output else x


def axial_rope_angles(h: int, w: int, head_dim: int, theta: float) -> np.ndarray:
    """(h*w, head_dim/2) float32 angles of SAM2's axial RoPE: [x-frequencies, y-frequencies], token
    index i at x = i mod w, y = i div w (float32 products, as torch.polar receives them)."""
    freqs = (1.0 / (theta ** (np.arange(0, head_dim, 4)[: head_dim // 4].astype(np.float32) / head_dim)))
    freqs = freqs.astype(np.float32)
    t = np.arange(h * w, dtype=np.float32)
    tx, ty = (t % w).astype(np.float32), np.floor(t / w).astype(np.float32)
    return np.concatenate([np.outer(tx, freqs), np.outer(ty, freqs)], axis=-1).astype(np.float32)


def apply_rope(x, angles):
    """Rotate adjacent channel pairs (2j, 2j+1) of x (B, heads, L, D) by angles (L, D/2)."""
    shape = x.shape
    xr = x.astype(jnp.float32).reshape(*shape[:-1], shape[-1] // 2, 2)
    cos, sin = jnp.cos(angles), jnp.sin(angles)
    a, b = xr[..., 0], xr[..., 1]
    return jnp.stack([a * cos - b * sin, a * sin + b * cos], axis=-1).reshape(shape).astype(x.dtype)


def attend(q, k, v, key_mask=None):
    """softmax(q k^T / sqrt(D)) v for q (B, H, Lq, D), k/v (B, H, Lk, D); key_mask (Lk,) bool drops keys.
    Computed in query chunks when the score block is large (same numbers, bounded memory)."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    bias = None if key_mask is None else jnp.where(key_mask, 0.0, -jnp.inf).astype(jnp.float32)

    def block(qc):
        s = jnp.einsum("bhqd,bhkd->bhqk", qc, k, precision=HIGHEST) * scale
        if bias is not None:
            s = s + bias
        return jnp.einsum("bhqk,bhkd->bhqd", jax.nn.softmax(s, axis=-1), v, precision=HIGHEST)

    b, h, lq, d = q.shape
    lk = k.shape[2]
    if b * h * lq * lk <= _MAX_SCORES:
        return block(q)
    chunk = max(1, _MAX_SCORES // (b * h * lk))
    while lq % chunk:
        chunk -= 1
    qs = q.reshape(b, h, lq // chunk, chunk, d).transpose(2, 0, 1, 3, 4)
    out = jax.lax.map(block, qs)
    return out.transpose(1, 2, 0, 3, 4).reshape(b, h, lq, v.shape[-1])


class Attention(nn.Module):
    """SAM attention: q/k/v projections to `embedding_dim // downsample_rate`, `num_heads` heads, out_proj.

    With `rope_theta` set it is SAM2's RoPEAttention: queries and the first `len(k) - num_k_exclude_rope`
    keys are rotated; `rope_k_repeat` tiles the query grid's table once per memory frame (every memory frame
    has the query's spatial size). The grid is (h, w) = `rope_hw`, the query's square token grid."""

    embedding_dim: int
    num_heads: int
    downsample_rate: int = 1
    kv_in_dim: int | None = None
    rope_theta: float | None = None
    rope_k_repeat: bool = False

    @nn.compact
    def __call__(self, q, k, v, *, rope_hw: Sequence[int] | None = None, num_k_exclude_rope: int = 0,
                 key_mask=None):
        inner = self.embedding_dim // self.downsample_rate
        q = dense(inner, "q_proj")(q)
        k = dense(inner, "k_proj")(k)
        v_proj = dense(inner, "v_proj")
        # one head over narrow values (memory attention: 64-d memories, 256-d heads): the softmax weights sum
        # to 1, so weighting the raw values and projecting after is the same affine map at 1/4 of the cost
        raw_values = _RAW_VALUES and self.num_heads == 1 and v.shape[-1] < inner

        def heads(x):
            b, n, c = x.shape
            return x.reshape(b, n, self.num_heads, c // self.num_heads).transpose(0, 2, 1, 3)

        q, k = heads(q), heads(k)
        v = v[:, None] if raw_values else heads(v_proj(v))
        if self.rope_theta is not None:
            h, w = rope_hw
            if h * w != q.shape[2]:
                raise ValueError(f"RoPE grid {h}x{w} does not match {q.shape[2]} query tokens")
            ang = jnp.asarray(axial_rope_angles(h, w, q.shape[-1], self.rope_theta))
            q = apply_rope(q, ang)
            n_rope = k.shape[2] - num_k_exclude_rope
            if n_rope > 0:
                reps = n_rope // q.shape[2]
                if n_rope != q.shape[2] and (not self.rope_k_repeat or reps * q.shape[2] != n_rope):
                    raise ValueError(f"RoPE keys: {n_rope} rotated keys are not a multiple of {q.shape[2]}")
                k = jnp.concatenate([apply_rope(k[:, :, :n_rope], jnp.tile(ang, (reps, 1))), k[:, :, n_rope:]],
                                    axis=2)
        out = attend(q, k, v, key_mask)
        if raw_values:
            out = v_proj(out)
        b, nh, n, d = out.shape
        out = out.transpose(0, 2, 1, 3).reshape(b, n, nh * d)
        return dense(self.embedding_dim, "out_proj")(out)
