"""Padding to a multiple of 8 and the 1/8 -> full-resolution upsampling of RAFT / SEA-RAFT (README §2.2, §2.8).

All arrays NHWC: images (B, H, W, 3), low-resolution fields (B, h, w, C), masks (B, h, w, 576) in the
official channel order ``k*64 + i*8 + j`` (k = 3x3 neighbour row-major, (i, j) = sub-pixel row, column).
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp

__all__ = ["sintel_pad", "pad_sintel", "unpad", "convex_upsample", "bilinear_upsample8"]


def sintel_pad(H: int, W: int) -> tuple[int, int, int, int]:
    """InputPadder(mode='sintel') amounts (left, right, top, bottom): up to the next multiple of 8, the odd
    pixel to the right / bottom."""
    ph = ((H // 8 + 1) * 8 - H) % 8
    pw = ((W // 8 + 1) * 8 - W) % 8
    return pw // 2, pw - pw // 2, ph // 2, ph - ph // 2


def pad_sintel(x: jax.Array, pad: tuple[int, int, int, int]) -> jax.Array:
    """Replicate (edge) padding of (B, H, W, C) by (left, right, top, bottom)."""
    l, r, t, b = pad
    if not any(pad):
        return x
    return jnp.pad(x, ((0, 0), (t, b), (l, r), (0, 0)), mode="edge")


def unpad(x: jax.Array, pad: tuple[int, int, int, int]) -> jax.Array:
    """Crop what :func:`pad_sintel` added; x (..., H, W, C)."""
    l, r, t, b = pad
    H, W = x.shape[-3], x.shape[-2]
    return x[..., t:H - b, l:W - r, :]


def convex_upsample(field: jax.Array, mask: jax.Array, scale: float = 8.0) -> jax.Array:
    """(B, h, w, C) field, (B, h, w, 576) logits -> (B, 8h, 8w, C).

    Each full-resolution pixel (8y+i, 8x+j) is the softmax(over the 9 neighbours)-weighted mean of the 3x3
    neighbourhood of ``scale * field`` around (y, x), zero-padded at the grid border."""
    B, h, w, C = field.shape
    m = jax.nn.softmax(mask.astype(jnp.float32).reshape(B, h, w, 9, 8, 8), axis=3)
    f = jnp.pad(scale * field.astype(jnp.float32), ((0, 0), (1, 1), (1, 1), (0, 0)))
    nb = jnp.stack([f[:, ky:ky + h, kx:kx + w] for ky in range(3) for kx in range(3)], axis=3)  # (B,h,w,9,C)
    up = jnp.sum(m[..., None] * nb[:, :, :, :, None, None, :], axis=3)  # (B, h, w, 8, 8, C)
    return up.transpose(0, 1, 3, 2, 4, 5).reshape(B, 8 * h, 8 * w, C)


def bilinear_upsample8(field: jax.Array) -> jax.Array:
    """RAFT v1 small: ``8 * interpolate(field, size=(8h, 8w), mode='bilinear', align_corners=True)``."""
    B, h, w, C = field.shape
    f = field.astype(jnp.float32)

    def weights(n: int) -> jax.Array:  # (8n, n): output i samples input i*(n-1)/(8n-1)
        src = jnp.arange(8 * n, dtype=jnp.float32) * ((n - 1) / max(8 * n - 1, 1))
        return jnp.maximum(0.0, 1.0 - jnp.abs(jnp.arange(n, dtype=jnp.float32) - src[:, None]))

    hi = jax.lax.Precision.HIGHEST
    out = jnp.einsum("Yy,byxc->bYxc", weights(h), f, precision=hi)
    out = jnp.einsum("Xx,bYxc->bYXc", weights(w), out, precision=hi)
    return 8.0 * out


def check_pair(image1, image2, iters: int, min_iters: int = 0) -> tuple[int, int, int]:
    """Validate a batch of image pairs before tracing; returns (B, H, W). Raises a one-line ValueError."""
    s1, s2 = tuple(getattr(image1, "shape", ())), tuple(getattr(image2, "shape", ()))
    if len(s1) != 4 or s1[-1] != 3:
        raise ValueError(f"flow net: image1 must be (B, H, W, 3) RGB in [0, 255], got shape {s1}")
    if s1 != s2:
        raise ValueError(f"flow net: image1 and image2 must have the same shape, got {s1} and {s2}")
    if not isinstance(iters, numbers.Integral) or isinstance(iters, bool) or iters < min_iters:
        raise ValueError(f"flow net: iters must be an int >= {min_iters}, got {iters!r}")
    B, H, W, _ = s1
    l, r, t, b = sintel_pad(H, W)
    if min(H + t + b, W + l + r) < 128:
        raise ValueError(f"flow net: images of {H}x{W} (padded {H + t + b}x{W + l + r}) are too small: both "
                         "sides must be >= 128 px after padding to a multiple of 8")
    return B, H, W
