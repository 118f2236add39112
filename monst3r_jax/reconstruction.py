"""`Reconstruction`: the arrays of one reconstructed video (what the output folder holds), a plain record."""

from __future__ import annotations

import dataclasses

import numpy as np

from monst3r_jax.geometry.unproject import unproject_np


@dataclasses.dataclass
class Reconstruction:
    images: np.ndarray  # (N, H, W, 3) uint8
    c2w: np.ndarray  # (N, 4, 4) cam-to-world
    intrinsics: np.ndarray  # (N, 3, 3)
    depths: np.ndarray  # (N, H, W) z-depth
    conf: np.ndarray  # (N, H, W) raw confidence (>= 1; cleaned pixels may be 0)
    init_conf: np.ndarray  # (N, H, W) raw confidence before clean-up
    dynamic_masks: np.ndarray  # (N, H, W) bool
    pts3d: np.ndarray | None = None  # (N, H, W, 3) world points; computed from depth if None
    meta: dict = dataclasses.field(default_factory=dict)

    def world_points(self) -> np.ndarray:
        if self.pts3d is not None:
            return self.pts3d
        return unproject_np(self.depths, self.intrinsics, self.c2w)
