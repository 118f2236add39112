"""Which residual mode is the static scene (default mode): the pairwise cameras as the arbiter.

The global mask update (`align.masks.update_masks_global`) takes the pixels that agree with the solved camera for
the static scene. When the self masks miss a mover that covers a large part of the frame, the first solve's flow
term follows the mover instead: the solved camera then agrees with the mover, which becomes the low-residual mode,
and the background the high one, so the update marks the static scene or nothing (tuning scene
val21_rotate_large: 98 % of the low mode's pixels on the mover, IoU 0.000).

Each pair's PairViewer camera (`align.masks.pair_geometries`) comes from the network's pointmaps alone, not from
the flow: the second pointmap is frame j at time j in camera i, so the PnP of every pixel, the mover's included,
gives the camera. It is noisier than the global solution but does not follow the mover. Per directed map
(source n, target m, offset <= ``max_offset``, FB-consistent pixels as in `align.masks`):

* ``e_glob``, ``e_pair``: ‖F_cam − F_est‖ with the global geometry and with the pair's own;
* two modes: Otsu's split of log e_glob (`geometry.median.otsu_log`) with separability eta > ``bimodal``, each
  mode with at least ``min_valid`` pixels;
* ``r = log(median e_pair over the low mode / median e_pair over the high mode)``: below 0 where the pairwise
  camera agrees with the low mode (the global camera is on the background), above 0 where it agrees with the high
  mode (the global camera followed the mover).

The clip is **flipped** when it has at least ``min_maps`` two-mode maps and the median of their r is above
log(``flip_ratio``). Then the mover is the global low mode: per frame, the fraction of its two-mode maps whose
low mode holds the pixel, box-filtered (``smooth``), above ``vote``, opened (``open_iters``) as in
`align.masks`; `align.api.global_align` then solves again from the init with it masked, and the usual mask update
ORs it into the self masks (the corrected camera's residual test alone can miss it: val21 IoU 0.007, with it 0.773).

``flip_ratio`` = 1.5 and ``min_maps`` = 8 were chosen on the tuning half of the validation set (`data.validation`,
its extra scenes included) and the three shared bench scenes, from the default alignment's first-solve states
(`benchmarks/masks_validation.py --state-dir`): median r over the two-mode maps +0.89 on the one flipped scene
(val21), at most -0.10 on the 13 others (val02, 4 maps) and -0.20 on the shared scenes (room_orbit);
log 1.5 = 0.41 is midway. ``bimodal`` is `align.masks.GlobalMaskConfig.bimodal`; the vote and clean-up are the
global update's.

Memory: every (·, H, W) intermediate is per chunk of ``chunk`` edges; the accumulators are (N, H, W)."""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.ndimage import map_coordinates

from monst3r_jax.geometry.egoflow import ego_flow
from monst3r_jax.geometry.median import masked_median_nonneg, otsu_log
from monst3r_jax.geometry.motion import check_symmetric_edges, flow_error_map

__all__ = ["BackgroundConfig", "BackgroundCheck", "check_background"]


@dataclasses.dataclass(frozen=True)
class BackgroundConfig:
    flip_ratio: float = 1.5  # median PairViewer residual ratio (low mode / high mode) above which a clip is flipped
    min_maps: int = 8  # fewer two-mode maps: no decision (not flipped)
    bimodal: float = 0.7  # Otsu separability of log e_glob above which a map has two modes
    floor: float = 0.5  # px: the Otsu histogram's reference (GlobalMaskConfig.min_flow_scale)
    fb_thr: float = 1.0  # px: forward-backward consistency threshold of the optical flow
    min_valid: int = 100  # pixels each mode needs for the map to count
    max_offset: int = 5  # largest |j - i| used (per frame at least its nearest maps)
    vote: float = 0.5  # mover score threshold
    smooth: int = 5  # box filter size of the score (odd)
    open_iters: int = 2  # 3x3 opening of the thresholded mover mask
    chunk: int = 4  # edges per jitted chunk

    def __post_init__(self):
        if not self.flip_ratio > 0 or self.min_maps < 1 or not 0 < self.bimodal < 1 or not self.floor > 0:
            raise ValueError(f"BackgroundConfig: need flip_ratio > 0, min_maps >= 1, 0 < bimodal < 1, floor > 0; "
                             f"got {self}")
        if self.smooth < 1 or self.smooth % 2 == 0 or self.open_iters < 0 or self.chunk < 1:
            raise ValueError(f"BackgroundConfig: need an odd smooth >= 1, open_iters >= 0, chunk >= 1; got {self}")


class BackgroundCheck(NamedTuple):
    flipped: bool  # the global camera followed a mover
    log_ratio: float  # median r over the two-mode maps (nan when there are none)
    n_two_mode: int  # directed maps with two residual modes
    mover: np.ndarray  # (N, H, W) bool: the global low mode (all False unless flipped)


def _one_map(D_n, K_n, K_m, T_n, T_m, pD_n, pK_n, pK_m, pT_n, pT_m, f_nm, f_mn, cfg: BackgroundConfig):
    """One directed map, all (H, W) / (3, 3) / (4, 4) / (2, H, W); global geometry, then the pair's.
    Returns (two-mode flag, r, valid (H, W) bool, low mode (H, W) bool)."""
    H, W = D_n.shape
    ys, xs = jnp.meshgrid(jnp.arange(H, dtype=D_n.dtype), jnp.arange(W, dtype=D_n.dtype), indexing="ij")
    x2, y2 = xs + f_nm[0], ys + f_nm[1]
    back = jnp.stack([map_coordinates(f_mn[c], [y2, x2], order=1, mode="nearest") for c in range(2)])
    fb = jnp.sqrt(jnp.sum((f_nm + back) ** 2, axis=0))
    inside = (x2 >= 0) & (x2 <= W - 1) & (y2 >= 0) & (y2 <= H - 1)
    valid = (fb < cfg.fb_thr) & inside & (D_n > 0) & (pD_n > 0)
    e_glob = flow_error_map(ego_flow(D_n, K_n, K_m, T_n, T_m), f_nm)
    e_pair = flow_error_map(ego_flow(pD_n, pK_n, pK_m, pT_n, pT_m), f_nm)
    thr, eta = otsu_log(e_glob, valid, cfg.floor)
    low, high = valid & (e_glob <= thr), valid & (e_glob > thr)
    r = jnp.log(jnp.maximum(masked_median_nonneg(e_pair, low), 1e-6)
                / jnp.maximum(masked_median_nonneg(e_pair, high), 1e-6))
    two = (eta > cfg.bimodal) & (jnp.sum(low) >= cfg.min_valid) & (jnp.sum(high) >= cfg.min_valid)
    return two, jnp.where(two, r, jnp.nan), valid, low


@functools.partial(jax.jit, static_argnames=("cfg", "n_frames"))
def _chunk(acc, glob, pair, fij, fji, ids, w, cfg: BackgroundConfig, n_frames: int):
    """One chunk of B forward edges: acc = (low-mode votes, two-mode valid maps) (N, H, W) += the chunk's.
    glob = (D (N, H, W), K (N, 3, 3), T (N, 4, 4)); pair = PairGeometry arrays (P, ...); ids (3, B) int32: edge
    rows, frames i, frames j; w (2, B) the directions' weights. Returns (acc, r (2, B), two-mode (2, B))."""
    D, K, T = glob
    e, ei, ej = ids
    pDi, pDj, pKi, pKj, pTi, pTj = (a[e] for a in pair)
    f1, f2 = fij[e].astype(jnp.float32), fji[e].astype(jnp.float32)
    one = jax.vmap(functools.partial(_one_map, cfg=cfg))
    two_i, r_i, v_i, l_i = one(D[ei], K[ei], K[ej], T[ei], T[ej], pDi, pKi, pKj, pTi, pTj, f1, f2)
    two_j, r_j, v_j, l_j = one(D[ej], K[ej], K[ei], T[ej], T[ei], pDj, pKj, pKi, pTj, pTi, f2, f1)
    wi = (w[0] * two_i)[:, None, None]
    wj = (w[1] * two_j)[:, None, None]
    num = acc[0] + jax.ops.segment_sum(l_i * wi, ei, n_frames) + jax.ops.segment_sum(l_j * wj, ej, n_frames)
    den = acc[1] + jax.ops.segment_sum(v_i * wi, ei, n_frames) + jax.ops.segment_sum(v_j * wj, ej, n_frames)
    return (num, den), jnp.stack([r_i, r_j]), jnp.stack([two_i, two_j]) & (w > 0)


def _window_counts(n: int, k: int) -> np.ndarray:
    """(n,) in-range samples of a centred k-window."""
    i = np.arange(n)
    return (np.minimum(i + k // 2, n - 1) - np.maximum(i - k // 2, 0) + 1).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _mover_mask(num, den, counts, cfg: BackgroundConfig):
    """(N, H, W) vote fractions -> smoothed, thresholded, opened mover mask (align.masks' clean-up); counts
    (H, W): the box filter's in-image samples (an argument: XLA would constant-fold a box sum of a constant)."""
    score = jnp.where(den > 0, num / jnp.maximum(den, 1.0), 0.0)
    k = cfg.smooth
    if k > 1:
        pad = [(0, 0), (k // 2, k // 2), (k // 2, k // 2)]
        score = jax.lax.reduce_window(score, 0.0, jax.lax.add, (1, k, k), (1, 1, 1), pad) / counts
    x = (score > cfg.vote).astype(jnp.float32)
    for op, init in [(jax.lax.min, 1.0)] * cfg.open_iters + [(jax.lax.max, 0.0)] * cfg.open_iters:
        x = jax.lax.reduce_window(x, init, op, (1, 3, 3), (1, 1, 1), "SAME")
    return x > 0.5


def check_background(c2w, K, depths, flow_ij, flow_ji, edges, geometry,
                     cfg: BackgroundConfig | None = None) -> BackgroundCheck:
    """Did the global solution follow a mover? c2w (N, 4, 4), K (N, 3, 3) (or (3, 3)), depths (N, H, W) of the
    global solution; flows (E, 2, H, W) of edges (E, 2) in the symmetrised make_pairs layout (edge e + E/2 =
    reverse of e); geometry: `align.masks.PairGeometry` of the E/2 forward edges (each pair's PairViewer)."""
    from monst3r_jax.align.masks import directed_maps

    cfg = cfg or BackgroundConfig()
    D = jnp.asarray(depths, jnp.float32)
    if D.ndim != 3:
        raise ValueError(f"check_background: depths must be (N, H, W), got {D.shape}")
    N, H, W = D.shape
    Km = jnp.broadcast_to(jnp.asarray(K, jnp.float32), (N, 3, 3))
    T = jnp.asarray(c2w, jnp.float32)
    if T.shape != (N, 4, 4):
        raise ValueError(f"check_background: c2w must be ({N}, 4, 4), got {T.shape}")
    fwd = check_symmetric_edges(edges)
    half = len(fwd)
    fij, fji = np.asarray(flow_ij)[:half], np.asarray(flow_ji)[:half]
    if fij.shape != (half, 2, H, W) or fji.shape != (half, 2, H, W):
        raise ValueError(f"check_background: flows must be ({2 * half}, 2, {H}, {W}), got {np.shape(flow_ij)}")
    if np.shape(geometry.depth_i) != (half, H, W):
        raise ValueError(f"check_background: geometry depths {np.shape(geometry.depth_i)}, need ({half}, {H}, {W})")
    idx, use_i, use_j = directed_maps(fwd, N, cfg.max_offset)
    pair = tuple(jnp.asarray(a, jnp.float32) for a in geometry)
    fij_d, fji_d = jnp.asarray(fij), jnp.asarray(fji)
    acc = (jnp.zeros((N, H, W), jnp.float32), jnp.zeros((N, H, W), jnp.float32))
    rs, twos = [], []
    B = cfg.chunk
    for s in range(0, len(idx), B):
        sl = np.arange(s, s + B)
        real = sl < len(idx)
        sl = np.minimum(sl, len(idx) - 1)  # pad the last chunk (weight 0) so every chunk compiles once
        e = idx[sl]
        ids = np.stack([e, fwd[e, 0], fwd[e, 1]]).astype(np.int32)
        w = np.stack([use_i[sl] & real, use_j[sl] & real]).astype(np.float32)
        acc, r, two = _chunk(acc, (D, Km, T), pair, fij_d, fji_d, ids, w, cfg, N)
        rs.append(np.asarray(r))
        twos.append(np.asarray(two))
    r, two = np.concatenate(rs, 1), np.concatenate(twos, 1)
    n_two = int(two.sum())
    ratio = float(np.median(r[two])) if n_two else float("nan")
    flipped = n_two >= cfg.min_maps and ratio > np.log(cfg.flip_ratio)
    counts = np.outer(_window_counts(H, cfg.smooth), _window_counts(W, cfg.smooth))
    mover = np.asarray(_mover_mask(*acc, counts, cfg)) if flipped else np.zeros((N, H, W), bool)
    return BackgroundCheck(flipped=bool(flipped), log_ratio=ratio, n_two_mode=n_two, mover=mover)
