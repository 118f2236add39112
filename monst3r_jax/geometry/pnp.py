"""PnP-RANSAC in pure JAX (jit-compiled, vmappable over pairs, same code on CPU/GPU/TPU).

Replaces ``cv2.solvePnPRansac(..., reprojectionError=5, flags=SOLVEPNP_SQPNP)`` as used by the official
``fast_pnp`` (MST init, PIPELINE §5.8 step 4) and the PairViewer (§5.7).

Algorithm (fixed shapes throughout):
1. Points that are masked out or non-finite are dropped. World points are centred and scaled to unit RMS
   radius (float32 conditioning; statistics from the sample of step 3), pixels become normalised image
   coordinates ``(pixel - pp) / f``.
2. ``num_hypotheses`` samples of 4 distinct valid points (inverse-CDF over the mask, PRNG key);
   P3P on the first three (up to 4 roots in fixed slots, :mod:`pnp_p3p`), the 4th point picks the root.
3. One sample of max(score_points, refine_points) valid points is drawn (all points when P is smaller).
   Every hypothesis is scored by its inlier count (reprojection error < ``threshold`` px, points behind
   the camera are outliers) on the first ``score_points`` of them, so the cost does not grow with the
   image size; with more than 16 hypotheses, all are first scored on score_points / 8 and the best 16
   then on all score_points (preemptive RANSAC).
4. The best hypothesis is refined ``refine_rounds`` times on its inliers within the sample: damped
   Gauss-Newton / Levenberg-Marquardt (analytic fixed-step solver by default, or
   ``optimistix.least_squares``) on the pixel reprojection error (or on SQPnP's object-space error, the
   cost cv2 refits its inliers with), re-scoring after each round; a round is kept unless it lost more
   than half of the inliers (a diverged fit). The final inlier set and count are computed on all points.
   Defaults chosen on all 1160 bench pairs at 144x256 and 288x512 (BENCHMARKS.md, PnP section): 1024
   refit points were as accurate as 2048 or 4096 for a third less time; 3 rounds of 2 steps (one more
   re-selection of the inliers than 2 of 3) had the lower 288x512 rotation p90; the object cost had
   3-6 % larger translation errors.

Mapping to OpenCV: one cv2 RANSAC iteration = one minimal-model hypothesis (as we read OpenCV's
solvepnp.cpp: EPnP on 5 points for the SQPNP flag), followed by an SQPnP refit on all final inliers;
here one hypothesis = one P3P(+1) sample, followed by the LM refit. With the same count our minimal
sample is smaller (4 vs 5 points), so the chance of an outlier-free sample is higher. cv2 also stops
early when its confidence (0.99) is reached; we always run the fixed count.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.geometry.pnp_p3p import p3p
from monst3r_jax.geometry.pnp_refine import (
    count_inliers,
    inlier_mask,
    mask_index,
    refine_inliers_gn,
    refine_pose,
    refine_pose_gn,
    sample_masked,
    select_ranked,
)

__all__ = ["PnPResult", "pnp_ransac", "fast_pnp", "jitted_fast_pnp", "focal_candidates", "DEFAULT_PNP_HYPOTHESES"]

DEFAULT_PNP_HYPOTHESES = 128
MIN_PNP_POINTS = 4
_PREEMPT_KEEP = 16  # hypotheses that survive the first (ns / 8 points) scoring round
_PREEMPT_MIN_POINTS = 32  # no preemption when ns / 8 would be fewer points than this
_HI = jax.lax.Precision.HIGHEST  # full fp32 on GPU/TPU as well


class PnPResult(NamedTuple):
    """Output of :func:`pnp_ransac` (a pytree; batched leading axes under vmap).

    w2c: (4, 4) world-to-camera ``[R | t]`` (cv2's rvec/tvec); c2w: (4, 4) its inverse, the camera-to-world
    pose of the camera that sees the points (what the official fast_pnp returns). Identity on failure.
    num_inliers: () int32 inliers of the returned pose (0 on failure); inliers: (P,) bool;
    success: () bool.
    """

    w2c: jax.Array
    c2w: jax.Array
    num_inliers: jax.Array
    inliers: jax.Array
    success: jax.Array


def _distinct_ranks(key, n, k: int, shape):
    """(shape + (k,)) int32 distinct ranks in [0, n) (requires n >= k; garbage but in range otherwise)."""
    keys = jax.random.split(key, k)
    out = []
    for i in range(k):
        r = jax.random.randint(keys[i], shape, 0, jnp.maximum(n - i, 1))
        # shift past the already chosen ranks in increasing order -> uniform over the remaining ranks
        if out:
            prev = jnp.sort(jnp.stack(out, axis=-1), axis=-1)
            for j in range(i):
                r = r + (r >= prev[..., j])
        out.append(r)
    return jnp.minimum(jnp.stack(out, axis=-1), jnp.maximum(n - 1, 0))


def _pose4(R, t):
    T = jnp.concatenate([R, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], R.dtype), T.shape[:-2] + (1, 4))
    return jnp.concatenate([T, bottom], axis=-2)


def _check_inputs(points, pixels, mask):
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"pnp_ransac: points must be (P, 3), got {tuple(points.shape)}")
    P = points.shape[0]
    if pixels.shape != (P, 2):
        raise ValueError(f"pnp_ransac: pixels must be (P, 2) = ({P}, 2), got {tuple(pixels.shape)}")
    if mask.shape != (P,):
        raise ValueError(f"pnp_ransac: mask must be (P,) = ({P},), got {tuple(mask.shape)}")


def pnp_ransac(
    points,
    pixels,
    mask,
    focal,
    pp,
    key,
    num_hypotheses: int = DEFAULT_PNP_HYPOTHESES,
    threshold: float = 5.0,
    refine: bool = True,
    score_points: int = 1024,
    refine_points: int = 1024,
    refine_rounds: int = 3,
    refine_steps: int = 2,
    refine_solver: str = "gn",
    refine_cost: str = "pixel",
    refine_min_keep: float = 0.5,
    min_inliers: int = MIN_PNP_POINTS,
) -> PnPResult:
    """Robust pose of a pinhole camera from 3D-2D correspondences (one problem; use jax.vmap for batches).

    Args:
      points: (P, 3) world (reference-frame) points.
      pixels: (P, 2) pixel coordinates (x = column, y = row) of each point.
      mask: (P,) bool, the correspondences that may be used (non-finite points are dropped as well).
      focal: scalar focal length in pixels (square pixels).
      pp: (2,) principal point (cx, cy).
      key: jax PRNG key for the hypotheses.
      num_hypotheses: fixed RANSAC hypothesis count (static).
      threshold: inlier reprojection threshold in pixels (cv2's reprojectionError).
      refine: LM refinement of the best hypothesis on its inliers (static).
      score_points / refine_points: static caps on the points used to rank hypotheses / in each LM fit.
      refine_rounds / refine_steps: LM rounds (each followed by re-scoring) and (max) LM steps per round.
      refine_solver: "gn" (fixed-step analytic LM, default, fast) or "optimistix"
        (``optimistix.least_squares`` Gauss-Newton on the same residual; slower on CPU).
      refine_cost: "pixel" (reprojection error, default) or "object" (SQPnP's object-space error, what cv2
        refits on its inliers). See the module docstring for the measurements.
      refine_min_keep: a refinement round is kept when it keeps at least this fraction of the inliers
        (static float). 1.0 = never lose an inlier (the former rule: it rejected good refits that dropped
        a few near-threshold points); the default 0.5 only rejects diverged fits.
      min_inliers: success requires at least this many inliers (and >= 4 valid points).
    Returns:
      :class:`PnPResult` (w2c and c2w, identity when success is False; never NaN).
    """
    points = jnp.asarray(points)
    dtype = points.dtype if jnp.issubdtype(points.dtype, jnp.floating) else jnp.float32
    points = points.astype(dtype)
    pixels = jnp.asarray(pixels).astype(dtype)
    mask = jnp.asarray(mask).astype(bool)
    _check_inputs(points, pixels, mask)
    if refine_solver not in ("gn", "optimistix"):
        raise ValueError(f"pnp_ransac: refine_solver must be 'gn' or 'optimistix', got {refine_solver!r}")
    if refine_cost not in ("pixel", "object"):
        raise ValueError(f"pnp_ransac: refine_cost must be 'pixel' or 'object', got {refine_cost!r}")
    P = points.shape[0]
    focal = jnp.asarray(focal, dtype)
    pp = jnp.broadcast_to(jnp.asarray(pp, dtype), (2,))

    # Full-resolution passes read the (P, 3) / (P, 2) inputs directly: the validity test here and the final
    # inlier mask (one fused loop over the columns). Transposing to (3, P) first cost more than both.
    valid = mask & jnp.all(jnp.isfinite(points), -1) & jnp.all(jnp.isfinite(pixels), -1)
    valid = valid & jnp.isfinite(focal) & (focal > 0)
    vindex = mask_index(valid)
    n_valid = vindex.count
    fs = jnp.where(n_valid > 0, focal, 1.0)
    thr = jnp.asarray(threshold, dtype) / fs
    k_hyp, k_score = jax.random.split(key)

    # One sample of valid points serves the normalisation, the hypothesis ranking (its first score_points)
    # and the refinement (all of it); only the final inlier count touches every point again. The sample is
    # structure-of-arrays (3, S) / (2, S): contiguous rows are much faster on CPU (see pnp_refine).
    n_sample = max(score_points, refine_points if refine else 0)
    if P > n_sample:
        sidx = sample_masked(k_score, valid, (n_sample,), vindex)
        Xs, Us, vs = points[sidx].T, pixels[sidx].T, valid[sidx]
        ns = score_points
    else:  # small problem: use every point for both
        Xs, Us, vs = points.T, pixels.T, valid
        ns = P
    Xs, Us = jnp.where(vs, Xs, 0.0), jnp.where(vs, Us, 0.0)
    # normalisation (float32 conditioning): centred, unit RMS radius; undone on the translation at the end
    nv = jnp.maximum(jnp.sum(vs), 1).astype(dtype)
    mu = jnp.sum(Xs, 1) / nv
    xs = jnp.where(vs, Xs - mu[:, None], 0.0)
    sig = jnp.sqrt(jnp.sum(xs * xs) / nv)
    sig = jnp.where(sig > 0, sig, 1.0)
    xs = xs / sig  # (3, S)
    ms = (Us - pp[:, None]) / fs  # (2, S)

    # hypotheses: 4 distinct valid points each
    ranks = _distinct_ranks(k_hyp, n_valid, 4, (num_hypotheses,))  # (N, 4)
    idx = select_ranked(vindex, ranks)
    xs4 = (points[idx] - mu) / sig  # (N, 4, 3)
    ms4 = (pixels[idx] - pp) / fs  # (N, 4, 2)
    ok4 = jnp.all(jnp.isfinite(xs4), (-2, -1)) & jnp.all(jnp.isfinite(ms4), (-2, -1))
    xs4, ms4 = jnp.where(ok4[:, None, None], xs4, 0.0), jnp.where(ok4[:, None, None], ms4, 0.0)
    bear = jnp.concatenate([ms4, jnp.ones_like(ms4[..., :1])], -1)
    bear = bear / jnp.linalg.norm(bear, axis=-1, keepdims=True)
    # one Newton polish suffices for a hypothesis (the refit follows); 3 cost 25% more P3P time, same accuracy
    Rs, ts, oks = p3p(bear[:, :3], xs4[:, :3], newton_steps=1)  # (N, 4, 3, 3), (N, 4, 3), (N, 4)

    # the 4th point picks the root (smallest reprojection error, in front of the camera)
    c4 = jnp.einsum("nsij,nj->nsi", Rs, xs4[:, 3], precision=_HI) + ts  # (N, 4, 3)
    z4 = c4[..., 2]
    e4 = jnp.sum((c4[..., :2] - z4[..., None] * ms4[:, None, 3]) ** 2, -1) / jnp.maximum(z4, 1e-12) ** 2
    e4 = jnp.where(oks & ok4[:, None] & (z4 > 0) & jnp.isfinite(e4), e4, jnp.inf)
    slot = jnp.argmin(e4, axis=-1)
    R_h = jnp.take_along_axis(Rs, slot[:, None, None, None], 1)[:, 0]
    t_h = jnp.take_along_axis(ts, slot[:, None, None], 1)[:, 0]
    ok_h = jnp.isfinite(jnp.min(e4, -1))

    if num_hypotheses > _PREEMPT_KEEP and ns >= 8 * _PREEMPT_MIN_POINTS:
        # preemptive scoring (Nister 2005): every hypothesis on the first ns/8 sample points, the best
        # _PREEMPT_KEEP of those on all ns: scoring stops growing with the count (same accuracy, 1160 bench pairs)
        s1 = jnp.where(ok_h, count_inliers(R_h, t_h, xs[:, :ns // 8], ms[:, :ns // 8], vs[:ns // 8], thr), -1)
        top = jax.lax.top_k(s1, _PREEMPT_KEEP)[1]
        s2 = jnp.where(ok_h[top], count_inliers(R_h[top], t_h[top], xs[:, :ns], ms[:, :ns], vs[:ns], thr), -1)
        best, best_score = top[jnp.argmax(s2)], jnp.max(s2)
    else:
        scores = jnp.where(ok_h, count_inliers(R_h, t_h, xs[:, :ns], ms[:, :ns], vs[:ns], thr), -1)
        best, best_score = jnp.argmax(scores), jnp.max(scores)
    R, t = R_h[best], t_h[best]

    if refine and refine_solver == "gn" and refine_cost == "pixel":  # default: fused passes, same arithmetic
        R, t, _, _ = refine_inliers_gn(R, t, xs, ms, vs, thr, fs, rounds=refine_rounds, steps=refine_steps,
                                       min_keep=refine_min_keep)
    elif refine:
        w = inlier_mask(R, t, xs, ms, vs, thr)
        cnt = jnp.sum(w, dtype=jnp.int32)
        for _ in range(refine_rounds):
            if refine_solver == "gn":
                R2, t2, ok2 = refine_pose_gn(R, t, xs, ms, w.astype(dtype), fs, steps=refine_steps,
                                             cost=refine_cost)
            else:
                R2, t2, ok2 = refine_pose(R, t, xs, ms, w.astype(dtype), fs, max_steps=2 * refine_steps,
                                          cost=refine_cost)
            w2 = inlier_mask(R2, t2, xs, ms, vs, thr)
            cnt2 = jnp.sum(w2, dtype=jnp.int32)
            # keep the refit unless it diverged (cv2 keeps its inlier refit unconditionally). Requiring
            # cnt2 >= cnt (refine_min_keep=1, the former rule) rejected refits that only dropped a few
            # near-threshold points, leaving the raw P3P pose: +1-2% rotation error vs cv2 on the bench
            take = ok2 & (cnt >= 6) & (cnt2 >= refine_min_keep * cnt)
            R, t = jnp.where(take, R2, R), jnp.where(take, t2, t)
            w, cnt = jnp.where(take, w2, w), jnp.where(take, cnt2, cnt)

    # back to world units: c = R (x - mu) / sig + t  (up to the camera-frame scale sig) -> t_w = sig t - R mu
    t_world = sig * t - jnp.matmul(R, mu, precision=_HI)
    # final inliers on all points, column views of the (P, 3) / (P, 2) inputs (XLA fuses them into one loop)
    cols = (points[:, 0], points[:, 1], points[:, 2])
    inl = inlier_mask(R, t_world, cols, ((pixels[:, 0] - pp[0]) / fs, (pixels[:, 1] - pp[1]) / fs), valid, thr)
    cnt = jnp.sum(inl, dtype=jnp.int32)
    success = (n_valid >= MIN_PNP_POINTS) & (cnt >= min_inliers) & (best_score >= 0)
    success = success & jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t_world))
    eye = jnp.eye(3, dtype=dtype)
    R = jnp.where(success, R, eye)
    t_world = jnp.where(success, t_world, 0.0)
    return PnPResult(
        w2c=_pose4(R, t_world),
        c2w=_pose4(R.T, -jnp.matmul(R.T, t_world, precision=_HI)),
        num_inliers=jnp.where(success, cnt, 0),
        inliers=inl & success,
        success=success,
    )


def focal_candidates(H: int, W: int, num: int = 21) -> np.ndarray:
    """The official focal search grid: geomspace(S/2, 3S, 21) with S = max(H, W)."""
    S = max(H, W)
    return np.geomspace(S / 2, 3 * S, num)


def fast_pnp(
    pts3d,
    focal,
    mask,
    pp=None,
    key=None,
    niter: int = DEFAULT_PNP_HYPOTHESES,
    threshold: float = 5.0,
    **kwargs,
):
    """Official ``fast_pnp`` semantics in JAX: pose (and optionally focal) of the camera seeing ``pts3d``.

    Args:
      pts3d: (H, W, 3) points of this image in the reference (world) frame.
      focal: scalar focal in pixels, or None to search ``focal_candidates(H, W)`` (21 values) and keep the
        one with most inliers (first one on ties, like the official strict ``>``).
      mask: (H, W) bool (the official code uses conf > 3).
      pp: (2,) principal point, default (W/2, H/2) (dust3r grid convention, integer pixel centres).
      key: PRNG key (default ``jax.random.key(0)``; the same samples are used for every focal).
      niter: our hypothesis count (one P3P+1 sample each; see the module docstring for the mapping to cv2
        iterations). The official 10 cv2 iterations only work because the pointmaps have few outliers; on
        the bench pairs (benchmarks/pnp.py) 10 and 100 give the same accuracy as cv2 with the same count,
        and the cost barely depends on it, so the default (128) keeps a margin for harder inputs
        (P(outlier-free 4-point sample) = 0.24 at 30% outliers -> failure chance 1e-15).
      kwargs: forwarded to :func:`pnp_ransac`.
    Returns:
      (focal (), c2w (4, 4), success ()): identity c2w when unsuccessful (the official code returns None).
    """
    pts3d = jnp.asarray(pts3d)
    if pts3d.ndim != 3 or pts3d.shape[-1] != 3:
        raise ValueError(f"fast_pnp: pts3d must be (H, W, 3), got {tuple(pts3d.shape)}")
    H, W = pts3d.shape[:2]
    mask = jnp.asarray(mask)
    if mask.shape != (H, W):
        raise ValueError(f"fast_pnp: mask must be (H, W) = ({H}, {W}), got {tuple(mask.shape)}")
    dtype = pts3d.dtype if jnp.issubdtype(pts3d.dtype, jnp.floating) else jnp.float32
    key = jax.random.key(0) if key is None else key
    pp = jnp.array([W / 2.0, H / 2.0], dtype) if pp is None else jnp.asarray(pp, dtype)
    yy, xx = jnp.meshgrid(jnp.arange(H, dtype=dtype), jnp.arange(W, dtype=dtype), indexing="ij")
    pixels = jnp.stack([xx, yy], -1).reshape(-1, 2)
    pts = pts3d.reshape(-1, 3).astype(dtype)
    msk = mask.reshape(-1)

    def run(f):
        return pnp_ransac(pts, pixels, msk, f, pp, key, num_hypotheses=niter, threshold=threshold, **kwargs)

    if focal is None:
        cands = jnp.asarray(focal_candidates(H, W), dtype)
        res = jax.vmap(run)(cands)
        b = jnp.argmax(res.num_inliers)  # failures have 0 inliers
        return cands[b], res.c2w[b], res.success[b]
    res = run(jnp.asarray(focal, dtype))
    return jnp.asarray(focal, dtype), res.c2w, res.success


@functools.cache
def jitted_fast_pnp(search_focal: bool = False, batched: bool = False):
    """:func:`fast_pnp` jitted once per process (compiled once per shape) with the package's XLA:CPU options
    (``monst3r_jax.jit.compiler_options``: 1.1-1.5x faster RANSAC); op-by-op dispatch would cost more than
    the solve. Call as ``fn(pts3d, mask, key)`` (``search_focal``) or ``fn(pts3d, mask, key, focal)``;
    ``batched``: vmapped over the leading axis of pts3d, mask and key (one focal for all)."""
    from monst3r_jax.jit import compiler_options

    if search_focal:
        fn, axes = (lambda p, m, k: fast_pnp(p, None, m, key=k)), (0, 0, 0)
    else:
        fn, axes = (lambda p, m, k, f: fast_pnp(p, f, m, key=k)), (0, 0, 0, None)
    return jax.jit(jax.vmap(fn, in_axes=axes) if batched else fn, compiler_options=compiler_options())
