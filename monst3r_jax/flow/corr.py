"""All-pairs correlation pyramid and its windowed lookup (RAFT / SEA-RAFT; ../shared/fixtures/flow/README.md §2.5).

Shapes (B pairs, 1/8 grid h x w, P = h*w source pixels, C feature channels)::

    fmap1, fmap2          (B, h, w, C)
    pyramid[k]            (B, P, h_k, w_k)    h_k = floor(h / 2^k): one target map per source pixel
    coords                (B, h, w, 2)        (x, y) on the level-0 grid
    lookup(...)           (B, h, w, L*(2r+1)^2), channel = level*(2r+1)^2 + a*(2r+1) + b, sampling
                          (x/2^k + d_a, y/2^k + d_b): x-offset slow, y-offset fast (the official order)

The pyramid is built once per pair; each lookup gathers the 2r+2 target rows a window touches and blends
them with the window's shared fractional weights, which is exactly ``grid_sample(align_corners=True,
padding_mode='zeros')`` at pixel units (a tap outside the map contributes 0). Nothing of the size of the
volume is materialised per iteration (the largest temporary is (B, P, 2r+1, w_k)).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["coords_grid", "avg_pool2", "correlation", "corr_pyramid_pooled", "corr_pyramid_halved", "lookup",
           "lookup_level"]

_HI = jax.lax.Precision.HIGHEST


def coords_grid(h: int, w: int) -> jax.Array:
    """(h, w, 2) pixel-centre coordinates, [..., 0] = x (column), [..., 1] = y (row)."""
    ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    return jnp.stack([xs, ys], axis=-1)


def avg_pool2(x: jax.Array, axes: tuple[int, int]) -> jax.Array:
    """2x2 mean, stride 2, floor (odd last row/column dropped) over the two given (adjacent) axes."""
    a0, a1 = axes
    n0, n1 = x.shape[a0] // 2 * 2, x.shape[a1] // 2 * 2
    x = jax.lax.slice_in_dim(jax.lax.slice_in_dim(x, 0, n0, axis=a0), 0, n1, axis=a1)
    shape = x.shape[:a0] + (n0 // 2, 2, n1 // 2, 2) + x.shape[a1 + 1:]
    x = x.reshape(shape)
    return 0.5 * (0.5 * (x.take(0, a0 + 1).take(0, a0 + 2) + x.take(0, a0 + 1).take(1, a0 + 2))
                  + 0.5 * (x.take(1, a0 + 1).take(0, a0 + 2) + x.take(1, a0 + 1).take(1, a0 + 2)))


def correlation(fmap1: jax.Array, fmap2: jax.Array) -> jax.Array:
    """(B, h, w, C) x (B, h2, w2, C) -> (B, h*w, h2, w2): dot products / sqrt(C), float32."""
    B, h, w, C = fmap1.shape
    # 1/sqrt(C) on fmap1 (fused into the operand), not on the product: dividing the volume costs a second
    # volume-sized buffer (20 MiB per pair at 288x512); exact when C is a power of 4 (256 in the released nets)
    f1 = (fmap1.astype(jnp.float32) / jnp.sqrt(jnp.float32(C))).reshape(B, h * w, C)
    f2 = fmap2.astype(jnp.float32)
    return jnp.einsum("bpc,byxc->bpyx", f1, f2, precision=_HI)


def corr_pyramid_pooled(fmap1: jax.Array, fmap2: jax.Array, levels: int) -> list[jax.Array]:
    """RAFT v1: level k+1 = 2x2 average pooling of level k over the target axes."""
    pyr = [correlation(fmap1, fmap2)]
    for _ in range(levels - 1):
        pyr.append(avg_pool2(pyr[-1], (2, 3)))
    return pyr


def corr_pyramid_halved(fmap1: jax.Array, fmap2: jax.Array, levels: int) -> list[jax.Array]:
    """SEA-RAFT: level k = correlation of fmap1 with fmap2 halved k times (bilinear x0.5 without antialias,
    which is a 2x2 floor average)."""
    pyr = []
    f2 = fmap2.astype(jnp.float32)
    for _ in range(levels):
        pyr.append(correlation(fmap1, f2))
        f2 = avg_pool2(f2, (1, 2))
    return pyr


def _taps(pos: jax.Array, n: int, radius: int):
    """Window positions pos + d (d = -r..r) -> int index of the lower tap (B, P, K), its weight, and the
    validity of the lower / upper taps. The centre is clipped far outside the map first, where every tap is
    invalid anyway, so the integer cast cannot overflow."""
    pos = jnp.clip(pos, -radius - 2.0, n + radius + 1.0)
    p0 = jnp.floor(pos)
    frac = pos - p0
    i0 = p0.astype(jnp.int32)[..., None] + jnp.arange(-radius, radius + 1, dtype=jnp.int32)  # (B, P, K)
    return i0, frac[..., None], (i0 >= 0) & (i0 < n), (i0 + 1 >= 0) & (i0 + 1 < n)


def lookup_level(corr: jax.Array, coords: jax.Array, radius: int) -> jax.Array:
    """corr (B, P, H2, W2), coords (B, P, 2) in this level's pixels -> (B, P, (2r+1)^2), x-offset slow.

    Bilinear with zero padding: rows y0+d and y0+d+1 are gathered (whole target rows), blended with the
    shared fractional weight, then the same along x; a tap outside the map contributes 0."""
    H2, W2 = corr.shape[2:]
    yi, fy, yv0, yv1 = _taps(coords[..., 1], H2, radius)
    xi, fx, xv0, xv1 = _taps(coords[..., 0], W2, radius)

    def rows(idx, valid):  # (B, P, K) -> (B, P, K, W2)
        g = jnp.take_along_axis(corr, jnp.clip(idx, 0, H2 - 1)[..., None], axis=2)
        return jnp.where(valid[..., None], g, 0.0)

    r = (1.0 - fy[..., None]) * rows(yi, yv0) + fy[..., None] * rows(yi + 1, yv1)  # (B, P, Kb, W2)

    def cols(idx, valid):  # (B, P, Ka) -> (B, P, Kb, Ka)
        g = jnp.take_along_axis(r, jnp.clip(idx, 0, W2 - 1)[:, :, None, :], axis=3)
        return jnp.where(valid[:, :, None, :], g, 0.0)

    out = (1.0 - fx[:, :, None]) * cols(xi, xv0) + fx[:, :, None] * cols(xi + 1, xv1)  # (B, P, b, a)
    return jnp.swapaxes(out, 2, 3).reshape(out.shape[0], out.shape[1], -1)


def lookup(pyramid: list[jax.Array], coords: jax.Array, radius: int) -> jax.Array:
    """Windowed lookup of every level at ``coords`` (B, h, w, 2) -> (B, h, w, L*(2r+1)^2) float32."""
    B, h, w, _ = coords.shape
    c = coords.astype(jnp.float32).reshape(B, h * w, 2)
    outs = [lookup_level(corr, c / (2 ** k), radius) for k, corr in enumerate(pyramid)]
    return jnp.concatenate(outs, axis=-1).reshape(B, h, w, -1)
