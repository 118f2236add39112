"""`SAM2(cfg)`: the SAM2.1 video model's modules and top-level parameters, with one method per step of the
video predictor (call them with ``model.apply(variables, ..., method=...)``; `predictor.py` strings them
together as pure functions).

Layout: NHWC; S = cfg.image_size, h = w = S/16 (the stride-16 grid), C = hidden_dim, Cm = mem_dim.
Logit maps are (B, H, W) (one object). Numerics follow SAM2Base: mask-as-output logits +-10, -1024 for a
missing object, the object pointer gated by `no_obj_ptr`, `no_obj_embed_spatial` added to the memory of an
absent object.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.sam2.config import SAM2Config
from monst3r_jax.sam2.image_encoder import ImageEncoder
from monst3r_jax.sam2.layers import MLP, conv, dense
from monst3r_jax.sam2.mask_decoder import MaskDecoder, select_best
from monst3r_jax.sam2.memory_attention import MemoryAttention
from monst3r_jax.sam2.memory_encoder import MemoryEncoder
from monst3r_jax.sam2.prompt_encoder import PromptEncoder
from monst3r_jax.sam2.resize import resize_bilinear

__all__ = ["NO_OBJ_SCORE", "SAM2", "check_supported", "init_args", "sine_1d"]

NO_OBJ_SCORE = -1024.0
_MASK_SCALE, _MASK_BIAS = 20.0, -10.0  # mask-as-output logits (SAM2Base._use_mask_as_output)


def sine_1d(pos, dim: int, temperature: float = 1e4):
    """SAM2's get_1d_sine_pe: pos (n,) -> (n, dim) = [sin(pos/f_j) for all j, cos(...)], f_j =
    temperature^(2 (j//2) / (dim/2)), j < dim/2 (no 2 pi)."""
    half = dim // 2
    j = np.arange(half, dtype=np.float32)
    f = jnp.asarray((temperature ** (2 * (j // 2) / half)).astype(np.float32))
    e = pos[:, None].astype(jnp.float32) / f
    return jnp.concatenate([jnp.sin(e), jnp.cos(e)], axis=-1)


# SAM2Base options this port implements only at the SAM2.1 / MonST3R values
_SUPPORTED = {"use_mask_input_as_output_without_sam": True, "no_obj_embed_spatial": True,
              "use_high_res_features_in_sam": True, "iou_prediction_use_sigmoid": True, "use_obj_ptrs_in_encoder": True,
              "add_tpos_enc_to_obj_ptrs": True, "proj_tpos_enc_in_obj_ptrs": True,
              "use_signed_tpos_enc_to_obj_ptrs": True, "only_obj_ptrs_in_the_past_for_eval": True,
              "pred_obj_scores": True, "pred_obj_scores_mlp": True, "fixed_no_obj_ptr": True,
              "use_multimask_token_for_obj_ptr": True, "use_mlp_for_obj_ptr_proj": True, "soft_no_obj_ptr": False,
              "max_cond_frames_in_attn": -1, "memory_temporal_stride_for_eval": 1,
              "non_overlap_masks_for_mem_enc": False, "non_overlap_masks": False,
              "binarize_mask_from_pts_for_mem_enc": True, "multimask_min_pt_num": 0, "multimask_max_pt_num": 1}


def check_supported(cfg: SAM2Config) -> None:
    """Raise ValueError (one line) for a SAM2Base option this port does not implement."""
    for name, want in _SUPPORTED.items():
        if getattr(cfg, name) != want:
            raise ValueError(f"SAM2Config.{name}={getattr(cfg, name)!r} is not supported (only {want!r})")
    if cfg.hidden_dim % cfg.mem_dim:
        raise ValueError(f"SAM2Config: hidden_dim {cfg.hidden_dim} is not a multiple of mem_dim {cfg.mem_dim}")


class SAM2(nn.Module):
    cfg: SAM2Config

    def setup(self):
        check_supported(self.cfg)
        cfg, c, cm = self.cfg, self.cfg.hidden_dim, self.cfg.mem_dim
        normal = nn.initializers.normal(0.02)
        self.image_encoder = ImageEncoder(cfg)
        h, ma, me = cfg.sam_heads, cfg.memory_attention, cfg.memory_encoder
        self.sam_prompt_encoder = PromptEncoder(c, h.mask_in_chans)
        self.sam_mask_decoder = MaskDecoder(
            c, h.num_multimask_outputs, h.transformer_depth, h.transformer_mlp_dim, h.transformer_num_heads,
            h.attention_downsample_rate, h.iou_head_depth, h.iou_head_hidden_dim, h.dynamic_multimask_via_stability,
            h.dynamic_multimask_stability_delta, h.dynamic_multimask_stability_thresh)
        sa = ma.self_attention
        self.memory_attention = MemoryAttention(
            ma.d_model, ma.num_layers, ma.dim_feedforward, sa.num_heads, sa.rope_theta, ma.pos_enc_at_input,
            ma.pos_enc_at_attn, ma.pos_enc_at_cross_attn_keys, ma.pos_enc_at_cross_attn_queries)
        ds, fu = me.mask_downsampler, me.fuser
        self.memory_encoder = MemoryEncoder(
            me.out_dim, me.in_dim, me.num_pos_feats, me.temperature, ds.kernel_size, ds.stride, ds.padding,
            ds.total_stride, fu.kernel_size, fu.padding, fu.layer_scale_init_value, fu.num_layers)
        self.maskmem_tpos_enc = self.param("maskmem_tpos_enc", normal, (cfg.num_maskmem, 1, 1, cm))
        self.no_mem_embed = self.param("no_mem_embed", normal, (1, 1, c))
        self.no_mem_pos_enc = self.param("no_mem_pos_enc", normal, (1, 1, c))
        self.no_obj_ptr = self.param("no_obj_ptr", normal, (1, c))
        self.no_obj_embed_spatial = self.param("no_obj_embed_spatial", normal, (1, cm))
        self.mask_downsample = conv(1, 4, "mask_downsample", stride=4)
        self.obj_ptr_proj = MLP(c, c, 3)
        self.obj_ptr_tpos_proj = dense(cm, "obj_ptr_tpos_proj")

    # -- per-frame image features ------------------------------------------------------------------
    def forward_image(self, images) -> dict[str, Any]:
        """images (B, S, S, 3) normalised -> {"pix_feat": (B, h, w, C) un-fused stride-16 feature,
        "pos": (h, w, C) its sine encoding, "high_res": ((B, 4h, 4w, C/8), (B, 2h, 2w, C/4))}, float32.
        The encoder computes in cfg.dtype (params float32); the heads always in float32."""
        out = self.image_encoder(images)
        f32 = functools.partial(jax.tree.map, lambda a: a.astype(jnp.float32))
        fpn, pos = f32(out["backbone_fpn"]), f32(out["vision_pos_enc"])
        s0, s1 = self.sam_mask_decoder.project_high_res(fpn[0], fpn[1])
        p = pos[-1]
        return {"pix_feat": fpn[-1], "pos": p[0] if p.ndim == 4 else p, "high_res": (s0, s1)}

    # -- SAM heads ---------------------------------------------------------------------------------
    def sam_heads(self, pix_feat, high_res, mask_prompt=None, multimask_output: bool = False):
        """SAM2Base._forward_sam_heads without points. mask_prompt (B, 4h, 4w, 1) or None.
        Returns (low (B, 4h, 4w) of the chosen mask, -1024 where no object; obj_ptr (B, C); score (B, 1))."""
        b, h, w, _ = pix_feat.shape
        pe = self.sam_prompt_encoder
        sparse = pe.sparse_no_points(b)
        dense_pr = pe.dense_no_mask(b, h, w) if mask_prompt is None else pe.dense_from_mask(mask_prompt)
        masks, iou, tokens, score = self.sam_mask_decoder(pix_feat, pe.dense_pe(h, w), sparse, dense_pr, high_res,
                                                          multimask_output)
        appearing = score > 0  # (B, 1)
        masks = jnp.where(appearing[:, :, None, None], masks, NO_OBJ_SCORE)
        if multimask_output:
            low, token = select_best(masks, iou, tokens)
        else:
            low, token = masks, tokens[:, 0]
        ptr = self._gate_ptr(self.obj_ptr_proj(token), appearing)
        return low[:, 0], ptr, score

    def _gate_ptr(self, ptr, appearing):
        lam = appearing.astype(jnp.float32)
        return lam * ptr + (1.0 - lam) * self.no_obj_ptr

    def cond_frame(self, pix_feat, high_res, mask):
        """A mask-prompted (conditioning) frame, SAM2Base._use_mask_as_output: mask (B, S, S) in {0, 1}.
        Returns (low (B, S/4, S/4) antialiased +-10 logits, obj_ptr (B, C), score (B, 1) = +-10)."""
        s = mask.shape[-1]
        high = mask * _MASK_SCALE + _MASK_BIAS
        low = resize_bilinear(high, (s // 4, s // 4), axes=(1, 2), antialias=True)
        prompt = self.mask_downsample(mask[..., None])
        _, ptr, _ = self.sam_heads(pix_feat, high_res, prompt, multimask_output=False)
        appearing = jnp.any(mask.reshape(mask.shape[0], -1) > 0, axis=1)[:, None]
        score = jnp.where(appearing, -_MASK_BIAS, _MASK_BIAS) * 1.0
        return low, self._gate_ptr(ptr, appearing), score

    def track_frame(self, pix_feat, pos, high_res, memory, memory_pos, num_obj_ptr_tokens: int = 0, key_mask=None):
        """A tracked frame: memory attention of pix_feat (B, h, w, C) to memory (B, Lm, Cm), then the SAM
        heads without prompt, multimask on. Returns (low (B, 4h, 4w), obj_ptr (B, C), score (B, 1))."""
        b, h, w, c = pix_feat.shape
        curr = pix_feat.reshape(b, h * w, c)
        curr_pos = jnp.broadcast_to(pos.reshape(1, h * w, c), (b, h * w, c))
        x = self.memory_attention(curr, curr_pos, memory, memory_pos, (h, w), num_obj_ptr_tokens, key_mask)
        multimask = self.cfg.multimask_output_in_sam and self.cfg.multimask_output_for_tracking
        return self.sam_heads(x.reshape(b, h, w, c), high_res, None, multimask)

    # -- memory ------------------------------------------------------------------------------------
    def encode_memory(self, pix_feat, low, score, binarize: bool):
        """low (B, S/4, S/4) logits -> (features (B, h, w, Cm), pos (h, w, Cm)); the mask is upsampled to
        S, binarised (prompted frames) or passed through a sigmoid, then x20 - 10."""
        s = self.cfg.image_size
        high = resize_bilinear(low, (s, s), axes=(1, 2))
        m = (high > 0).astype(jnp.float32) if binarize else jax.nn.sigmoid(high)
        m = m * self.cfg.sigmoid_scale_for_mem_enc + self.cfg.sigmoid_bias_for_mem_enc
        feats, pos = self.memory_encoder(pix_feat, m[..., None])
        absent = (score <= 0).astype(jnp.float32)[:, :, None, None]  # (B, 1, 1, 1)
        return feats + absent * self.no_obj_embed_spatial.reshape(1, 1, 1, -1), pos

    def memory_tpos(self):
        """(num_maskmem, Cm) temporal encodings; row num_maskmem-1 is for conditioning frames, row d-1 for
        the tracked frame d steps back."""
        return self.maskmem_tpos_enc.reshape(self.cfg.num_maskmem, -1)

    def ptr_pos(self, rel):
        """Object-pointer temporal encodings: rel (n,) = signed distance / (min(N, 16) - 1) -> (n, Cm)."""
        return self.obj_ptr_tpos_proj(sine_1d(rel, self.cfg.hidden_dim))

    def __call__(self, images, mask):
        """Init entry touching every parameter: images (B, S, S, 3), mask (B, S, S)."""
        f = self.forward_image(images)
        low, ptr, score = self.cond_frame(f["pix_feat"], f["high_res"], mask)
        feats, mpos = self.encode_memory(f["pix_feat"], low, score, True)
        b, h, w, cm = feats.shape
        memory = jnp.concatenate([feats.reshape(b, h * w, cm), ptr.reshape(b, -1, cm)], axis=1)
        mp = jnp.broadcast_to(mpos.reshape(1, h * w, cm) + self.memory_tpos()[-1], (b, h * w, cm))
        ptr_pos = jnp.repeat(self.ptr_pos(jnp.zeros((1,))), ptr.shape[-1] // cm, axis=0)
        memory_pos = jnp.concatenate([mp, jnp.broadcast_to(ptr_pos[None], (b,) + ptr_pos.shape)], axis=1)
        low2, ptr2, score2 = self.track_frame(f["pix_feat"], f["pos"], f["high_res"], memory, memory_pos,
                                              ptr.shape[-1] // cm)
        full = self.sam_prompt_encoder(jnp.zeros((b, 4 * h, 4 * w, 1)))
        extra = (self.no_mem_embed.sum() + self.no_mem_pos_enc.sum() + full[0].sum() + full[1].sum()) * 0.0
        return low2 + extra, ptr2, score2


def init_args(cfg: SAM2Config) -> tuple:
    """Dummy positional args for `SAM2(cfg).init(rng, *args)` (one image at cfg.image_size)."""
    s = cfg.image_size
    return (jnp.zeros((1, s, s, 3), jnp.float32), jnp.zeros((1, s, s), jnp.float32))


