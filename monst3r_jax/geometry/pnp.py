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
   The defaults (`PnPOptions`) were chosen on every bench pair at 144x256 and 288x512
   (`python benchmarks/pnp.py --pairs 0 --repeats 1 [--upsample 2] --kw "{...}"`): 1024 refit points were
   as accurate as 2048 or 4096 for a third less time; 3 rounds of 2 steps had the lower 288x512 rotation p90;
   the object cost had 3-6 % larger translation errors.

Mapping to OpenCV: one cv2 RANSAC iteration = one minimal-model hypothesis (as we read OpenCV's
solvepnp.cpp: EPnP on 5 points for the SQPNP flag), followed by an SQPnP refit on all final inliers;
here one hypothesis = one P3P(+1) sample, followed by the LM refit. With the same count our minimal
sample is smaller (4 vs 5 points), so the chance of an outlier-free sample is higher. cv2 also stops
early when its confidence (0.99) is reached; we always run the fixed count.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.geometry.pnp_p3p import p3p
from monst3r_jax.geometry.pnp_refine import count_inliers, inlier_mask, refine_inliers
from monst3r_jax.geometry.pnp_sample import distinct_ranks, mask_index, sample_masked, select_ranked
from monst3r_jax.jit import compiler_options

__all__ = ["DEFAULT_PNP_HYPOTHESES", "PnPOptions", "PnPResult", "fast_pnp", "focal_candidates", "jitted_fast_pnp",
           "pnp_ransac"]

DEFAULT_PNP_HYPOTHESES = 128
MIN_PNP_POINTS = 4
_PREEMPT_KEEP = 16  # hypotheses that survive the first (ns / 8 points) scoring round
_PREEMPT_MIN_POINTS = 32  # no preemption when ns / 8 would be fewer points than this
_HI = jax.lax.Precision.HIGHEST  # full fp32 on GPU/TPU as well


@dataclasses.dataclass(frozen=True)
class PnPOptions:
    """The static settings of :func:`pnp_ransac` (frozen, hashable: one jit key).

    num_hypotheses: fixed RANSAC hypothesis count. threshold: inlier reprojection threshold in pixels
    (cv2's reprojectionError). refine: LM refinement of the best hypothesis on its inliers.
    score_points / refine_points: caps on the points used to rank hypotheses / in each LM fit.
    refine_rounds / refine_steps: LM rounds (each followed by re-scoring) and (max) LM steps per round.
    refine_solver: "gn" (fixed-step analytic LM, fast) or "optimistix" (``optimistix.least_squares``
    Gauss-Newton on the same residual; slower on the CPU). refine_cost: "pixel" (reprojection error) or
    "object" (SQPnP's object-space error, what cv2 refits its inliers on). refine_min_keep: a refinement round
    is kept when it keeps at least this fraction of the inliers (1.0 = never lose one; the default only
    rejects diverged fits). min_inliers: success requires at least this many inliers (and >= 4 valid points).
    """

    num_hypotheses: int = DEFAULT_PNP_HYPOTHESES
    threshold: float = 5.0
    refine: bool = True
    score_points: int = 1024
    refine_points: int = 1024
    refine_rounds: int = 3
    refine_steps: int = 2
    refine_solver: str = "gn"
    refine_cost: str = "pixel"
    refine_min_keep: float = 0.5
    min_inliers: int = MIN_PNP_POINTS

    def __post_init__(self):
        if self.refine_solver not in ("gn", "optimistix"):
            raise ValueError(f"PnPOptions: refine_solver must be 'gn' or 'optimistix', got {self.refine_solver!r}")
        if self.refine_cost not in ("pixel", "object"):
            raise ValueError(f"PnPOptions: refine_cost must be 'pixel' or 'object', got {self.refine_cost!r}")
        for name in ("num_hypotheses", "score_points", "refine_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"PnPOptions: {name} must be >= 1, got {getattr(self, name)}")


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


class _Sample(NamedTuple):
    """The normalised point sample of one problem: xs (3, S) centred unit-RMS points, ms (2, S) normalised
    image coordinates, vs (S,) bool; ns: how many of them rank the hypotheses (static); mu (3,), sig ():
    the normalisation."""

    xs: jax.Array
    ms: jax.Array
    vs: jax.Array
    ns: int
    mu: jax.Array
    sig: jax.Array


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


def _sample(points, pixels, valid, vindex, pp, fs, key, opts: PnPOptions) -> _Sample:
    """One sample of valid points for the normalisation, the hypothesis ranking (its first score_points) and
    the refinement (all of it); only the final inlier count touches every point again. Structure-of-arrays
    (3, S) / (2, S): contiguous rows are much faster on the CPU (see pnp_refine)."""
    P = points.shape[0]
    n_sample = max(opts.score_points, opts.refine_points if opts.refine else 0)
    if P > n_sample:
        sidx = sample_masked(key, valid, (n_sample,), vindex)
        Xs, Us, vs = points[sidx].T, pixels[sidx].T, valid[sidx]
        ns = opts.score_points
    else:  # small problem: use every point for both
        Xs, Us, vs = points.T, pixels.T, valid
        ns = P
    Xs, Us = jnp.where(vs, Xs, 0.0), jnp.where(vs, Us, 0.0)
    # normalisation (float32 conditioning): centred, unit RMS radius; undone on the translation at the end
    nv = jnp.maximum(jnp.sum(vs), 1).astype(points.dtype)
    mu = jnp.sum(Xs, 1) / nv
    xs = jnp.where(vs, Xs - mu[:, None], 0.0)
    sig = jnp.sqrt(jnp.sum(xs * xs) / nv)
    sig = jnp.where(sig > 0, sig, 1.0)
    return _Sample(xs / sig, (Us - pp[:, None]) / fs, vs, ns, mu, sig)


def _hypotheses(points, pixels, vindex, pp, fs, smp: _Sample, key, num: int):
    """``num`` P3P poses from 4 distinct valid points each, the 4th picking the root: R (N, 3, 3), t (N, 3)
    in the normalised frame, ok (N,) bool."""
    ranks = distinct_ranks(key, vindex.count, 4, (num,))  # (N, 4)
    idx = select_ranked(vindex, ranks)
    xs4 = (points[idx] - smp.mu) / smp.sig  # (N, 4, 3)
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
    return R_h, t_h, jnp.isfinite(jnp.min(e4, -1))


def _best(R_h, t_h, ok_h, smp: _Sample, thr):
    """The hypothesis with most inliers on the ranking points -> (index (), its score ()). With more than
    _PREEMPT_KEEP hypotheses, preemptive (Nister 2005): all on the first ns / 8 points, the best _PREEMPT_KEEP
    of those on all ns, so scoring stops growing with the count (same accuracy on the bench pairs)."""
    xs, ms, vs, ns = smp.xs, smp.ms, smp.vs, smp.ns
    if R_h.shape[0] > _PREEMPT_KEEP and ns >= 8 * _PREEMPT_MIN_POINTS:
        s1 = jnp.where(ok_h, count_inliers(R_h, t_h, xs[:, :ns // 8], ms[:, :ns // 8], vs[:ns // 8], thr), -1)
        top = jax.lax.top_k(s1, _PREEMPT_KEEP)[1]
        s2 = jnp.where(ok_h[top], count_inliers(R_h[top], t_h[top], xs[:, :ns], ms[:, :ns], vs[:ns], thr), -1)
        return top[jnp.argmax(s2)], jnp.max(s2)
    scores = jnp.where(ok_h, count_inliers(R_h, t_h, xs[:, :ns], ms[:, :ns], vs[:ns], thr), -1)
    return jnp.argmax(scores), jnp.max(scores)


def pnp_ransac(points, pixels, mask, focal, pp, key, options: PnPOptions = PnPOptions()) -> PnPResult:
    """Robust pose of a pinhole camera from 3D-2D correspondences (one problem; use jax.vmap for batches).

    Args:
      points: (P, 3) world (reference-frame) points.
      pixels: (P, 2) pixel coordinates (x = column, y = row) of each point.
      mask: (P,) bool, the correspondences that may be used (non-finite points are dropped as well).
      focal: scalar focal length in pixels (square pixels).
      pp: (2,) principal point (cx, cy).
      key: jax PRNG key for the hypotheses.
      options: :class:`PnPOptions` (static; see the module docstring for the measurements behind them).
    Returns:
      :class:`PnPResult` (w2c and c2w, identity when success is False; never NaN).
    """
    if not isinstance(options, PnPOptions):
        raise TypeError(f"pnp_ransac: options must be a PnPOptions, got {type(options).__name__}")
    points = jnp.asarray(points)
    dtype = points.dtype if jnp.issubdtype(points.dtype, jnp.floating) else jnp.float32
    points = points.astype(dtype)
    pixels = jnp.asarray(pixels).astype(dtype)
    mask = jnp.asarray(mask).astype(bool)
    _check_inputs(points, pixels, mask)
    focal = jnp.asarray(focal, dtype)
    pp = jnp.broadcast_to(jnp.asarray(pp, dtype), (2,))

    # Full-resolution passes read the (P, 3) / (P, 2) inputs directly: the validity test here and the final
    # inlier mask (one fused loop over the columns). Transposing to (3, P) first cost more than both.
    valid = mask & jnp.all(jnp.isfinite(points), -1) & jnp.all(jnp.isfinite(pixels), -1)
    valid = valid & jnp.isfinite(focal) & (focal > 0)
    vindex = mask_index(valid)
    n_valid = vindex.count
    fs = jnp.where(n_valid > 0, focal, 1.0)
    thr = jnp.asarray(options.threshold, dtype) / fs
    k_hyp, k_score = jax.random.split(key)
    smp = _sample(points, pixels, valid, vindex, pp, fs, k_score, options)
    R_h, t_h, ok_h = _hypotheses(points, pixels, vindex, pp, fs, smp, k_hyp, options.num_hypotheses)
    best, best_score = _best(R_h, t_h, ok_h, smp, thr)
    R, t = R_h[best], t_h[best]
    if options.refine:
        R, t, _, _ = refine_inliers(R, t, smp.xs, smp.ms, smp.vs, thr, fs, solver=options.refine_solver,
                                    cost=options.refine_cost, rounds=options.refine_rounds,
                                    steps=options.refine_steps, min_keep=options.refine_min_keep)

    # back to world units: c = R (x - mu) / sig + t  (up to the camera-frame scale sig) -> t_w = sig t - R mu
    t_world = smp.sig * t - jnp.matmul(R, smp.mu, precision=_HI)
    # final inliers on all points, column views of the (P, 3) / (P, 2) inputs (XLA fuses them into one loop)
    cols = (points[:, 0], points[:, 1], points[:, 2])
    inl = inlier_mask(R, t_world, cols, ((pixels[:, 0] - pp[0]) / fs, (pixels[:, 1] - pp[1]) / fs), valid, thr)
    cnt = jnp.sum(inl, dtype=jnp.int32)
    success = (n_valid >= MIN_PNP_POINTS) & (cnt >= options.min_inliers) & (best_score >= 0)
    success = success & jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t_world))
    R = jnp.where(success, R, jnp.eye(3, dtype=dtype))
    t_world = jnp.where(success, t_world, 0.0)
    return PnPResult(w2c=_pose4(R, t_world), c2w=_pose4(R.T, -jnp.matmul(R.T, t_world, precision=_HI)),
                     num_inliers=jnp.where(success, cnt, 0), inliers=inl & success, success=success)


def focal_candidates(H: int, W: int, num: int = 21) -> np.ndarray:
    """The official focal search grid: geomspace(S/2, 3S, 21) with S = max(H, W)."""
    S = max(H, W)
    return np.geomspace(S / 2, 3 * S, num)


def fast_pnp(pts3d, focal, mask, pp=None, key=None, options: PnPOptions = PnPOptions()):
    """Official ``fast_pnp`` semantics in JAX: pose (and optionally focal) of the camera seeing ``pts3d``.

    Args:
      pts3d: (H, W, 3) points of this image in the reference (world) frame.
      focal: scalar focal in pixels, or None to search ``focal_candidates(H, W)`` (21 values) and keep the
        one with most inliers (first one on ties, like the official strict ``>``).
      mask: (H, W) bool (the official code uses conf > 3).
      pp: (2,) principal point, default (W/2, H/2) (dust3r grid convention, integer pixel centres).
      key: PRNG key (default ``jax.random.key(0)``; the same samples are used for every focal).
      options: :class:`PnPOptions` for :func:`pnp_ransac`. Its ``num_hypotheses`` is our count for the
        official ``niter`` (one P3P+1 sample each; see the module docstring for the mapping to cv2
        iterations). The official 10 cv2 iterations only work because the pointmaps have few outliers; on
        the bench pairs (`python benchmarks/pnp.py --iters 10,100`) 10 and 100 give the same accuracy as cv2
        with the same count, and the cost barely depends on it, so the default (128) keeps a margin for
        harder inputs (P(outlier-free 4-point sample) = 0.24 at 30% outliers -> failure chance 1e-15).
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
        return pnp_ransac(pts, pixels, msk, f, pp, key, options)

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
    if search_focal:
        fn, axes = (lambda p, m, k: fast_pnp(p, None, m, key=k)), (0, 0, 0)
    else:
        fn, axes = (lambda p, m, k, f: fast_pnp(p, f, m, key=k)), (0, 0, 0, None)
    return jax.jit(jax.vmap(fn, in_axes=axes) if batched else fn, compiler_options=compiler_options())
