"""Batched, differentiable geometry in pure JAX (PIPELINE §5): rotations, pinhole cameras and poses,
Sim(3) registration, focal estimation, ego-motion flow, the masked smooth-L1 flow penalty, the two-view
PairViewer and the self-supervised motion masks. PnP-RANSAC lives in :mod:`monst3r_jax.geometry.pnp`.
"""

from monst3r_jax.geometry.camera import (
    depth_to_points,
    intrinsics_matrix,
    make_pose,
    pixel_grid,
    pose_compose,
    pose_from_params,
    pose_inverse,
    project_points,
    transform_points,
)
from monst3r_jax.geometry.egoflow import ego_flow
from monst3r_jax.geometry.focal import estimate_focal_knowing_depth
from monst3r_jax.geometry.pnp import (
    DEFAULT_PNP_HYPOTHESES,
    PnPOptions,
    PnPResult,
    fast_pnp,
    focal_candidates,
    pnp_ransac,
)
from monst3r_jax.geometry.procrustes import rigid_points_registration
from monst3r_jax.geometry.robust import masked_smooth_l1, masked_smooth_l1_parts
from monst3r_jax.geometry.rotation import (
    quat_wxyz_to_xyzw,
    quat_xyzw_to_rotmat,
    quat_xyzw_to_wxyz,
    rotmat_to_quat_xyzw,
    rotmat_to_rotvec,
    rotvec_to_rotmat,
    safe_norm,
    signed_expm1,
    signed_log1p,
)

__all__ = [
    "safe_norm",
    "quat_xyzw_to_rotmat",
    "rotmat_to_quat_xyzw",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "rotvec_to_rotmat",
    "rotmat_to_rotvec",
    "signed_log1p",
    "signed_expm1",
    "pixel_grid",
    "intrinsics_matrix",
    "depth_to_points",
    "project_points",
    "make_pose",
    "pose_inverse",
    "pose_compose",
    "transform_points",
    "pose_from_params",
    "rigid_points_registration",
    "estimate_focal_knowing_depth",
    "ego_flow",
    "masked_smooth_l1",
    "masked_smooth_l1_parts",
    "PnPOptions",
    "PnPResult",
    "pnp_ransac",
    "fast_pnp",
    "focal_candidates",
    "DEFAULT_PNP_HYPOTHESES",
]
