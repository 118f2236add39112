"""SAM2's memory attention: pre-LN layers of RoPE self-attention, RoPE cross-attention to the memory bank
(keys repeat the query grid's RoPE table once per memory frame; the trailing object-pointer tokens are not
rotated) and a ReLU FFN, then a final LayerNorm. The input gets `+ 0.1 * curr_pos`.

Shapes (batch-first): curr (B, L, C) with L = h*w (a square grid), curr_pos (B, L, C), memory (B, Lm, Cm),
memory_pos (B, Lm, Cm) with Lm = frames * L + num_obj_ptr_tokens; key_mask (Lm,) bool marks real memory
tokens (padded slots of a fixed-size bank are False).
"""

from __future__ import annotations

import flax.linen as nn
import jax

from monst3r_jax.sam2.layers import Attention, dense, layer_norm


class MemoryAttentionLayer(nn.Module):
    d_model: int
    dim_feedforward: int
    num_heads: int = 1
    rope_theta: float = 1e4
    pos_enc_at_attn: bool = False
    pos_enc_at_cross_attn_keys: bool = True
    pos_enc_at_cross_attn_queries: bool = False

    @nn.compact
    def __call__(self, tgt, memory, pos, query_pos, rope_hw, num_k_exclude_rope=0, key_mask=None):
        d = self.d_model
        t2 = layer_norm("norm1")(tgt)
        q = t2 + query_pos if self.pos_enc_at_attn else t2
        tgt = tgt + Attention(d, self.num_heads, rope_theta=self.rope_theta, name="self_attn")(
            q, q, t2, rope_hw=rope_hw)
        t2 = layer_norm("norm2")(tgt)
        q = t2 + query_pos if self.pos_enc_at_cross_attn_queries else t2
        k = memory + pos if self.pos_enc_at_cross_attn_keys else memory
        tgt = tgt + Attention(d, self.num_heads, rope_theta=self.rope_theta, rope_k_repeat=True,
                              name="cross_attn_image")(q, k, memory, rope_hw=rope_hw,
                                                       num_k_exclude_rope=num_k_exclude_rope, key_mask=key_mask)
        t2 = layer_norm("norm3")(tgt)
        t2 = dense(d, "linear2")(jax.nn.relu(dense(self.dim_feedforward, "linear1")(t2)))
        return tgt + t2


class MemoryAttention(nn.Module):
    """Fields follow `SAM2Config.memory_attention` (the two RoPE attentions share heads and theta here,
    as in every SAM2.1 config)."""

    d_model: int
    num_layers: int
    dim_feedforward: int
    num_heads: int = 1
    rope_theta: float = 1e4
    pos_enc_at_input: bool = True
    pos_enc_at_attn: bool = False
    pos_enc_at_cross_attn_keys: bool = True
    pos_enc_at_cross_attn_queries: bool = False

    @nn.compact
    def __call__(self, curr, curr_pos, memory, memory_pos, rope_hw, num_obj_ptr_tokens: int = 0,
                 key_mask=None):
        x = curr + 0.1 * curr_pos if self.pos_enc_at_input else curr
        for i in range(self.num_layers):
            x = MemoryAttentionLayer(self.d_model, self.dim_feedforward, self.num_heads, self.rope_theta,
                                     self.pos_enc_at_attn, self.pos_enc_at_cross_attn_keys,
                                     self.pos_enc_at_cross_attn_queries, name=f"layers_{i}")(
                x, memory, memory_pos, curr_pos, rope_hw, num_obj_ptr_tokens, key_mask)
        return layer_norm("norm")(x)
