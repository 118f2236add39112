"""MonST3R's SAM2 mask refinement (`refine_motion_mask_w_sam2`): two forward passes over the clip, pass 0
prompted with the masks of the odd frames (its even-frame outputs are kept), pass 1 with those of the even
frames (odd-frame outputs kept); `sam2_masks` = kept logits > 0, `refined_masks` = masks | sam2_masks.

Each frame's image features are computed once and serve both passes (its prompt in one, its tracking in the
other); between the two they wait in a `feature_store.FeatureStore` (on disk for long clips). Held at the
peak besides the inputs and outputs: the conditioning memories (hiera-l: 1 MB a frame), the two rings and
one frame's features.
"""

from __future__ import annotations

import numpy as np

from monst3r_jax.sam2.predictor import run_passes

__all__ = ["refine_dynamic_masks"]


def refine_dynamic_masks(model, variables, images, masks, feature_store: str = "auto",
                         feature_dir=None) -> dict[str, np.ndarray]:
    """images (N, H, W, 3) float32 in [0, 1], masks (N, H, W) bool -> {"sam2_masks" (N, H, W) bool,
    "refined_masks" = masks | sam2_masks, "logits" (N, H, W) float32: each frame's video-resolution logits
    from the pass in which it was not prompted}. feature_store: "auto" | "memory" | "disk" (see
    `feature_store.FeatureStore`; same results), feature_dir: where "disk" puts its temporary directory."""
    masks = np.asarray(masks)
    logits = np.zeros(masks.shape, np.float32)

    def emit(p, t, o, tracked):
        if tracked:
            logits[t] = np.asarray(o["video"])

    run_passes(model, variables, images, masks, emit, feature_store, feature_dir)
    sam2 = logits > 0.0
    return {"sam2_masks": sam2, "refined_masks": masks | sam2, "logits": logits}
