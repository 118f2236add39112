"""Training and test criteria of MonST3R / DUSt3R (PIPELINE §8.2), as pure, jit-able jnp functions.

* `regr3d_conf_loss`      = ConfLoss(Regr3D(L21, norm_mode='avg_dis'), alpha=0.2)   (training criterion)
* `regr3d_scale_shift_inv` = Regr3D_ScaleShiftInv(L21, gt_scale=True)              (test criterion)

Inputs (batched, leading axis B; static shapes, no boolean indexing):
  pred1 = {'pts3d': (B,H,W,3), 'conf': (B,H,W)}                       view 1 in its own camera
  pred2 = {'pts3d_in_other_view': (B,H,W,3), 'conf': (B,H,W)}         view 2 in view 1's camera
  gt    = {'view1': v1, 'view2': v2}, each v = {'pts3d': (B,H,W,3) world points,
           'camera_pose': (B,4,4) cam-to-world, optional 'valid_mask': (B,H,W) bool,
           optional 'depthmap': (B,H,W) z-depth}

Validity: valid = valid_mask ∧ depth > 0 ∧ depth < z_far ∧ finite(pts3d) (each term only where the field is
given; z_far <= 0 or None disables the far cut). Invalid GT values (NaN/inf) are replaced by zeros through
`where`, so neither the loss nor its gradient sees them.

Means are "over the valid pixels of one view over the whole batch": Σ(valid·x) / max(nnz, 1), which returns 0
when a view has no valid pixel at all (the official code returns 0 in that case too).
"""

from __future__ import annotations

import jax.numpy as jnp

from monst3r_jax.geometry.median import masked_median
from monst3r_jax.geometry.rotation import safe_norm

Array = jnp.ndarray


def _geotrf(T: Array, pts: Array) -> Array:
    """Apply (B,4,4) rigid/affine transforms to (B,H,W,3) points."""
    return jnp.einsum("bij,bhwj->bhwi", T[:, :3, :3], pts) + T[:, None, None, :3, 3]




def gt_valid_mask(view: dict, z_far: float | None = 80.0) -> Array:
    """(B,H,W) bool validity of a GT view (see module docstring)."""
    pts = view["pts3d"]
    valid = jnp.all(jnp.isfinite(pts), axis=-1)
    if "valid_mask" in view and view["valid_mask"] is not None:
        valid = valid & view["valid_mask"].astype(bool)
    if "depthmap" in view and view["depthmap"] is not None:
        d = view["depthmap"]
        dv = jnp.isfinite(d) & (d > 0)
        if z_far is not None and z_far > 0:
            dv = dv & (d < z_far)
        valid = valid & dv
    return valid


def gt_points_in_cam1(gt: dict, z_far: float | None = 80.0) -> tuple[Array, Array, Array, Array]:
    """GT points of both views in GT camera 1, with masks. Invalid points are zeroed.

    Returns gt1 (B,H,W,3), gt2 (B,H,W,3), valid1 (B,H,W), valid2 (B,H,W).
    """
    v1, v2 = gt["view1"], gt["view2"]
    valid1, valid2 = gt_valid_mask(v1, z_far), gt_valid_mask(v2, z_far)
    # general 4x4 inverse, as the official inv(camera_pose); GT only, no gradient flows here
    in_cam1 = jnp.linalg.inv(v1["camera_pose"].astype(jnp.float32))
    p1 = jnp.where(valid1[..., None], v1["pts3d"], 0.0)
    p2 = jnp.where(valid2[..., None], v2["pts3d"], 0.0)
    gt1 = jnp.where(valid1[..., None], _geotrf(in_cam1, p1), 0.0)
    gt2 = jnp.where(valid2[..., None], _geotrf(in_cam1, p2), 0.0)
    return gt1, gt2, valid1, valid2


def avg_dis_factor(p1: Array, p2: Array, valid1: Array, valid2: Array) -> Array:
    """Per-sample 'avg_dis' scale n = Σ_valid ‖p‖ / (nnz1 + nnz2 + 1e-8), clipped at 1e-8. Returns (B,)."""
    d1 = jnp.where(valid1, safe_norm(p1), 0.0).reshape(p1.shape[0], -1).sum(-1)
    d2 = jnp.where(valid2, safe_norm(p2), 0.0).reshape(p2.shape[0], -1).sum(-1)
    nnz = valid1.reshape(p1.shape[0], -1).sum(-1) + valid2.reshape(p2.shape[0], -1).sum(-1)
    return jnp.maximum((d1 + d2) / (nnz + 1e-8), 1e-8)


def normalize_pair(p1: Array, p2: Array, valid1: Array, valid2: Array, norm_mode: str = "avg_dis"):
    """Jointly normalise a pair of pointmaps by the avg_dis factor over the given masks."""
    if norm_mode != "avg_dis":
        raise ValueError(f"norm_mode={norm_mode!r} not supported (only 'avg_dis', the MonST3R setting)")
    n = avg_dis_factor(p1, p2, valid1, valid2)[:, None, None, None]
    return p1 / n, p2 / n


def masked_mean(x: Array, mask: Array) -> Array:
    """Mean of x over mask across all axes; 0 when the mask is empty."""
    m = mask.astype(x.dtype)
    return jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(jnp.sum(m), 1.0)


def regr3d_pixel_loss(pred1: dict, pred2: dict, gt: dict, norm_mode: str = "avg_dis", z_far=80.0,
                      gt_scale: bool = False):
    """Regr3D with reduction 'none': per-pixel L21 maps and masks.

    Returns (l1 (B,H,W), l2 (B,H,W), valid1, valid2, pts) with pts = (gt1, gt2, pr1, pr2) after normalisation.
    """
    gt1, gt2, valid1, valid2 = gt_points_in_cam1(gt, z_far)
    pr1 = pred1["pts3d"]
    pr2 = pred2["pts3d_in_other_view"]
    # always the GT masks, for pred and GT alike
    pr1, pr2 = normalize_pair(pr1, pr2, valid1, valid2, norm_mode)
    if not gt_scale:
        gt1, gt2 = normalize_pair(gt1, gt2, valid1, valid2, norm_mode)
    l1 = safe_norm(pr1 - gt1)
    l2 = safe_norm(pr2 - gt2)
    return l1, l2, valid1, valid2, (gt1, gt2, pr1, pr2)


def regr3d_conf_loss(pred1: dict, pred2: dict, gt: dict, alpha: float = 0.2, norm_mode: str = "avg_dis",
                     z_far: float | None = 80.0):
    """ConfLoss(Regr3D(L21, avg_dis), alpha): Σ_views mean_valid(conf·ℓ − α·log conf).

    Returns (loss scalar, details dict of scalars: conf_loss_1/2, Regr3D_pts3d_1/2, nnz_1/2).
    """
    l1, l2, valid1, valid2, _ = regr3d_pixel_loss(pred1, pred2, gt, norm_mode, z_far)
    # conf is only read at valid pixels; 1 elsewhere keeps log() and its gradient finite
    c1 = jnp.where(valid1, pred1["conf"], 1.0)
    c2 = jnp.where(valid2, pred2["conf"], 1.0)
    cl1 = masked_mean(l1 * c1 - alpha * jnp.log(c1), valid1)
    cl2 = masked_mean(l2 * c2 - alpha * jnp.log(c2), valid2)
    details = {
        "conf_loss_1": cl1,
        "conf_loss_2": cl2,
        "Regr3D_pts3d_1": masked_mean(l1, valid1),
        "Regr3D_pts3d_2": masked_mean(l2, valid2),
        "nnz_1": jnp.sum(valid1),
        "nnz_2": jnp.sum(valid2),
    }
    return cl1 + cl2, details


def masked_lower_median(x: Array, mask: Array) -> Array:
    """torch.nanmedian semantics along the last axis: the lower median of the masked values.

    x, mask: (B, N). Returns (B,); 0 where a row has no valid value (torch would give NaN, but such rows
    never reach the loss because they have no valid pixels).
    """
    return masked_median(x, mask, mode="lower", empty=0.0)


def _joint(a1: Array, a2: Array) -> Array:
    B = a1.shape[0]
    return jnp.concatenate([a1.reshape(B, -1, *a1.shape[3:]), a2.reshape(B, -1, *a2.shape[3:])], axis=1)


def regr3d_scale_shift_inv(pred1: dict, pred2: dict, gt: dict, norm_mode: str = "avg_dis",
                           z_far: float | None = 80.0, gt_scale: bool = True):
    """Regr3D_ScaleShiftInv(L21, gt_scale=True), the test criterion (PIPELINE §8.2).

    pred avg_dis-normalised (GT left metric when gt_scale); each side shifted by its joint lower-median z;
    pred rescaled by scale_gt / clip(scale_pred, 1e-3, 1e3), scale = lower-median ‖p − per-axis median‖.
    Returns (mean L21 view1 + mean L21 view2, details).
    """
    _, _, valid1, valid2, (gt1, gt2, pr1, pr2) = regr3d_pixel_loss(pred1, pred2, gt, norm_mode, z_far,
                                                                   gt_scale=gt_scale)
    B = gt1.shape[0]
    vj = _joint(valid1, valid2)  # (B, 2HW)

    def shift_z(p1, p2):
        zs = masked_lower_median(_joint(p1[..., 2], p2[..., 2]), vj)[:, None, None]
        return p1.at[..., 2].add(-zs), p2.at[..., 2].add(-zs)

    def scale_of(p1, p2):
        pj = _joint(p1, p2)  # (B, 2HW, 3)
        centre = jnp.stack([masked_lower_median(pj[..., i], vj) for i in range(3)], axis=-1)  # (B,3)
        return masked_lower_median(safe_norm(pj - centre[:, None, :]), vj)  # (B,)

    gt1, gt2 = shift_z(gt1, gt2)
    pr1, pr2 = shift_z(pr1, pr2)
    s_gt = scale_of(gt1, gt2)
    s_pr = jnp.clip(scale_of(pr1, pr2), 1e-3, 1e3)
    if gt_scale:
        f = (s_gt / s_pr).reshape(B, 1, 1, 1)
        pr1, pr2 = pr1 * f, pr2 * f
    else:
        gt1, gt2 = gt1 / s_gt.reshape(B, 1, 1, 1), gt2 / s_gt.reshape(B, 1, 1, 1)
        pr1, pr2 = pr1 / s_pr.reshape(B, 1, 1, 1), pr2 / s_pr.reshape(B, 1, 1, 1)
    m1 = masked_mean(safe_norm(pr1 - gt1), valid1)
    m2 = masked_mean(safe_norm(pr2 - gt2), valid2)
    details = {"Regr3D_ScaleShiftInv_pts3d_1": m1, "Regr3D_ScaleShiftInv_pts3d_2": m2}
    return m1 + m2, details
