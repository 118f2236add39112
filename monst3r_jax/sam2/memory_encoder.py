"""SAM2's memory encoder: mask downsampler + projected pixel feature, fused by CXBlocks, projected to
mem_dim, with the 2-D sine position encoding of the result.

Shapes (NHWC): pix_feat (B, h, w, C) (the un-fused stride-16 image feature), mask (B, 16h, 16w, 1) already
scaled to logits (the caller applies sigmoid or binarisation and x20 - 10) -> features (B, h, w, mem_dim),
pos (h, w, mem_dim).
"""

from __future__ import annotations

import math

import flax.linen as nn

from monst3r_jax.sam2.layers import conv, dense, gelu, layer_norm
from monst3r_jax.sam2.neck import sine_position_encoding


class MaskDownSampler(nn.Module):
    """log(total_stride)/log(stride) x (conv k s p, LayerNorm2d, GELU) with channels x stride^2 each,
    then a 1x1 conv to embed_dim. Torch indices: conv 3i, norm 3i+1, final conv 3n."""

    embed_dim: int
    kernel_size: int = 3
    stride: int = 2
    padding: int = 1
    total_stride: int = 16

    @nn.compact
    def __call__(self, x):
        n = int(round(math.log(self.total_stride) / math.log(self.stride)))
        c = 1
        for i in range(n):
            c *= self.stride * self.stride
            x = conv(c, self.kernel_size, f"encoder_{3 * i}", stride=self.stride, pad=self.padding)(x)
            x = gelu(layer_norm(f"encoder_{3 * i + 1}", 1e-6)(x))
        return conv(self.embed_dim, 1, f"encoder_{3 * n}")(x)


class CXBlock(nn.Module):
    """ConvNeXt block: depthwise k x k, LayerNorm2d (1e-6), 1x1 MLP x4 GELU, layer scale `gamma`, residual."""

    dim: int
    kernel_size: int = 7
    padding: int = 3
    layer_scale_init_value: float = 1e-6

    @nn.compact
    def __call__(self, x):
        y = conv(self.dim, self.kernel_size, "dwconv", pad=self.padding, groups=self.dim)(x)
        y = layer_norm("norm", 1e-6)(y)
        y = dense(self.dim, "pwconv2")(gelu(dense(4 * self.dim, "pwconv1")(y)))
        gamma = self.param("gamma", nn.initializers.constant(self.layer_scale_init_value), (self.dim,))
        return x + gamma * y


class MemoryEncoder(nn.Module):
    """Fields follow `SAM2Config.memory_encoder` (out_dim, in_dim, num_pos_feats, mask_downsampler, fuser)."""

    out_dim: int
    in_dim: int
    num_pos_feats: int
    temperature: float = 1e4
    ds_kernel_size: int = 3
    ds_stride: int = 2
    ds_padding: int = 1
    ds_total_stride: int = 16
    fuser_kernel_size: int = 7
    fuser_padding: int = 3
    fuser_layer_scale: float = 1e-6
    fuser_num_layers: int = 2

    @nn.compact
    def __call__(self, pix_feat, mask):
        m = MaskDownSampler(self.in_dim, self.ds_kernel_size, self.ds_stride, self.ds_padding,
                            self.ds_total_stride, name="mask_downsampler")(mask)
        x = conv(self.in_dim, 1, "pix_feat_proj")(pix_feat) + m
        for i in range(self.fuser_num_layers):
            x = CXBlock(self.in_dim, self.fuser_kernel_size, self.fuser_padding, self.fuser_layer_scale,
                        name=f"fuser_layers_{i}")(x)
        x = conv(self.out_dim, 1, "out_proj")(x)
        pos = sine_position_encoding(x.shape[1], x.shape[2], self.num_pos_feats, self.temperature)
        return x, pos
