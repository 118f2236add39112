"""Self-supervised dynamic masks from ego-motion vs optical flow (PIPELINE §5.6, official
``get_motion_mask_from_pairs``).

For each forward edge e < E/2 (its mirror is e + E/2, the make_pairs layout) a :func:`pair_viewer` gives
K, poses and depths of (i, j); the ego flows i->j and j->i are compared with the optical flows:
  err_i = ||ego_{i->j} - flow_ij[e]||_2,  err_j = ||ego_{j->i} - flow_ji[e]||_2   (per pixel, (H, W))
Each map is normalised on its own, then frame n's mask is mean(normalised maps of n) > 0.35, where n
collects err_i of the edges with i_e = n and err_j of those with j_e = n.

Normalisations (``normalise=``):
* ``'minmax'`` (official): (err - min) / (max - min). A handful of pointmap outliers sets the max, which
  makes the masks conservative (bench README §8.6: IoU 0.09-0.52 with the GT masks).
* ``'percentile'`` (robust variant, not official): (err - min) / (P_q - min) clipped to [0, 1], with P_q
  the ``q``-quantile (default 0.98) of the map, so the top 2% cannot set the scale.
* ``'conf'`` (robust, confidence-aware, not official): like 'percentile' but the quantile is taken only
  over pixels whose source-image confidence exceeds ``conf_thr`` (outliers mostly have low confidence).
A constant map (max = min) normalises to 0 instead of the official NaN.

The default (non-parity) alignment uses neither normalisation: percentile maps flag ~75 % static pixels on the
bench (precision 0.11-0.25). It uses ``align.masks.robust_self_masks`` (FB-checked, per-map-median thresholds,
vote) on the same PairViewer geometry, then ``align.masks.update_masks_global`` after the solve.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.geometry.egoflow import ego_flow
from monst3r_jax.geometry.pair_viewer import pair_viewer
from monst3r_jax.geometry.rotation import safe_norm

__all__ = [
    "flow_error_map",
    "minmax_normalise",
    "percentile_normalise",
    "normalise_error_maps",
    "dynamic_masks_from_errors",
    "MotionMasks",
    "motion_masks_from_pairs",
    "check_symmetric_edges",
]


def flow_error_map(ego, flow):
    """ego, flow (..., 2, H, W) -> (..., H, W) Euclidean end-point error (zero-safe gradient)."""
    ego = jnp.asarray(ego)
    flow = jnp.asarray(flow)
    if ego.shape != flow.shape or ego.ndim < 3 or ego.shape[-3] != 2:
        raise ValueError(f"flow_error_map: ego {ego.shape} and flow {flow.shape} must both be (..., 2, H, W)")
    return safe_norm(ego - flow, axis=-3)


def _scale(err, lo, hi):
    rng = hi - lo
    ok = rng > 0
    return jnp.where(ok, (err - lo) / jnp.where(ok, rng, 1.0), 0.0)


def minmax_normalise(err):
    """Official per-map min-max over the last two axes: (..., H, W) -> (..., H, W) in [0, 1]."""
    lo = jnp.min(err, axis=(-2, -1), keepdims=True)
    hi = jnp.max(err, axis=(-2, -1), keepdims=True)
    return _scale(err, lo, hi)


def percentile_normalise(err, q: float = 0.98, valid=None):
    """Robust per-map scaling: (err - min) / (quantile_q - min), clipped to [0, 1].

    ``valid`` (..., H, W) bool restricts the pixels the quantile is computed on (all pixels if None or if
    a map has no valid pixel).
    """
    err = jnp.asarray(err)
    lo = jnp.min(err, axis=(-2, -1), keepdims=True)
    if valid is None:
        hi = jnp.quantile(err, q, axis=(-2, -1), keepdims=True)
    else:
        valid = jnp.broadcast_to(jnp.asarray(valid, bool), err.shape)
        any_valid = jnp.any(valid, axis=(-2, -1), keepdims=True)
        masked = jnp.where(valid, err, jnp.nan)
        hi_v = jnp.nanquantile(jnp.where(any_valid, masked, err), q, axis=(-2, -1), keepdims=True)
        hi = hi_v
    return jnp.clip(_scale(err, lo, hi), 0.0, 1.0)


def normalise_error_maps(err, normalise: str = "minmax", q: float = 0.98, conf=None, conf_thr: float = 3.0):
    """Dispatch on ``normalise`` in {'minmax', 'percentile', 'conf'}; conf (..., H, W) for 'conf'."""
    if normalise == "minmax":
        return minmax_normalise(err)
    if normalise == "percentile":
        return percentile_normalise(err, q)
    if normalise == "conf":
        if conf is None:
            raise ValueError("normalise_error_maps: normalise='conf' needs conf (..., H, W)")
        return percentile_normalise(err, q, valid=jnp.asarray(conf) > conf_thr)
    raise ValueError(f"normalise_error_maps: normalise must be 'minmax', 'percentile' or 'conf', got {normalise!r}")


def dynamic_masks_from_errors(err_i, err_j, edges_fwd, n_frames: int, thr: float = 0.35):
    """Per-frame averaging + threshold.

    err_i, err_j: (P, H, W) normalised maps of the forward edges; edges_fwd: (P, 2) (i, j).
    Returns (masks (N, H, W) bool, mean maps (N, H, W), counts (N,)). A frame with no map gets mask False.
    """
    edges_fwd = np.asarray(edges_fwd)
    err_i = jnp.asarray(err_i)
    err_j = jnp.asarray(err_j)
    if err_i.shape != err_j.shape or err_i.ndim != 3 or edges_fwd.shape != (err_i.shape[0], 2):
        raise ValueError(
            f"dynamic_masks_from_errors: need err_i, err_j (P, H, W) and edges (P, 2); got {err_i.shape}, "
            f"{err_j.shape}, {edges_fwd.shape}"
        )
    sums = jax.ops.segment_sum(err_i, edges_fwd[:, 0], n_frames) + jax.ops.segment_sum(err_j, edges_fwd[:, 1], n_frames)
    counts = np.bincount(edges_fwd[:, 0], minlength=n_frames) + np.bincount(edges_fwd[:, 1], minlength=n_frames)
    cnt = jnp.asarray(counts, err_i.dtype)[:, None, None]
    mean = jnp.where(cnt > 0, sums / jnp.maximum(cnt, 1), 0.0)
    return (mean > thr) & (cnt > 0), mean, jnp.asarray(counts)


def check_symmetric_edges(edges) -> np.ndarray:
    """Validate the make_pairs layout (edge e + E/2 = reverse of edge e); returns the (E/2, 2) forward edges."""
    edges = np.asarray(edges)
    if edges.ndim != 2 or edges.shape[1] != 2 or len(edges) % 2:
        raise ValueError(f"motion masks: edges must be (E, 2) with E even, got {edges.shape}")
    half = len(edges) // 2
    if not np.array_equal(edges[half:], edges[:half, ::-1]):
        bad = int(np.argmax(np.any(edges[half:] != edges[:half, ::-1], axis=1)))
        raise ValueError(
            f"motion masks: edge {half + bad} = {tuple(edges[half + bad])} is not the reverse of edge {bad} = "
            f"{tuple(edges[bad])} (need the symmetrised make_pairs layout)"
        )
    return edges[:half]


@functools.partial(jax.jit, static_argnames=("normalise", "q", "conf_thr"))
def _pair_errors(K, T, D, fij, fji, conf_i, conf_j, normalise, q, conf_thr):
    """Pair-viewer outputs (B, 2, ...) and flows (B, 2, H, W) -> normalised err_i, err_j (B, H, W)."""
    ego_ij = ego_flow(D[:, 0], K[:, 0], K[:, 1], T[:, 0], T[:, 1])
    ego_ji = ego_flow(D[:, 1], K[:, 1], K[:, 0], T[:, 1], T[:, 0])
    ei = normalise_error_maps(flow_error_map(ego_ij, fij), normalise, q, conf=conf_i, conf_thr=conf_thr)
    ej = normalise_error_maps(flow_error_map(ego_ji, fji), normalise, q, conf=conf_j, conf_thr=conf_thr)
    return ei, ej


class MotionMasks(NamedTuple):
    masks: jax.Array  # (N, H, W) bool dynamic masks
    mean_error: jax.Array  # (N, H, W) mean normalised error
    err_i: jax.Array | None  # (E/2, H, W) normalised maps (if keep_maps)
    err_j: jax.Array | None
    K: jax.Array  # (E/2, 2, 3, 3) pair-viewer intrinsics (i, j)
    c2w: jax.Array  # (E/2, 2, 4, 4) pair-viewer poses (one of them is I)
    focals: jax.Array  # (E/2, 2)


def motion_masks_from_pairs(
    pred1_pts,
    pred1_conf,
    pred2_pts,
    pred2_conf,
    edges,
    flow_ij,
    flow_ji,
    n_frames: int,
    thr: float = 0.35,
    pnp="jax",
    normalise: str = "minmax",
    q: float = 0.98,
    conf_thr: float = 3.0,
    chunk: int = 8,
    keep_maps: bool = True,
    min_conf_thr: float = 3.0,
) -> MotionMasks:
    """Whole-graph motion masks. pred*: (E, H, W[, 3]); flows (E, 2, H, W) (flow_ij[e]: i_e -> j_e)."""
    fwd = check_symmetric_edges(edges)
    half = len(fwd)
    p1 = np.asarray(pred1_pts)
    E, H, W = p1.shape[:3]
    if E != 2 * half:
        raise ValueError(f"motion masks: {E} predictions for {2 * half} edges")
    flow_ij = np.asarray(flow_ij)
    flow_ji = np.asarray(flow_ji)
    if flow_ij.shape != (E, 2, H, W) or flow_ji.shape != (E, 2, H, W):
        raise ValueError(f"motion masks: flows must be ({E}, 2, {H}, {W}), got {flow_ij.shape}, {flow_ji.shape}")
    c1, p2, c2 = (np.asarray(a) for a in (pred1_conf, pred2_pts, pred2_conf))

    sums = jnp.zeros((n_frames, H, W), jnp.float32)
    maps_i, maps_j, Ks, poses, focals = [], [], [], [], []
    for s in range(0, half, chunk):
        n = min(chunk, half - s)
        # pad the last chunk (repeat its last edge) so every chunk has the same shapes: one compilation
        e = np.minimum(np.arange(s, s + chunk), half - 1)
        # (B, 2, ...): index 0 = edge (i, j), 1 = its mirror (j, i)
        pv = pair_viewer(
            *(np.stack([a[e], a[e + half]], axis=1) for a in (p1, c1, p2, c2)), pnp=pnp, min_conf_thr=min_conf_thr
        )
        # conf of the source image of each map: conf_i of edge (i, j) / of edge (j, i)
        ei, ej = _pair_errors(
            pv.K, pv.c2w, pv.depth, flow_ij[e], flow_ji[e], c1[e], c1[e + half], normalise, q, conf_thr
        )
        e, ei, ej = e[:n], ei[:n], ej[:n]
        sums = sums + jax.ops.segment_sum(ei, fwd[e, 0], n_frames) + jax.ops.segment_sum(ej, fwd[e, 1], n_frames)
        if keep_maps:
            maps_i.append(ei)
            maps_j.append(ej)
        Ks.append(pv.K[:n])
        poses.append(pv.c2w[:n])
        focals.append(pv.focals[:n])
    counts = np.bincount(fwd[:, 0], minlength=n_frames) + np.bincount(fwd[:, 1], minlength=n_frames)
    cnt = jnp.asarray(counts, jnp.float32)[:, None, None]
    mean = jnp.where(cnt > 0, sums / jnp.maximum(cnt, 1.0), 0.0)
    return MotionMasks(
        masks=(mean > thr) & (cnt > 0),
        mean_error=mean,
        err_i=jnp.concatenate(maps_i) if keep_maps else None,
        err_j=jnp.concatenate(maps_j) if keep_maps else None,
        K=jnp.concatenate(Ks),
        c2w=jnp.concatenate(poses),
        focals=jnp.concatenate(focals),
    )
