"""State-dict spec of every SAM2 key outside `image_encoder.`: torch name -> (torch shape, kind, flax path).

Kinds as in `keys_encoder.KINDS`: "bias" (as is), "linear" ((out, in) -> (in, out)), "conv" (OIHW -> HWIO),
"convT" ((in, out, kh, kw) -> (kh, kw, in, out)). Flax paths start with the collection ("params", ...).
Torch `a.b.0.c` modules become flax `a/b_0/c`; embeddings and bare parameters are single flax params.
"""

from __future__ import annotations

import math

_P = ("params",)


def _lin(spec, t, f, din, dout, bias=True):
    spec[t + ".weight"] = ((dout, din), "linear", f + ("kernel",))
    if bias:
        spec[t + ".bias"] = ((dout,), "bias", f + ("bias",))


def _norm(spec, t, f, d):
    spec[t + ".weight"] = ((d,), "bias", f + ("scale",))
    spec[t + ".bias"] = ((d,), "bias", f + ("bias",))


def _conv(spec, t, f, cin, cout, k, kind="conv", groups=1):
    shape = (cin, cout, k, k) if kind == "convT" else (cout, cin // groups, k, k)
    spec[t + ".weight"] = (shape, kind, f + ("kernel",))
    spec[t + ".bias"] = ((cout,), "bias", f + ("bias",))


def _raw(spec, t, f, shape):
    spec[t] = (tuple(shape), "bias", f)


def _mlp(spec, t, f, din, hidden, dout, n):
    for i in range(n):
        _lin(spec, f"{t}.layers.{i}", f + (f"layers_{i}",), din if i == 0 else hidden, dout if i == n - 1 else hidden)


def _attn(spec, t, f, d, inner, kv_in=None):
    kv = kv_in or d
    _lin(spec, t + ".q_proj", f + ("q_proj",), d, inner)
    _lin(spec, t + ".k_proj", f + ("k_proj",), kv, inner)
    _lin(spec, t + ".v_proj", f + ("v_proj",), kv, inner)
    _lin(spec, t + ".out_proj", f + ("out_proj",), inner, d)


def _prompt_encoder(spec, cfg):
    t, f, e, c = "sam_prompt_encoder", _P + ("sam_prompt_encoder",), cfg.hidden_dim, cfg.sam_heads.mask_in_chans
    _raw(spec, t + ".pe_layer.positional_encoding_gaussian_matrix", f + ("positional_encoding_gaussian_matrix",),
         (2, e // 2))
    for i in range(4):
        _raw(spec, f"{t}.point_embeddings.{i}.weight", f + (f"point_embeddings_{i}",), (1, e))
    _raw(spec, t + ".not_a_point_embed.weight", f + ("not_a_point_embed",), (1, e))
    _raw(spec, t + ".no_mask_embed.weight", f + ("no_mask_embed",), (1, e))
    _conv(spec, t + ".mask_downscaling.0", f + ("mask_downscaling_0",), 1, c // 4, 2)
    _norm(spec, t + ".mask_downscaling.1", f + ("mask_downscaling_1",), c // 4)
    _conv(spec, t + ".mask_downscaling.3", f + ("mask_downscaling_3",), c // 4, c, 2)
    _norm(spec, t + ".mask_downscaling.4", f + ("mask_downscaling_4",), c)
    _conv(spec, t + ".mask_downscaling.6", f + ("mask_downscaling_6",), c, e, 1)


def _mask_decoder(spec, cfg):
    t, f, d, h = "sam_mask_decoder", _P + ("sam_mask_decoder",), cfg.hidden_dim, cfg.sam_heads
    m = h.num_multimask_outputs + 1
    tt, ft = t + ".transformer", f + ("transformer",)
    inner = d // h.attention_downsample_rate
    for i in range(h.transformer_depth):
        lt, lf = f"{tt}.layers.{i}", ft + (f"layers_{i}",)
        _attn(spec, lt + ".self_attn", lf + ("self_attn",), d, d)
        _attn(spec, lt + ".cross_attn_token_to_image", lf + ("cross_attn_token_to_image",), d, inner)
        _attn(spec, lt + ".cross_attn_image_to_token", lf + ("cross_attn_image_to_token",), d, inner)
        _mlp(spec, lt + ".mlp", lf + ("mlp",), d, h.transformer_mlp_dim, d, 2)
        for k in range(1, 5):
            _norm(spec, f"{lt}.norm{k}", lf + (f"norm{k}",), d)
    _attn(spec, tt + ".final_attn_token_to_image", ft + ("final_attn_token_to_image",), d, inner)
    _norm(spec, tt + ".norm_final_attn", ft + ("norm_final_attn",), d)
    _raw(spec, t + ".iou_token.weight", f + ("iou_token",), (1, d))
    _raw(spec, t + ".mask_tokens.weight", f + ("mask_tokens",), (m, d))
    _raw(spec, t + ".obj_score_token.weight", f + ("obj_score_token",), (1, d))
    _conv(spec, t + ".output_upscaling.0", f + ("output_upscaling_0",), d, d // 4, 2, kind="convT")
    _norm(spec, t + ".output_upscaling.1", f + ("output_upscaling_1",), d // 4)
    _conv(spec, t + ".output_upscaling.3", f + ("output_upscaling_3",), d // 4, d // 8, 2, kind="convT")
    _conv(spec, t + ".conv_s0", f + ("conv_s0",), d, d // 8, 1)
    _conv(spec, t + ".conv_s1", f + ("conv_s1",), d, d // 4, 1)
    for i in range(m):
        _mlp(spec, f"{t}.output_hypernetworks_mlps.{i}", f + (f"output_hypernetworks_mlps_{i}",), d, d, d // 8, 3)
    _mlp(spec, t + ".iou_prediction_head", f + ("iou_prediction_head",), d, h.iou_head_hidden_dim, m,
         h.iou_head_depth)
    _mlp(spec, t + ".pred_obj_score_head", f + ("pred_obj_score_head",), d, d, 1, 3)


def _memory_attention(spec, cfg):
    t, f, ma = "memory_attention", _P + ("memory_attention",), cfg.memory_attention
    d = ma.d_model
    for i in range(ma.num_layers):
        lt, lf = f"{t}.layers.{i}", f + (f"layers_{i}",)
        sa, ca = ma.self_attention, ma.cross_attention
        _attn(spec, lt + ".self_attn", lf + ("self_attn",), d, sa.embedding_dim // sa.downsample_rate)
        _attn(spec, lt + ".cross_attn_image", lf + ("cross_attn_image",), d, ca.embedding_dim // ca.downsample_rate,
              kv_in=ca.kv_in_dim)
        _lin(spec, lt + ".linear1", lf + ("linear1",), d, ma.dim_feedforward)
        _lin(spec, lt + ".linear2", lf + ("linear2",), ma.dim_feedforward, d)
        for k in range(1, 4):
            _norm(spec, f"{lt}.norm{k}", lf + (f"norm{k}",), d)
    _norm(spec, t + ".norm", f + ("norm",), d)


def _memory_encoder(spec, cfg):
    t, f, me = "memory_encoder", _P + ("memory_encoder",), cfg.memory_encoder
    ds = me.mask_downsampler
    n = int(round(math.log(ds.total_stride) / math.log(ds.stride)))
    c = 1
    for i in range(n):
        cin, c = c, c * ds.stride * ds.stride
        _conv(spec, f"{t}.mask_downsampler.encoder.{3 * i}", f + ("mask_downsampler", f"encoder_{3 * i}"), cin, c,
              ds.kernel_size)
        _norm(spec, f"{t}.mask_downsampler.encoder.{3 * i + 1}", f + ("mask_downsampler", f"encoder_{3 * i + 1}"), c)
    _conv(spec, f"{t}.mask_downsampler.encoder.{3 * n}", f + ("mask_downsampler", f"encoder_{3 * n}"), c,
          ds.embed_dim, 1)
    _conv(spec, t + ".pix_feat_proj", f + ("pix_feat_proj",), me.in_dim, me.in_dim, 1)
    fu = me.fuser
    for i in range(fu.num_layers):
        lt, lf = f"{t}.fuser.layers.{i}", f + (f"fuser_layers_{i}",)
        _raw(spec, lt + ".gamma", lf + ("gamma",), (fu.dim,))
        _conv(spec, lt + ".dwconv", lf + ("dwconv",), fu.dim, fu.dim, fu.kernel_size, groups=fu.dim)
        _norm(spec, lt + ".norm", lf + ("norm",), fu.dim)
        _lin(spec, lt + ".pwconv1", lf + ("pwconv1",), fu.dim, 4 * fu.dim)
        _lin(spec, lt + ".pwconv2", lf + ("pwconv2",), 4 * fu.dim, fu.dim)
    _conv(spec, t + ".out_proj", f + ("out_proj",), me.in_dim, me.out_dim, 1)


def video_spec(cfg) -> dict[str, tuple[tuple[int, ...], str, tuple[str, ...]]]:
    """Every state_dict key of SAM2 (`cfg`: a `SAM2Config`) not under `image_encoder.`."""
    spec: dict = {}
    c, cm = cfg.hidden_dim, cfg.mem_dim
    _raw(spec, "maskmem_tpos_enc", _P + ("maskmem_tpos_enc",), (cfg.num_maskmem, 1, 1, cm))
    _raw(spec, "no_mem_embed", _P + ("no_mem_embed",), (1, 1, c))
    _raw(spec, "no_mem_pos_enc", _P + ("no_mem_pos_enc",), (1, 1, c))
    _raw(spec, "no_obj_ptr", _P + ("no_obj_ptr",), (1, c))
    _raw(spec, "no_obj_embed_spatial", _P + ("no_obj_embed_spatial",), (1, cm))
    _conv(spec, "mask_downsample", _P + ("mask_downsample",), 1, 1, 4)
    _memory_attention(spec, cfg)
    _memory_encoder(spec, cfg)
    _prompt_encoder(spec, cfg)
    _mask_decoder(spec, cfg)
    _mlp(spec, "obj_ptr_proj", _P + ("obj_ptr_proj",), c, c, c, 3)
    _lin(spec, "obj_ptr_tpos_proj", _P + ("obj_ptr_tpos_proj",), c, cm)
    return spec
