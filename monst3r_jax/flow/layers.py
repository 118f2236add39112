"""Flax building blocks shared by SEA-RAFT and RAFT v1 (NHWC, torch-symmetric padding, eval-mode norms).

Submodule names mirror the torch state_dict (``layer1.0.conv1`` -> ``layer1_0/conv1``) so that
``flow_load`` maps names mechanically. Convs run at ``Precision.HIGHEST`` (no TF32 on GPU).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = ["conv", "DepthwiseConv", "norm_layer", "ResidualBlock", "BottleneckBlock", "instance_norm", "compute_dtype",
           "map_batch"]


def compute_dtype(name: str) -> Any:
    return jnp.bfloat16 if name == "bfloat16" else jnp.float32


def map_batch(body, module: nn.Module, *xs: jax.Array) -> Any:
    """``body(module, *slices)`` on one batch element after the other (``nn.scan`` over axis 0), stacked.

    ``xs[k]`` (N, ...) -> ``body`` sees (1, ...) slices and returns a pytree of (1, ...) arrays -> (N, ...).
    For the encoders: run on the whole batch, XLA overlaps the images' full-resolution activations (the
    biggest buffers of the network); a loop holds one image's at a time. Eval-mode BatchNorm and per-sample
    instance norm make it the batched result."""

    def step(mdl, carry, sl):
        return carry, body(mdl, *[s[None] for s in sl])

    scan = nn.scan(step, variable_broadcast=["params", "batch_stats"], split_rngs={"params": False})
    _, ys = scan(module, (), xs)
    return jax.tree.map(lambda y: y.reshape(y.shape[:1] + y.shape[2:]), ys)


def conv(features: int, k: int | tuple[int, int], stride: int = 1, pad: int | tuple[int, int] | None = None,
         name: str | None = None, dtype: Any = jnp.float32, groups: int = 1) -> nn.Conv:
    """torch ``Conv2d(.., k, stride, padding=pad)`` (pad defaults to k//2), with bias."""
    kh, kw = (k, k) if isinstance(k, int) else k
    if pad is None:
        pad = (kh // 2, kw // 2)
    ph, pw = (pad, pad) if isinstance(pad, int) else pad
    return nn.Conv(features, (kh, kw), strides=(stride, stride), padding=((ph, ph), (pw, pw)),
                   feature_group_count=groups, precision=jax.lax.Precision.HIGHEST, dtype=dtype,
                   param_dtype=jnp.float32, name=name)


class DepthwiseConv(nn.Module):
    """Depthwise k x k conv (torch ``groups=C``, padding k//2), params as ``nn.Conv``'s: kernel (k, k, 1, C), bias.

    Written as k*k shifted multiply-adds: XLA:CPU's grouped convolution is ~14x slower at MonST3R's sizes
    (7x7 on 36x64x384: 220 ms vs 16 ms, load ~18); on GPU it fuses into one elementwise kernel."""

    k: int = 7
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        C, k, p = x.shape[-1], self.k, self.k // 2
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, 1, C), jnp.float32).astype(self.dtype)
        bias = self.param("bias", nn.initializers.zeros, (C,), jnp.float32).astype(self.dtype)
        x = x.astype(self.dtype)
        H, W = x.shape[1:3]
        xp = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
        out = xp[:, :H, :W] * kernel[0, 0, 0]
        for i in range(k):
            for j in range(k):
                if i or j:
                    out = out + xp[:, i:i + H, j:j + W] * kernel[i, j, 0]
        return out + bias


def instance_norm(x: jax.Array, eps: float = 1e-5) -> jax.Array:
    """InstanceNorm2d(affine=False, no running stats): per sample and channel over H, W, biased variance."""
    xf = x.astype(jnp.float32)
    mean = jnp.mean(xf, axis=(1, 2), keepdims=True)
    var = jnp.mean(jnp.square(xf - mean), axis=(1, 2), keepdims=True)
    return ((xf - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


def norm_layer(kind: str, name: str, dtype: Any):
    # batch norm params live directly under ``name`` (torch ``bn1.weight`` -> ``bn1/scale``)
    if kind == "batch":
        return nn.BatchNorm(use_running_average=True, epsilon=1e-5, dtype=dtype, param_dtype=jnp.float32,
                            name=name)
    return instance_norm if kind == "instance" else (lambda x: x)


class ResidualBlock(nn.Module):
    """conv3x3(stride) -> norm -> ReLU -> conv3x3 -> norm -> ReLU; out = ReLU(shortcut + y).

    The shortcut is ``downsample.0`` (1x1 conv with stride) + norm ``{prefix}3`` when ``shortcut``; torch
    registers that norm twice (``{prefix}3`` and ``downsample.1``), Flax once as ``{prefix}3``."""

    planes: int
    stride: int = 1
    norm: str = "batch"
    prefix: str = "bn"
    shortcut: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        p, dt = self.prefix, self.dtype
        y = conv(self.planes, 3, self.stride, name="conv1", dtype=dt)(x)
        y = nn.relu(norm_layer(self.norm, f"{p}1", dt)(y))
        y = conv(self.planes, 3, name="conv2", dtype=dt)(y)
        y = nn.relu(norm_layer(self.norm, f"{p}2", dt)(y))
        if self.shortcut:
            x = conv(self.planes, 1, self.stride, pad=0, name="downsample_0", dtype=dt)(x)
            x = norm_layer(self.norm, f"{p}3", dt)(x)
        return nn.relu(x + y)


class BottleneckBlock(nn.Module):
    """RAFT v1 small: 1x1 (planes/4) -> 3x3(stride) -> 1x1 (planes), each norm + ReLU; ReLU(shortcut + y)."""

    planes: int
    stride: int = 1
    norm: str = "instance"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        q, dt = self.planes // 4, self.dtype
        y = nn.relu(norm_layer(self.norm, "norm1", dt)(conv(q, 1, pad=0, name="conv1", dtype=dt)(x)))
        y = nn.relu(norm_layer(self.norm, "norm2", dt)(conv(q, 3, self.stride, name="conv2", dtype=dt)(y)))
        y = nn.relu(norm_layer(self.norm, "norm3", dt)(conv(self.planes, 1, pad=0, name="conv3", dtype=dt)(y)))
        if self.stride != 1:
            x = conv(self.planes, 1, self.stride, pad=0, name="downsample_0", dtype=dt)(x)
            x = norm_layer(self.norm, "norm4", dt)(x)
        return nn.relu(x + y)
