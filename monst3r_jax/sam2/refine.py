"""MonST3R's SAM2 mask refinement (`refine_motion_mask_w_sam2`): two forward passes over the clip, pass 0
prompted with the masks of the odd frames (its even-frame outputs are kept), pass 1 with those of the even
frames (odd-frame outputs kept); `sam2_masks` = kept logits > 0, `refined_masks` = masks | sam2_masks.

Each frame's image features are computed once and serve both passes (its prompt in one, its tracking in the
other); they are dropped once the frame is tracked. Held at the peak: the features of the frames not yet
tracked (hiera-l: 16 MB a frame), the conditioning memories (1 MB a frame) and the two rings.
"""

from __future__ import annotations

import numpy as np

from monst3r_jax.sam2.predictor import two_pass_outputs

__all__ = ["refine_dynamic_masks"]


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
