"""SAM2 image encoder: Hiera trunk + FPN neck, outputs as SAM2's ``forward_image`` before conv_s0 / conv_s1."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from monst3r_jax.sam2.config import SAM2Config
from monst3r_jax.sam2.hiera import Hiera
from monst3r_jax.sam2.neck import FpnNeck

__all__ = ["ImageEncoder", "IMAGENET_MEAN", "IMAGENET_STD"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ImageEncoder(nn.Module):
    """images (B, S, S, 3), S = cfg.image_size, bicubic-resized and ImageNet-normalised ->

    ``{"backbone_fpn": (L arrays (B, S/4/2^l, S/4/2^l, d_model), finest first), "vision_pos_enc": the sine
    encodings of the same shapes, "vision_features": backbone_fpn[-1]}`` with L = len(stages) − scalp
    (hiera-large at 1024²: 256², 128², 64² with d_model 256)."""

    cfg: SAM2Config

    def setup(self) -> None:
        dtype = jnp.dtype(self.cfg.dtype)
        self.trunk = Hiera(self.cfg.trunk, dtype)
        self.neck = FpnNeck(self.cfg.neck, dtype)

    def __call__(self, images: jnp.ndarray) -> dict[str, Any]:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"ImageEncoder: images must be (B, S, S, 3), got {tuple(images.shape)}")
        feats, pos = self.neck(self.trunk(images))
        keep = len(feats) - self.cfg.scalp
        feats, pos = tuple(feats[:keep]), tuple(pos[:keep])
        return {"backbone_fpn": feats, "vision_pos_enc": pos, "vision_features": feats[-1]}

    def trunk_features(self, images: jnp.ndarray) -> list[jnp.ndarray]:
        """The trunk's per-stage outputs (finest first), for tests and inspection."""
        return self.trunk(images)

    def neck_features(self, images: jnp.ndarray) -> tuple[list, list]:
        """All neck levels and encodings before scalp."""
        return self.neck(self.trunk(images))
