"""SAM2's prompt encoder, as the video predictor uses it with mask prompts and no points.

Without points SAM2 still passes one point at (0, 0) with label -1 and pads one more label -1 point; both
embed to `not_a_point_embed`, so the sparse prompt is always two copies of it. Dense prompt: the mask
downscaling stack (2x2 s2 conv, LayerNorm2d, GELU, 2x2 s2 conv, LayerNorm2d, GELU, 1x1 conv) of a
(4h, 4w) mask, or the learned `no_mask_embed` broadcast. The image positional encoding is the random
Fourier one (`positional_encoding_gaussian_matrix`, 2 x embed_dim/2).
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax.numpy as jnp

from monst3r_jax.sam2.layers import HIGHEST, conv, gelu, layer_norm


class PromptEncoder(nn.Module):
    """embed_dim = hidden_dim; mask_in_chans = 16 (fixed in SAM2)."""

    embed_dim: int
    mask_in_chans: int = 16

    def setup(self):
        e = self.embed_dim
        normal = nn.initializers.normal(1.0)
        self.positional_encoding_gaussian_matrix = self.param("positional_encoding_gaussian_matrix", normal,
                                                              (2, e // 2))
        # the four point-label embeddings exist in the checkpoint; mask prompts never use them
        self.point_embeddings = [self.param(f"point_embeddings_{i}", normal, (1, e)) for i in range(4)]
        self.not_a_point_embed = self.param("not_a_point_embed", normal, (1, e))
        self.no_mask_embed = self.param("no_mask_embed", normal, (1, e))
        c = self.mask_in_chans
        self.mask_downscaling_0 = conv(c // 4, 2, "mask_downscaling_0", stride=2)
        self.mask_downscaling_1 = layer_norm("mask_downscaling_1", 1e-6)
        self.mask_downscaling_3 = conv(c, 2, "mask_downscaling_3", stride=2)
        self.mask_downscaling_4 = layer_norm("mask_downscaling_4", 1e-6)
        self.mask_downscaling_6 = conv(e, 1, "mask_downscaling_6")

    def dense_pe(self, h: int, w: int):
        """(h, w, embed_dim) random-Fourier encoding of the pixel centres ([sin, cos])."""
        y = (jnp.arange(h, dtype=jnp.float32) + 0.5) / h
        x = (jnp.arange(w, dtype=jnp.float32) + 0.5) / w
        coords = jnp.stack(jnp.broadcast_arrays(x[None, :], y[:, None]), axis=-1)
        coords = 2.0 * coords - 1.0
        proj = jnp.einsum("hwc,cd->hwd", coords, self.positional_encoding_gaussian_matrix, precision=HIGHEST)
        proj = 2.0 * math.pi * proj
        return jnp.concatenate([jnp.sin(proj), jnp.cos(proj)], axis=-1)

    def sparse_no_points(self, batch: int):
        """(B, 2, embed_dim): the label -1 point and the pad point."""
        return jnp.broadcast_to(self.not_a_point_embed[None], (batch, 2, self.embed_dim))

    def dense_no_mask(self, batch: int, h: int, w: int):
        """(B, h, w, embed_dim) learned no-mask embedding."""
        return jnp.broadcast_to(self.no_mask_embed.reshape(1, 1, 1, -1), (batch, h, w, self.embed_dim))

    def dense_from_mask(self, mask):
        """mask (B, 4h, 4w, 1) float -> (B, h, w, embed_dim)."""
        x = gelu(self.mask_downscaling_1(self.mask_downscaling_0(mask)))
        x = gelu(self.mask_downscaling_4(self.mask_downscaling_3(x)))
        return self.mask_downscaling_6(x)

    def __call__(self, mask):
        """Init entry: touches every parameter. mask (B, 4h, 4w, 1)."""
        b, hh, ww, _ = mask.shape
        d = self.dense_from_mask(mask) + self.dense_no_mask(b, hh // 4, ww // 4)
        s = self.sparse_no_points(b) + sum(self.point_embeddings)[None]
        return s, d + self.dense_pe(hh // 4, ww // 4)
