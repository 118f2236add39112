"""SAM2.1 configuration: frozen dataclasses named like the official yaml, and the named variants.

``VARIANTS["sam2.1_hiera_l"]`` is the hiera-large model MonST3R refines its masks with; ``VARIANTS["tiny"]`` the
reduced fixture model (``fixtures/sam2/tiny/config.yaml``). ``yaml_config.sam2_config`` resolves a name, an
alias or an official-style yaml path. Sizes the official code
hard-codes (the SAM heads) and the builder's overrides are fields too, with the values the video predictor
uses.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

__all__ = ["FuserConfig", "HieraConfig", "MaskDownSamplerConfig", "MemoryAttentionConfig", "MemoryEncoderConfig",
           "NeckConfig", "RoPEAttentionConfig", "SAM2Config", "SAMHeadsConfig", "VARIANTS"]


class _Frozen:
    def replace(self, **kw: Any):
        return dataclasses.replace(self, **kw)


@dataclasses.dataclass(frozen=True)
class HieraConfig(_Frozen):
    embed_dim: int = 144
    num_heads: int = 2
    stages: tuple[int, ...] = (2, 6, 36, 4)
    global_att_blocks: tuple[int, ...] = (23, 33, 43)
    window_spec: tuple[int, ...] = (8, 4, 16, 8)
    window_pos_embed_bkg_spatial_size: tuple[int, int] = (7, 7)
    q_pool: int = 3
    q_stride: tuple[int, int] = (2, 2)
    dim_mul: float = 2.0
    head_mul: float = 2.0
    mlp_ratio: float = 4.0

    @property
    def stage_ends(self) -> tuple[int, ...]:
        return tuple(sum(self.stages[:i + 1]) - 1 for i in range(len(self.stages)))

    def blocks(self) -> tuple[tuple[int, int, int, int, bool], ...]:
        """Per block (dim_in, dim_out, num_heads, window_size, q_pool). The window lags a block: the first
        block of a stage still uses the previous stage's window (then divided by the stride after pooling)."""
        ends, pool_blocks = self.stage_ends, {e + 1 for e in self.stage_ends[:-1][:self.q_pool]}
        dim, heads, stage, out = self.embed_dim, self.num_heads, 0, []
        for i in range(sum(self.stages)):
            window = 0 if i in self.global_att_blocks else self.window_spec[stage]
            dim_out = dim
            if i - 1 in ends:
                dim_out, heads, stage = int(dim * self.dim_mul), int(heads * self.head_mul), stage + 1
            out.append((dim, dim_out, heads, window, i in pool_blocks))
            dim = dim_out
        return tuple(out)

    @property
    def channel_list(self) -> tuple[int, ...]:
        """Output channels of the stages, deepest first (what the neck's backbone_channel_list must be)."""
        b = self.blocks()
        return tuple(b[e][1] for e in reversed(self.stage_ends))


@dataclasses.dataclass(frozen=True)
class NeckConfig(_Frozen):
    d_model: int = 256
    backbone_channel_list: tuple[int, ...] = (1152, 576, 288, 144)
    fpn_top_down_levels: tuple[int, ...] = (2, 3)
    fpn_interp_model: str = "nearest"
    fuse_type: str = "sum"
    num_pos_feats: int = 256
    temperature: float = 10000.0


@dataclasses.dataclass(frozen=True)
class RoPEAttentionConfig(_Frozen):
    embedding_dim: int = 256
    num_heads: int = 1
    downsample_rate: int = 1
    rope_theta: float = 10000.0
    feat_sizes: tuple[int, int] = (32, 32)
    rope_k_repeat: bool = False
    kv_in_dim: int | None = None


@dataclasses.dataclass(frozen=True)
class MemoryAttentionConfig(_Frozen):
    d_model: int = 256
    num_layers: int = 4
    dim_feedforward: int = 2048
    activation: str = "relu"
    pos_enc_at_input: bool = True
    pos_enc_at_attn: bool = False
    pos_enc_at_cross_attn_keys: bool = True
    pos_enc_at_cross_attn_queries: bool = False
    self_attention: RoPEAttentionConfig = RoPEAttentionConfig()
    cross_attention: RoPEAttentionConfig = RoPEAttentionConfig(rope_k_repeat=True, kv_in_dim=64)


@dataclasses.dataclass(frozen=True)
class MaskDownSamplerConfig(_Frozen):
    embed_dim: int = 256
    kernel_size: int = 3
    stride: int = 2
    padding: int = 1
    total_stride: int = 16


@dataclasses.dataclass(frozen=True)
class FuserConfig(_Frozen):
    dim: int = 256
    kernel_size: int = 7
    padding: int = 3
    layer_scale_init_value: float = 1e-6
    use_dwconv: bool = True
    num_layers: int = 2


@dataclasses.dataclass(frozen=True)
class MemoryEncoderConfig(_Frozen):
    out_dim: int = 64
    in_dim: int = 256
    num_pos_feats: int = 64
    temperature: float = 10000.0
    mask_downsampler: MaskDownSamplerConfig = MaskDownSamplerConfig()
    fuser: FuserConfig = FuserConfig()


@dataclasses.dataclass(frozen=True)
class SAMHeadsConfig(_Frozen):
    """Prompt encoder + mask decoder sizes (hard-coded in the official `_build_sam_heads`) and the builder's
    dynamic-multimask overrides."""

    mask_in_chans: int = 16
    transformer_depth: int = 2
    transformer_mlp_dim: int = 2048
    transformer_num_heads: int = 8
    attention_downsample_rate: int = 2
    num_multimask_outputs: int = 3
    iou_head_depth: int = 3
    iou_head_hidden_dim: int = 256
    dynamic_multimask_via_stability: bool = True
    dynamic_multimask_stability_delta: float = 0.05
    dynamic_multimask_stability_thresh: float = 0.98


@dataclasses.dataclass(frozen=True)
class SAM2Config(_Frozen):
    trunk: HieraConfig = HieraConfig()
    neck: NeckConfig = NeckConfig()
    scalp: int = 1
    memory_attention: MemoryAttentionConfig = MemoryAttentionConfig()
    memory_encoder: MemoryEncoderConfig = MemoryEncoderConfig()
    sam_heads: SAMHeadsConfig = SAMHeadsConfig()
    image_size: int = 1024
    num_maskmem: int = 7
    sigmoid_scale_for_mem_enc: float = 20.0
    sigmoid_bias_for_mem_enc: float = -10.0
    use_mask_input_as_output_without_sam: bool = True
    directly_add_no_mem_embed: bool = True
    no_obj_embed_spatial: bool = True
    use_high_res_features_in_sam: bool = True
    multimask_output_in_sam: bool = True
    iou_prediction_use_sigmoid: bool = True
    use_obj_ptrs_in_encoder: bool = True
    add_tpos_enc_to_obj_ptrs: bool = True
    proj_tpos_enc_in_obj_ptrs: bool = True
    use_signed_tpos_enc_to_obj_ptrs: bool = True
    only_obj_ptrs_in_the_past_for_eval: bool = True
    pred_obj_scores: bool = True
    pred_obj_scores_mlp: bool = True
    fixed_no_obj_ptr: bool = True
    multimask_output_for_tracking: bool = True
    use_multimask_token_for_obj_ptr: bool = True
    multimask_min_pt_num: int = 0
    multimask_max_pt_num: int = 1
    use_mlp_for_obj_ptr_proj: bool = True
    soft_no_obj_ptr: bool = False
    max_cond_frames_in_attn: int = -1
    memory_temporal_stride_for_eval: int = 1
    max_obj_ptrs_in_encoder: int = 16
    non_overlap_masks_for_mem_enc: bool = False
    backbone_stride: int = 16
    binarize_mask_from_pts_for_mem_enc: bool = True
    fill_hole_area: int = 8
    non_overlap_masks: bool = False
    clear_non_cond_mem_around_input: bool = False
    add_all_frames_to_correct_as_cond: bool = False
    dtype: str = "float32"

    @property
    def hidden_dim(self) -> int:
        return self.neck.d_model

    @property
    def mem_dim(self) -> int:
        return self.memory_encoder.out_dim

    def validate(self) -> SAM2Config:
        """Raise ValueError (one line) for sizes the architecture cannot run; returns self."""
        t = self.trunk
        if len(t.stages) != len(t.window_spec):
            raise ValueError(f"SAM2Config: trunk.stages {t.stages} and window_spec {t.window_spec} differ in length")
        for i, (_, _, _, window, pool) in enumerate(t.blocks()):
            if pool and window == 0:
                raise ValueError(f"SAM2Config: trunk block {i} is both global-attention and Q-pooling")
        if tuple(self.neck.backbone_channel_list) != t.channel_list:
            raise ValueError(f"SAM2Config: neck.backbone_channel_list {self.neck.backbone_channel_list} != trunk "
                             f"stage channels {t.channel_list}")
        stride0 = self.image_size // 4
        if self.image_size % self.backbone_stride or stride0 % t.window_spec[0]:
            raise ValueError(f"SAM2Config: image_size {self.image_size} must be a multiple of {self.backbone_stride}"
                             f" with image_size/4 a multiple of window_spec[0]={t.window_spec[0]}")
        if not 0 <= self.scalp < len(t.stages):
            raise ValueError(f"SAM2Config: scalp {self.scalp} out of range for {len(t.stages)} levels")
        if self.hidden_dim % self.mem_dim:
            raise ValueError(f"SAM2Config: d_model {self.hidden_dim} is not a multiple of mem_dim {self.mem_dim}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SAM2Config:
        """Inverse of ``to_dict`` (lists become tuples); unknown fields raise ValueError."""
        return _from_dict(cls, d, "SAM2Config")


def _from_dict(cls: type, d: dict[str, Any], where: str):
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a mapping, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{where}: unknown fields {unknown}")
    kw = {}
    for k, v in d.items():
        sub = hints[k]
        if dataclasses.is_dataclass(sub):
            v = _from_dict(sub, v, f"{where}.{k}")
        elif isinstance(v, list):
            v = tuple(v)
        kw[k] = v
    return cls(**kw)


_TINY = SAM2Config(
    trunk=HieraConfig(embed_dim=16, num_heads=1, stages=(1, 1, 2, 1), global_att_blocks=(3,),
                      window_spec=(8, 4, 8, 4)),
    neck=NeckConfig(d_model=32, backbone_channel_list=(128, 64, 32, 16), num_pos_feats=32),
    memory_attention=MemoryAttentionConfig(
        d_model=32, num_layers=1, dim_feedforward=64,
        self_attention=RoPEAttentionConfig(embedding_dim=32, feat_sizes=(16, 16)),
        cross_attention=RoPEAttentionConfig(embedding_dim=32, feat_sizes=(16, 16), rope_k_repeat=True,
                                            kv_in_dim=16)),
    memory_encoder=MemoryEncoderConfig(out_dim=16, in_dim=32, num_pos_feats=16,
                                       mask_downsampler=MaskDownSamplerConfig(embed_dim=32),
                                       fuser=FuserConfig(dim=32, num_layers=1)),
    image_size=256)

VARIANTS: dict[str, SAM2Config] = {"sam2.1_hiera_l": SAM2Config(), "tiny": _TINY}
