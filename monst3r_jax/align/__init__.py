"""Global alignment of pairwise pointmaps (PIPELINE §5): scene graphs, saved pairs, the official
parameterisation and objective, the MST init and the Adam solver."""

from monst3r_jax.align.adam import AdamState, adam_init, adam_solve, adam_update
from monst3r_jax.align.config import AlignConfig, lr_at
from monst3r_jax.align.graph import make_pairs
from monst3r_jax.align.implicit import aligned_params, implicit_attach
from monst3r_jax.align.mst import MSTInit, mst_init
from monst3r_jax.align.objective import AlignData, make_align_data, objective, temporal_loss
from monst3r_jax.align.pairs_io import PairsData, load_pairs, save_pairs
from monst3r_jax.align.params import (
    AlignParams,
    cam_to_world,
    depths,
    encode_params,
    focal_values,
    freeze_mask,
    from_official,
    intrinsics,
    pair_transforms,
)

__all__ = [
    "AdamState", "AlignConfig", "AlignData", "AlignParams", "MSTInit", "PairsData", "adam_init", "adam_solve",
    "adam_update", "aligned_params", "cam_to_world", "depths", "encode_params", "focal_values", "freeze_mask",
    "from_official", "implicit_attach", "intrinsics", "load_pairs", "lr_at", "make_align_data", "make_pairs",
    "mst_init", "objective",
    "pair_transforms", "save_pairs", "temporal_loss",
]
