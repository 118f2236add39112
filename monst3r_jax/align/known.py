"""Known intrinsics / camera poses: checked, preset in the initial parameters and held (`hold.Hold`).

The focal is the network's working-resolution focal in pixels (the principal point stays at (W/2, H/2), as
everywhere in the alignment). Known poses are camera-to-world (N, 4, 4); the MST initialisation is first moved
by the similarity that best maps its cameras onto them (rotation of the first frame, scale of the centres'
spread), so depths and pair poses start in the known world, then the poses are set and held. Held poses fix the
world scale, so the pair-scale normalisation is turned off (``norm_pw_scale=False``, as the official
``preset_pose``).
"""

from __future__ import annotations

import numpy as np

from monst3r_jax.align.params import (
    AlignParams,
    cam_to_world,
    encode_params,
    focal_values,
    pair_transforms,
    set_frames,
)


def check_known(n: int, focal=None, c2w=None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """-> (focal (N,) float64 or None, c2w (N, 4, 4) float64 or None); one-line ValueError otherwise."""
    if focal is not None:
        f = np.asarray(focal, np.float64).reshape(-1)
        if f.size not in (1, n):
            raise ValueError(f"known focal: 1 or {n} values expected, got {f.size}")
        if not np.isfinite(f).all() or (f <= 0).any():
            raise ValueError(f"known focal must be finite and > 0, got {f[~(np.isfinite(f) & (f > 0))][0]}")
        focal = np.broadcast_to(f, (n,)).copy()
    if c2w is not None:
        c2w = np.asarray(c2w, np.float64)
        if c2w.shape != (n, 4, 4):
            raise ValueError(f"known poses: ({n}, 4, 4) expected (one per frame), got {c2w.shape}")
        if not np.isfinite(c2w).all():
            raise ValueError("known poses contain non-finite values")
        R = c2w[:, :3, :3]
        err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(1, 2))
        if (err > 1e-3).any() or (np.linalg.det(R) < 0).any():
            raise ValueError(f"known poses: frame {int(np.argmax(err))} is not a rotation")
    return focal, c2w


def _similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(4, 4) [sR | t] moving camera-to-world poses ``src`` (N, 4, 4) towards ``dst`` (frame 0's rotation,
    the centres' spread for the scale, their means for the translation)."""
    R = dst[0, :3, :3] @ src[0, :3, :3].T
    cs, cd = src[:, :3, 3], dst[:, :3, 3]
    ss, sd = np.linalg.norm(cs - cs.mean(0), axis=1).mean(), np.linalg.norm(cd - cd.mean(0), axis=1).mean()
    s = sd / ss if ss > 1e-9 and sd > 1e-9 else 1.0
    S = np.eye(4)
    S[:3, :3] = s * R
    S[:3, 3] = cd.mean(0) - s * R @ cs.mean(0)
    return S


def preset_known(params: AlignParams, focal=None, c2w=None, norm_pw_scale: bool = True) -> AlignParams:
    """Initial parameters with the known values set (checked inputs: `check_known`; held by every window's `hold.Hold`).
    ``norm_pw_scale``: the configuration's (the pair parameters are re-encoded without the normalisation when
    poses are given; the caller turns it off)."""
    n = params.poses.shape[0]
    if c2w is None:
        return params if focal is None else set_frames(params, np.arange(n), focals=focal)
    f = np.asarray(focal_values(params), np.float64) if focal is None else focal
    cams = np.asarray(cam_to_world(params), np.float64)
    S = _similarity(cams, c2w)
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    P = S @ np.asarray(pair_transforms(params, norm_pw_scale), np.float64)  # (E, 4, 4)
    depth = np.exp(np.asarray(params.log_depth, np.float64)) * s
    sP = np.cbrt(np.linalg.det(P[:, :3, :3]))  # (E,) pair scales
    out = encode_params(c2w, f, depth, (P[:, :3, :3] / sP[:, None, None], P[:, :3, 3], sP),
                        shared_focal=params.focals.shape[0] == 1)
    return out if focal is not None else out._replace(focals=params.focals)
