"""MonST3R's SAM2 mask refinement (`refine_motion_mask_w_sam2`): two forward passes over the clip, pass 0
prompted with the masks of the odd frames (its even-frame outputs are kept), pass 1 with those of the even
frames (odd-frame outputs kept); `sam2_masks` = kept logits > 0, `refined_masks` = masks | sam2_masks.

Each frame's image features are computed once and serve both passes (its prompt in one, its tracking in the
other); they are dropped once the frame is tracked. Held at the peak: the features of the frames not yet
tracked (hiera-l: 16 MB a frame), the conditioning memories (1 MB a frame) and the two rings.
"""

from __future__ import annotations

import numpy as np

from monst3r_jax.sam2.predictor import (
    bank_sizes,
    frame_features,
    frame_plan,
    new_ring,
    prompt_frame,
    stack_cond,
    track_step,
)

__all__ = ["refine_dynamic_masks", "two_pass_outputs"]


def _check(images, masks):
    images = np.asarray(images)
    masks = np.asarray(masks)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"refine_dynamic_masks: images must be (N, H, W, 3), got {images.shape}")
    if masks.shape != images.shape[:3]:
        raise ValueError(f"refine_dynamic_masks: masks {masks.shape} must be (N, H, W) = {images.shape[:3]}")
    if masks.dtype != bool:
        raise ValueError(f"refine_dynamic_masks: masks must be bool, got {masks.dtype}")
    if not np.all(np.isfinite(images)):
        raise ValueError("refine_dynamic_masks: images contain non-finite values")
    if images.shape[0] < 2:
        raise ValueError(f"refine_dynamic_masks: needs at least 2 frames, got {images.shape[0]}")
    return images.astype(np.float32), masks


def two_pass_outputs(model, variables, images, masks, keep_all: bool = True) -> list[dict]:
    """Both passes. images (N, H, W, 3) float32 in [0, 1], masks (N, H, W) bool. Returns one dict per pass
    with "prompted" (N,) bool and per-frame "video" (N, H, W) logits; with keep_all also "low"
    (N, S/4, S/4), "ptr" (N, C) and "score" (N, 1) (prompted frames: their conditioning outputs). Without
    keep_all only the frames a pass tracks are filled (the rest of "video" is 0)."""
    images, masks = _check(images, masks)
    n, hgt, wid = masks.shape
    prompted = [np.arange(n) % 2 == 1, np.arange(n) % 2 == 0]
    sizes = bank_sizes(model.cfg, n, prompted)
    keys = ("video", "low", "ptr", "score") if keep_all else ("video",)
    out = [{"prompted": p, **{k: [None] * n for k in keys}} for p in prompted]
    feats, conds, cframes, mem_pos = [None] * n, ([], []), ([], []), None
    for t in range(n):
        feats[t] = frame_features(model, variables, images[t])
        p = 0 if t % 2 else 1  # the pass this frame prompts
        o = prompt_frame(model, variables, feats[t], masks[t])
        mem_pos = o["mem_pos"]
        conds[p].append({"mem": o["mem"], "ptr": o["ptr"]})
        cframes[p].append(t)
        for k in keys:
            out[p][k][t] = np.asarray(o[k]) if keep_all else None
    banks = [stack_cond(conds[p], cframes[p], sizes[0]) for p in (0, 1)]
    rings = [new_ring(model.cfg, sizes[2], sizes[3], mem_pos.shape[0]) for _ in (0, 1)]
    for t in range(n):
        p = t % 2  # pass 0 tracks the even frames
        plan = frame_plan(t, prompted[p], cframes[p], sizes)
        rings[p], o = track_step(model, (hgt, wid), variables, feats[t], mem_pos, banks[p], rings[p], plan)
        feats[t] = None
        for k in keys:
            out[p][k][t] = np.asarray(o[k])
    for p in (0, 1):
        for k in keys:
            ref = next(v for v in out[p][k] if v is not None)
            out[p][k] = np.stack([np.zeros_like(ref) if v is None else v for v in out[p][k]])
    return out


def refine_dynamic_masks(model, variables, images, masks) -> dict[str, np.ndarray]:
    """images (N, H, W, 3) float32 in [0, 1], masks (N, H, W) bool -> {"sam2_masks" (N, H, W) bool,
    "refined_masks" = masks | sam2_masks, "logits" (N, H, W) float32: each frame's video-resolution logits
    from the pass in which it was not prompted}."""
    passes = two_pass_outputs(model, variables, images, masks, keep_all=False)
    n = np.asarray(masks).shape[0]
    logits = np.where((np.arange(n) % 2 == 0)[:, None, None], passes[0]["video"], passes[1]["video"])
    logits = logits.astype(np.float32)
    sam2 = logits > 0.0
    return {"sam2_masks": sam2, "refined_masks": np.asarray(masks) | sam2, "logits": logits}
