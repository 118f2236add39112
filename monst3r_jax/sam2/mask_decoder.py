"""SAM2's mask decoder: the two-way transformer, the mask hypernetworks with the high-res skip path
(conv_s0 / conv_s1), the IoU head, the object-score head, multimask selection and the dynamic multimask
via stability.

Shapes (NHWC): image embedding (B, h, w, C), image_pe (h, w, C), sparse (B, n, C), dense (B, h, w, C),
high-res features s0 (B, 4h, 4w, C/8) and s1 (B, 2h, 2w, C/4). Masks come out at (B, M, 4h, 4w).
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from monst3r_jax.sam2.layers import HIGHEST, MLP, Attention, ConvTransposeK, conv, gelu, layer_norm


class TwoWayAttentionBlock(nn.Module):
    """Token self-attn, token->image cross-attn, MLP, image->token cross-attn; post-norms (norm1..4)."""

    dim: int
    num_heads: int
    mlp_dim: int
    downsample: int
    skip_first_layer_pe: bool

    @nn.compact
    def __call__(self, queries, keys, query_pe, key_pe):
        d, nh, ds = self.dim, self.num_heads, self.downsample
        if self.skip_first_layer_pe:
            queries = Attention(d, nh, name="self_attn")(queries, queries, queries)
        else:
            q = queries + query_pe
            queries = queries + Attention(d, nh, name="self_attn")(q, q, queries)
        queries = layer_norm("norm1")(queries)
        q, k = queries + query_pe, keys + key_pe
        queries = layer_norm("norm2")(queries + Attention(d, nh, ds, name="cross_attn_token_to_image")(q, k, keys))
        mlp = MLP(self.mlp_dim, d, 2, name="mlp")
        queries = layer_norm("norm3")(queries + mlp(queries))
        q, k = queries + query_pe, keys + key_pe
        keys = layer_norm("norm4")(keys + Attention(d, nh, ds, name="cross_attn_image_to_token")(k, q, queries))
        return queries, keys


class TwoWayTransformer(nn.Module):
    depth: int
    dim: int
    num_heads: int
    mlp_dim: int
    downsample: int = 2

    @nn.compact
    def __call__(self, image, image_pe, tokens):
        """image (B, hw, C), image_pe (B, hw, C), tokens (B, n, C) -> (tokens, image) after the blocks."""
        queries, keys = tokens, image
        for i in range(self.depth):
            queries, keys = TwoWayAttentionBlock(self.dim, self.num_heads, self.mlp_dim, self.downsample, i == 0,
                                                 name=f"layers_{i}")(queries, keys, tokens, image_pe)
        q, k = queries + tokens, keys + image_pe
        attn = Attention(self.dim, self.num_heads, self.downsample, name="final_attn_token_to_image")
        queries = layer_norm("norm_final_attn")(queries + attn(q, k, keys))
        return queries, keys


def stability_scores(logits, delta: float):
    """area(logits > delta) / area(logits > -delta) over the last two axes (1 where the union is empty)."""
    inter = jnp.sum(logits > delta, axis=(-2, -1)).astype(jnp.float32)
    union = jnp.sum(logits > -delta, axis=(-2, -1)).astype(jnp.float32)
    return jnp.where(union > 0, inter / jnp.maximum(union, 1.0), 1.0)


class MaskDecoder(nn.Module):
    """Field names follow `SAM2Config.sam_heads` plus the transformer width `dim`."""

    dim: int
    num_multimask_outputs: int = 3
    transformer_depth: int = 2
    transformer_mlp_dim: int = 2048
    transformer_num_heads: int = 8
    attention_downsample_rate: int = 2
    iou_head_depth: int = 3
    iou_head_hidden_dim: int = 256
    dynamic_multimask_via_stability: bool = True
    stability_delta: float = 0.05
    stability_thresh: float = 0.98

    def setup(self):
        d, m = self.dim, self.num_multimask_outputs + 1
        normal = nn.initializers.normal(1.0)
        self.iou_token = self.param("iou_token", normal, (1, d))
        self.mask_tokens = self.param("mask_tokens", normal, (m, d))
        self.obj_score_token = self.param("obj_score_token", normal, (1, d))
        self.transformer = TwoWayTransformer(self.transformer_depth, d, self.transformer_num_heads,
                                             self.transformer_mlp_dim, self.attention_downsample_rate)
        self.output_upscaling_0 = ConvTransposeK(d // 4, 2)
        self.output_upscaling_1 = layer_norm("output_upscaling_1", 1e-6)
        self.output_upscaling_3 = ConvTransposeK(d // 8, 2)
        self.conv_s0 = conv(d // 8, 1, "conv_s0")
        self.conv_s1 = conv(d // 4, 1, "conv_s1")
        self.output_hypernetworks_mlps = [MLP(d, d // 8, 3)
                                          for i in range(m)]
        self.iou_prediction_head = MLP(self.iou_head_hidden_dim, m, self.iou_head_depth, sigmoid_output=True)
        self.pred_obj_score_head = MLP(d, 1, 3)

    def project_high_res(self, fpn0, fpn1):
        """Levels 0/1 of the FPN (B, 4h, 4w, C), (B, 2h, 2w, C) -> (s0, s1), done once per frame."""
        return self.conv_s0(fpn0), self.conv_s1(fpn1)

    def predict_masks(self, image, image_pe, sparse, dense, high_res):
        """All 1 + num_multimask masks: (masks (B, M, 4h, 4w), iou (B, M), mask tokens (B, M, C), score (B, 1))."""
        b, h, w, c = image.shape
        m = self.num_multimask_outputs + 1
        out_tokens = jnp.concatenate([self.obj_score_token, self.iou_token, self.mask_tokens], axis=0)
        tokens = jnp.concatenate([jnp.broadcast_to(out_tokens[None], (b, m + 2, c)), sparse], axis=1)
        src = (image + dense).reshape(b, h * w, c)
        pos = jnp.broadcast_to(image_pe.reshape(1, h * w, c), (b, h * w, c))
        hs, src = self.transformer(src, pos, tokens)
        mask_tokens_out = hs[:, 2:2 + m]
        src = src.reshape(b, h, w, c)
        s0, s1 = high_res
        up = gelu(self.output_upscaling_1(self.output_upscaling_0(src) + s1))
        up = gelu(self.output_upscaling_3(up) + s0)
        hyper = jnp.stack([mlp(mask_tokens_out[:, i]) for i, mlp in enumerate(self.output_hypernetworks_mlps)],
                          axis=1)
        masks = jnp.einsum("bmc,bhwc->bmhw", hyper, up, precision=HIGHEST)
        iou = self.iou_prediction_head(hs[:, 1])
        score = self.pred_obj_score_head(hs[:, 0])
        return masks, iou, mask_tokens_out, score

    def __call__(self, image, image_pe, sparse, dense, high_res, multimask_output: bool):
        """multimask on: the 3 multimask outputs and their tokens; off: one mask (the single-mask output,
        or the best multimask one when the single mask is unstable) and token 0."""
        masks, iou, tokens, score = self.predict_masks(image, image_pe, sparse, dense, high_res)
        if multimask_output:
            return masks[:, 1:], iou[:, 1:], tokens[:, 1:], score
        if self.dynamic_multimask_via_stability:
            best = jnp.argmax(iou[:, 1:], axis=-1) + 1
            multi_m = jnp.take_along_axis(masks, best[:, None, None, None], axis=1)
            multi_i = jnp.take_along_axis(iou, best[:, None], axis=1)
            stable = stability_scores(masks[:, 0], self.stability_delta) >= self.stability_thresh
            out_m = jnp.where(stable[:, None, None, None], masks[:, :1], multi_m)
            out_i = jnp.where(stable[:, None], iou[:, :1], multi_i)
            return out_m, out_i, tokens[:, :1], score
        return masks[:, :1], iou[:, :1], tokens[:, :1], score


def select_best(masks, iou, tokens):
    """Multimask -> best by predicted IoU: (B, M, ...) -> masks (B, 1, H, W), token (B, C)."""
    best = jnp.argmax(iou, axis=-1)
    m = jnp.take_along_axis(masks, best[:, None, None, None], axis=1)
    t = jnp.take_along_axis(tokens, best[:, None, None], axis=1)[:, 0]
    return m, t


__all__ = ["MaskDecoder", "TwoWayTransformer", "select_best", "stability_scores"]
