"""Global-alignment parameters: the official parameterisation as a JAX pytree, and its decoding.

``AlignParams`` (a NamedTuple, hence a pytree) holds exactly the four trained tensors of the official
``PointCloudOptimizer`` (PIPELINE §5.3, bench README §6/§8.1):

* ``pw_poses``  (E, 8): pair similarity ``[qx, qy, qz, qw, signed_log1p(T/s) (3), ln s]``;
* ``log_depth`` (N, H, W): natural log of the z-depth (official (N, H*W), row-major);
* ``poses``     (N, 7): camera-to-world ``[qx, qy, qz, qw, signed_log1p(t) (3)]``;
* ``focals``    (1,) shared or (N,): ``20 ln f`` (focal_break 20).

Quaternions are normalised on use and the translation is not. The principal point is fixed at
(W/2, H/2) and the pair adaptors are frozen at 1 (allow_pw_adaptors=False, optimize_pp=False), so
neither is a parameter.

Pair scale: ``s_e = exp(sigma_e) * exp(ln 0.5 - mean(sigma))`` when ``norm_pw_scale`` (the default); the
normaliser is computed from the current parameters, so gradients flow through the mean. ``P_e`` is the
4x4 ``[s_e R_e | s_e T_e]`` (rotation and translation rows are both scaled).

Held coordinates (frozen frames, a held focal, the gauge): `hold.Hold`, which also gives the boolean pytree
of the same structure (``Hold.freeze_tree``) that a first-order solver masks its steps with.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from monst3r_jax.geometry.rotation import quat_xyzw_to_rotmat, rotmat_to_quat_xyzw, signed_log1p
from monst3r_jax.jit import tuned_jit

FOCAL_BREAK = 20.0
BASE_SCALE = 0.5


class AlignParams(NamedTuple):
    pw_poses: jnp.ndarray  # (E, 8)
    log_depth: jnp.ndarray  # (N, H, W)
    poses: jnp.ndarray  # (N, 7)
    focals: jnp.ndarray  # (1,) shared or (N,)  = 20 ln f


def signed_expm1_parity(x) -> jnp.ndarray:
    """sign(x) (exp|x| - 1) written as the official code does, so the gradient at exactly 0 is **0**
    (torch: sign' = 0, |x|' = 0 at 0). Official consequence: the MST world camera (translation exactly 0)
    keeps translation 0 during the whole optimisation. (geometry.rotation.signed_expm1 has slope 1 there.)"""
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def rigid_from_params(p: jnp.ndarray) -> jnp.ndarray:
    """(..., 7) [q xyzw, signed_log1p t] -> (..., 4, 4) rigid transform (q normalised)."""
    R = quat_xyzw_to_rotmat(p[..., :4])  # (..., 3, 3)
    t = signed_expm1_parity(p[..., 4:7])  # (..., 3)
    top = jnp.concatenate([R, t[..., None]], axis=-1)  # (..., 3, 4)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], p.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def cam_to_world(params: AlignParams) -> jnp.ndarray:
    """(N, 4, 4) camera-to-world poses."""
    return rigid_from_params(params.poses)


def focal_values(params: AlignParams) -> jnp.ndarray:
    """(N,) focal lengths in pixels (a shared focal is broadcast)."""
    n = params.poses.shape[0]
    return jnp.broadcast_to(jnp.exp(params.focals / FOCAL_BREAK), (n,))


def principal_point(hw: tuple[int, int], dtype=jnp.float32) -> jnp.ndarray:
    """(2,) fixed principal point (W/2, H/2) (integer pixel grid convention)."""
    h, w = hw
    return jnp.array([w / 2.0, h / 2.0], dtype)


def intrinsics(params: AlignParams) -> jnp.ndarray:
    """(N, 3, 3) K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]."""
    f = focal_values(params)
    cx, cy = principal_point(params.log_depth.shape[1:], f.dtype)
    z = jnp.zeros_like(f)
    o = jnp.ones_like(f)
    return jnp.stack([jnp.stack([f, z, z + cx], -1), jnp.stack([z, f, z + cy], -1),
                      jnp.stack([z, z, o], -1)], axis=-2)


def depths(params: AlignParams) -> jnp.ndarray:
    """(N, H, W) z-depth."""
    return jnp.exp(params.log_depth)


@functools.partial(tuned_jit, tuned=False, persist=True)
def decoded(params: AlignParams):
    """(c2w (N, 4, 4), K (N, 3, 3), focals (N,), depths (N, H, W)) in one program (eager, these are ~40 small
    ops, each looked up and loaded again in every new process)."""
    return cam_to_world(params), intrinsics(params), focal_values(params), depths(params)


def pw_scales(params: AlignParams, norm_pw_scale: bool = True) -> jnp.ndarray:
    """(E,) effective pair scales s_e (geometric mean 0.5 when normalised)."""
    sig = params.pw_poses[:, 7]
    if norm_pw_scale:
        return jnp.exp(sig + (jnp.log(BASE_SCALE) - jnp.mean(sig)))
    return jnp.exp(sig)


def pair_transforms(params: AlignParams, norm_pw_scale: bool = True) -> jnp.ndarray:
    """(E, 4, 4) pair similarities P_e = [s R | s T] mapping pair-frame points to the world."""
    T = rigid_from_params(params.pw_poses[:, :7])
    s = pw_scales(params, norm_pw_scale)
    return T.at[:, :3].multiply(s[:, None, None])


# ----------------------------------------------------------------------------- encoding (numpy in)


def encode_rigid(T) -> np.ndarray:
    """(..., 4, 4) rigid transforms -> (..., 7) parameters [q xyzw, signed_log1p t]."""
    T = jnp.asarray(T, jnp.float32)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"encode_rigid: expected (..., 4, 4), got {tuple(T.shape)}")
    q = rotmat_to_quat_xyzw(T[..., :3, :3])
    return jnp.concatenate([q, signed_log1p(T[..., :3, 3])], axis=-1)


def encode_params(c2w, focals, depth, pw_poses, shared_focal: bool = True) -> AlignParams:
    """Build parameters from decoded values.

    Args:
      c2w: (N, 4, 4) camera-to-world; focals: (N,) or scalar pixels (mean taken if shared);
      depth: (N, H, W) z-depth (> 0; non-finite or <= 0 stored as log-depth 0, like the official init);
      pw_poses: (E, 8) already-encoded pair parameters, or a tuple (R (E,3,3), T (E,3), s (E,)).
    """
    c2w = jnp.asarray(c2w, jnp.float32)
    n = c2w.shape[0]
    f = jnp.asarray(focals, jnp.float32).reshape(-1)
    if f.size not in (1, n):
        raise ValueError(f"encode_params: focals must have 1 or N={n} values, got {f.size}")
    f = jnp.broadcast_to(f, (n,))
    lf = FOCAL_BREAK * jnp.log(jnp.mean(f, keepdims=True) if shared_focal else f)
    d = jnp.asarray(depth, jnp.float32)
    if d.ndim != 3 or d.shape[0] != n:
        raise ValueError(f"encode_params: depth must be (N={n}, H, W), got {tuple(d.shape)}")
    ld = jnp.log(d)
    ld = jnp.where(jnp.isfinite(ld), ld, 0.0)
    if isinstance(pw_poses, tuple):
        R, T, s = (jnp.asarray(a, jnp.float32) for a in pw_poses)
        q = rotmat_to_quat_xyzw(R)
        pw = jnp.concatenate([q, signed_log1p(T / s[:, None]), jnp.log(s)[:, None]], axis=-1)
    else:
        pw = jnp.asarray(pw_poses, jnp.float32)
    if pw.ndim != 2 or pw.shape[1] != 8:
        raise ValueError(f"encode_params: pw_poses must be (E, 8), got {tuple(pw.shape)}")
    return AlignParams(pw_poses=pw, log_depth=ld, poses=encode_rigid(c2w), focals=lf)


def from_official(state: dict, hw: tuple[int, int]) -> AlignParams:
    """Parameters from the official tensors (fixture layout): im_depthmaps (N, H*W), im_poses (N, 7),
    im_focals (1, 1) or (N, 1), pw_poses (E, 8)."""
    n = state["im_poses"].shape[0]
    return AlignParams(
        pw_poses=jnp.asarray(state["pw_poses"], jnp.float32),
        log_depth=jnp.asarray(state["im_depthmaps"], jnp.float32).reshape(n, *hw),
        poses=jnp.asarray(state["im_poses"], jnp.float32),
        focals=jnp.asarray(state["im_focals"], jnp.float32).reshape(-1),
    )


def set_frames(params: AlignParams, frames, c2w=None, focals=None, depth=None) -> AlignParams:
    """Preset values of some frames (official preset_pose / preset_intrinsics / preset_depthmap).

    frames: (K,) indices; c2w (K, 4, 4); focals (K,) pixels (a shared focal takes their mean);
    depth (K, H, W). Combine with a `hold.Hold` to keep them fixed; the official preset_pose also
    turns the pair-scale normalisation off (``AlignConfig(norm_pw_scale=False)``).
    """
    idx = jnp.asarray(frames, jnp.int32).reshape(-1)
    out = params
    if c2w is not None:
        out = out._replace(poses=out.poses.at[idx].set(encode_rigid(c2w)))
    if focals is not None:
        f = jnp.asarray(focals, jnp.float32).reshape(-1)
        if out.focals.shape[0] == 1:  # shared focal
            out = out._replace(focals=FOCAL_BREAK * jnp.log(jnp.mean(f, keepdims=True)))
        else:
            out = out._replace(focals=out.focals.at[idx].set(FOCAL_BREAK * jnp.log(f)))
    if depth is not None:
        out = out._replace(log_depth=out.log_depth.at[idx].set(jnp.log(jnp.asarray(depth, jnp.float32))))
    return out
