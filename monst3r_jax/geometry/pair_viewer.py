"""Two-view reconstruction without optimisation (official ``PairViewer``, PIPELINE §5.7).

Input layout: a symmetric pair of edges, index 0 = edge (0, 1) and index 1 = edge (1, 0) (with
``edges[e + E/2] = reverse(edges[e])`` this is ``[e, e + E/2]`` of the network outputs):
  pred1_pts (..., 2, H, W, 3)  view-1 points in view-1's camera (pred_i)
  pred1_conf (..., 2, H, W)    raw conf (>= 1)
  pred2_pts (..., 2, H, W, 3)  view-2 points in view-1's camera (pred_j)
  pred2_conf (..., 2, H, W)
For image k in {0, 1} (edge (k, 1-k) = index k):
  score_k = mean(conf_i[k]) * mean(conf_j[k]);  f_k = Weiszfeld focal of pred1_pts[k] with pp = (W/2, H/2);
  rel_k  = cam-k-to-cam-(1-k) pose from PnP of image k's points seen from camera 1-k (pred2_pts[1-k]) on the
           integer pixel grid, mask im_conf_k > min_conf_thr (im_conf_k = max(conf_i[k], conf_j[1-k]));
           identity if PnP fails.
If score_0 > score_1 the world is camera 0: c2w = [I, rel_1], depth = [z(pred1_pts[0]), z(rel_1^-1 pred2_pts[0])];
otherwise the world is camera 1: c2w = [rel_0, I], depth = [z(rel_0^-1 pred2_pts[1]), z(pred1_pts[1])].

PnP backends (``pnp=``):
* ``'jax'`` (default): :func:`monst3r_jax.geometry.pnp.fast_pnp` (pure JAX RANSAC; other samples than cv2,
  so poses agree with the official ones to ~0.1 deg, not bitwise).
* ``'cv2'``: ``cv2.solvePnPRansac(iterationsCount=100, reprojectionError=5, SOLVEPNP_SQPNP)`` exactly as the
  official code calls it (bit-compatible with the bench fixtures, host-side loop).
* any callable ``fn(pts3d (H, W, 3), mask (H, W), focal, pp (2,)) -> (c2w (4, 4), success)``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.geometry.camera import intrinsics_matrix, pose_inverse, transform_points
from monst3r_jax.geometry.focal import estimate_focal_knowing_depth
from monst3r_jax.geometry.pnp import PnPOptions, fast_pnp
from monst3r_jax.jit import tuned_jit

__all__ = ["PairViewerResult", "pair_viewer", "pair_viewer_focals_scores", "cv2_pnp", "jax_pnp"]


class PairViewerResult(NamedTuple):
    """All leading axes are the caller's batch axes; the axis of size 2 is the image (0, 1)."""

    K: jax.Array  # (..., 2, 3, 3)
    c2w: jax.Array  # (..., 2, 4, 4) cam-to-world in the world of the more confident camera
    depth: jax.Array  # (..., 2, H, W) z-depth
    focals: jax.Array  # (..., 2)
    scores: jax.Array  # (..., 2)
    world: jax.Array  # (...,) int32: 0 if camera 0 is the world (score_0 > score_1) else 1
    rel_poses: jax.Array  # (..., 2, 4, 4) rel_k = cam k -> cam (1-k), identity on PnP failure
    pnp_success: jax.Array  # (..., 2) bool


def _check(pred1_pts, pred1_conf, pred2_pts, pred2_conf):
    p1 = jnp.asarray(pred1_pts, jnp.float32)
    p2 = jnp.asarray(pred2_pts, jnp.float32)
    c1 = jnp.asarray(pred1_conf, jnp.float32)
    c2 = jnp.asarray(pred2_conf, jnp.float32)
    if p1.ndim < 4 or p1.shape[-1] != 3 or p1.shape[-4] != 2:
        raise ValueError(f"pair_viewer: pred1_pts must be (..., 2, H, W, 3), got {p1.shape}")
    if p2.shape != p1.shape:
        raise ValueError(f"pair_viewer: pred2_pts {p2.shape} must match pred1_pts {p1.shape}")
    if c1.shape != p1.shape[:-1] or c2.shape != p1.shape[:-1]:
        raise ValueError(f"pair_viewer: confs must be {p1.shape[:-1]}, got {c1.shape} and {c2.shape}")
    return p1, c1, p2, c2


def pair_viewer_focals_scores(pred1_pts, pred1_conf, pred2_conf):
    """-> scores (..., 2), focals (..., 2) (Weiszfeld, pp = (W/2, H/2)), pp (2,)."""
    H, W = pred1_pts.shape[-3:-1]
    scores = jnp.mean(pred1_conf, (-2, -1)) * jnp.mean(pred2_conf, (-2, -1))
    flat = pred1_pts.reshape((-1, H, W, 3))
    pp = jnp.array([W / 2.0, H / 2.0], jnp.float32)
    f = _focal_jit(flat, jnp.broadcast_to(pp, (flat.shape[0], 2)), mode="weiszfeld")
    return scores, f.reshape(pred1_pts.shape[:-3]), pp


def cv2_pnp(pts3d, mask, focal, pp, iterations: int = 100, reproj_error: float = 5.0):
    """Official PairViewer PnP: cv2.solvePnPRansac SQPNP on the integer grid -> (c2w (4,4) float32, ok)."""
    import cv2

    pts3d = np.asarray(pts3d, np.float32)
    mask = np.asarray(mask, bool)
    H, W = pts3d.shape[:2]
    pixels = np.mgrid[:W, :H].T.astype(np.float32)  # (H, W, 2) = (x, y)
    f = float(focal)
    K = np.float32([(f, 0, float(pp[0])), (0, f, float(pp[1])), (0, 0, 1)])
    try:
        ok, rvec, tvec, _ = cv2.solvePnPRansac(
            pts3d[mask],
            pixels[mask],
            K,
            None,
            iterationsCount=iterations,
            reprojectionError=reproj_error,
            flags=cv2.SOLVEPNP_SQPNP,
        )
        if not ok:
            raise RuntimeError("PnP failed")
        Rm = cv2.Rodrigues(rvec)[0]
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = Rm, tvec[:, 0]
        return np.linalg.inv(w2c).astype(np.float32), True
    except Exception:  # the official code falls back to the identity on any failure (e.g. < 4 points)
        return np.eye(4, dtype=np.float32), False


def jax_pnp(pts3d, mask, focal, pp, key=None, options=None):
    """Pure-JAX PnP (:func:`monst3r_jax.geometry.pnp.fast_pnp`, ``options`` a ``PnPOptions`` or None for the
    defaults) with the PairViewer contract."""
    _, c2w, ok = fast_pnp(pts3d, focal, mask, pp=pp, key=key, options=options or PnPOptions())
    return c2w, ok


def _jax_pnp_vmapped(pts, masks, focals, pp):
    """The pure-JAX PnP over a batch (B, H, W, 3), (B, H, W), (B,) with one principal point (2,)."""
    def one(p, m, f):
        _, c2w, ok = fast_pnp(p, f, m, pp=pp, key=jax.random.key(0))
        return c2w, ok

    return jax.vmap(one)(pts, masks, focals)


# XLA:CPU without YNN/XNNPACK: 1.1-1.5x faster RANSAC (`python benchmarks/pnp.py --xla default,tuned`)
_jax_pnp_batched = tuned_jit(_jax_pnp_vmapped)


_focal_jit = jax.jit(estimate_focal_knowing_depth, static_argnames=("mode", "n_iter"))


def _pnp_all(pnp, pts, masks, focals, pp):
    """pts (B, H, W, 3), masks (B, H, W), focals (B,) -> c2w (B, 4, 4), ok (B,)."""
    if isinstance(pnp, str) and pnp == "jax":  # inside the caller's jit: no nested compiler options
        return (_jax_pnp_vmapped if isinstance(pts, jax.core.Tracer) else _jax_pnp_batched)(pts, masks, focals, pp)
    fn: Callable = cv2_pnp if isinstance(pnp, str) and pnp == "cv2" else pnp
    if not callable(fn):
        raise ValueError(f"pair_viewer: pnp must be 'jax', 'cv2' or a callable, got {pnp!r}")
    out = [fn(np.asarray(p), np.asarray(m), float(f), np.asarray(pp)) for p, m, f in zip(pts, masks, focals)]
    return jnp.asarray(np.stack([np.asarray(c) for c, _ in out]), jnp.float32), jnp.asarray([bool(o) for _, o in out])


def pair_viewer(pred1_pts, pred1_conf, pred2_pts, pred2_conf, pnp="jax", min_conf_thr: float = 3.0):
    """Two-view poses, intrinsics and depths (see the module docstring). Shapes (..., 2, H, W[, 3])."""
    p1, c1, p2, c2 = _check(pred1_pts, pred1_conf, pred2_pts, pred2_conf)
    if isinstance(pnp, str) and pnp == "jax" and not isinstance(p1, jax.core.Tracer):
        # one compiled program instead of ~20 eager ops (each traced and dispatched per call, and compiled
        # again in every new process); the self masks call this once per chunk of pairs
        return _pair_viewer_jit(p1, c1, p2, c2, min_conf_thr=float(min_conf_thr))
    batch = p1.shape[:-4]
    H, W = p1.shape[-3:-1]
    scores, focals, pp = pair_viewer_focals_scores(p1, c1, c2)

    # PnP of image k uses its points in camera (1-k): pred2 of edge (1-k, k) = index 1-k
    swap = lambda a: jnp.flip(a, axis=len(batch))  # index k <- 1-k
    pts_k = swap(p2)  # (..., 2, H, W, 3)
    im_conf = jnp.maximum(c1, swap(c2))  # (..., 2, H, W)
    masks = im_conf > min_conf_thr
    rel, ok = _pnp_all(pnp, pts_k.reshape(-1, H, W, 3), masks.reshape(-1, H, W), focals.reshape(-1), pp)
    rel = rel.reshape(batch + (2, 4, 4)).astype(jnp.float32)
    ok = ok.reshape(batch + (2,))

    world0 = scores[..., 0] > scores[..., 1]  # (...,)
    eye = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), batch + (4, 4))
    c2w_0 = jnp.where(world0[..., None, None], eye, rel[..., 0, :, :])
    c2w_1 = jnp.where(world0[..., None, None], rel[..., 1, :, :], eye)
    # depth of the non-world camera: its points seen from the world camera, moved into its own frame
    other_pts = jnp.where(world0[..., None, None, None], p2[..., 0, :, :, :], p2[..., 1, :, :, :])
    other_rel = jnp.where(world0[..., None, None], rel[..., 1, :, :], rel[..., 0, :, :])
    z_other = transform_points(pose_inverse(other_rel), other_pts)[..., 2]  # (..., H, W)
    d0 = jnp.where(world0[..., None, None], p1[..., 0, :, :, 2], z_other)
    d1 = jnp.where(world0[..., None, None], z_other, p1[..., 1, :, :, 2])
    K = intrinsics_matrix(focals, jnp.broadcast_to(pp, focals.shape + (2,)))
    return PairViewerResult(
        K=K,
        c2w=jnp.stack([c2w_0, c2w_1], axis=-3),
        depth=jnp.stack([d0, d1], axis=-3),
        focals=focals,
        scores=scores,
        world=jnp.where(world0, 0, 1).astype(jnp.int32),
        rel_poses=rel,
        pnp_success=ok,
    )


# XLA:CPU's older loop emitters for this program of many small fusions: ~40 % less compile CPU and ~85 % less
# compile memory than the MLIR fusion emitters (~50 vs ~370 MB: the cold process's peak), for ~10 ms more per call
# (`python benchmarks/compile_profile.py`)
_PV_CPU = {"xla_cpu_use_fusion_emitters": False}


@functools.partial(tuned_jit, static_argnames=("min_conf_thr",), extra_cpu_options=_PV_CPU, persist=True)
def _pair_viewer_jit(p1, c1, p2, c2, min_conf_thr):
    return pair_viewer(p1, c1, p2, c2, pnp="jax", min_conf_thr=min_conf_thr)
