"""The alignment's hook for SAM2: a callable that refines the self dynamic masks as the official demo does.

``SAM2MaskRefiner.from_weights(path, config)`` loads SAM2 once (``load_sam2``); calling it with the pairs'
frames (N, H, W, 3) uint8 and the flow-based masks (N, H, W) bool runs ``refine_dynamic_masks`` and returns
``(masks OR sam2, sam2)``, the pair ``align.api.global_align(mask_refiner=...)`` expects.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

__all__ = ["SAM2MaskRefiner", "refiner_or_none"]


class SAM2MaskRefiner:
    """Holds a SAM2 model and its variables; ``__call__(images, masks) -> (refined, sam2_only)``.
    feature_store: where the frames' features wait between the two sweeps ("auto" | "memory" | "disk")."""

    def __init__(self, model: Any, variables: Any, source: str = "", feature_store: str = "auto") -> None:
        self.model, self.variables, self.source, self.feature_store = model, variables, source, feature_store

    @classmethod
    def from_weights(cls, weights: str | os.PathLike, config: str | os.PathLike = "sam2.1_hiera_l") -> SAM2MaskRefiner:
        from monst3r_jax.sam2.load import load_sam2

        model, variables = load_sam2(weights, config)
        return cls(model, variables, os.fspath(weights))

    def __call__(self, images: np.ndarray, masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from monst3r_jax.sam2 import refine_dynamic_masks

        images = np.asarray(images)
        masks = np.asarray(masks, bool)
        if images.ndim != 4 or images.shape[-1] != 3 or masks.shape != images.shape[:3]:
            raise ValueError(f"SAM2 refinement: images (N, H, W, 3) and masks (N, H, W) expected, got "
                             f"{images.shape} and {masks.shape}")
        # the frames as the official alignment sees them: DUSt3R's rgb() of the network input, in [0, 1]
        frames = images.astype(np.float32) / 255.0 if images.dtype == np.uint8 else images.astype(np.float32)
        out = refine_dynamic_masks(self.model, self.variables, frames, masks, feature_store=self.feature_store)
        return np.asarray(out["refined_masks"], bool), np.asarray(out["sam2_masks"], bool)


def refiner_or_none(weights: str | os.PathLike | None, config: str | os.PathLike = "sam2.1_hiera_l"):
    """``SAM2MaskRefiner.from_weights(weights, config)``, or None when no weights are given (refinement off)."""
    return None if weights is None else SAM2MaskRefiner.from_weights(weights, config)
