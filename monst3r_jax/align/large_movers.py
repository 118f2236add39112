"""Large movers in the self masks (default mode): the pairwise cameras' two residual modes.

The robust self masks (`align.masks.robust_self_masks`) test each pixel against a map's static residual scale, the
median of its residuals. A mover over half of a map's FB-consistent pixels (a large box is textured and its flow
consistent, the walls beside it often not) puts that median inside the mover's own residual mode: the map flags
nothing, the self masks miss the mover, the first solve's flow term follows it, and the global update
(`align.masks.update_masks_global`) then takes the mover for the background (tuning scenes val21 / val24 / val25,
a large mover under a rotating / static camera: IoU 0.000 / 0.005 / 0.002).

Each pair's PairViewer camera (`align.masks.pair_geometries`) comes from the network's pointmaps alone, not from the
flow: the second pointmap is frame j at time j in camera i, so the PnP of every pixel, the mover's included, gives
the camera. With it, a large mover is the upper of two residual modes whatever its share. Per directed map
(source n, target m, offset <= ``max_offset``, FB-consistent pixels as in `align.masks`), e = ‖F_cam − F_est‖ with
the pair's own geometry and Otsu's split of log e (`geometry.median.otsu_log`): the map has **two modes** where the
separability eta is above ``bimodal`` and each mode holds ``min_valid`` pixels.

A clip has a **large mover** when at least ``min_maps`` maps and a share ``large_share`` of its maps have two modes;
then the mover is the upper mode: per frame, the fraction of its two-mode maps whose upper mode holds the pixel,
box-filtered (``smooth``), above ``vote``, opened (``open_iters``) as in `align.masks`, and
`align.stages.prepare_flow_and_masks` ORs it into the self masks. Where movers are small, the upper mode is mostly
the residuals' tail (a third of the pixels on the tuning scenes with small, thin or several movers), hence the
share test.

``large_share`` = 0.5 was chosen on the tuning half of the validation set (`data.validation`, its extra large-mover
scenes included) and the three shared bench scenes, from the default alignment's states
(`benchmarks/masks_validation.py --state-dir`): the share of two-mode maps is 0.54-1.00 on its eight large-mover
scenes (val12, val20-26) and 0.19-0.40 on its nine others and the shared scenes (0.25-0.33); 0.5 lies between.
``bimodal`` is `align.masks.GlobalMaskConfig.bimodal`; the vote and clean-up are the global update's.

Memory: every (·, H, W) intermediate is per chunk of ``chunk`` edges; the accumulators are (N, H, W)."""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.ndimage import map_coordinates

from monst3r_jax.align.masks import directed_maps, padded_chunks
from monst3r_jax.geometry.egoflow import ego_flow
from monst3r_jax.geometry.median import otsu_log
from monst3r_jax.geometry.motion import check_symmetric_edges, flow_error_map

__all__ = ["LargeMoverConfig", "LargeMover", "large_mover_masks"]


@dataclasses.dataclass(frozen=True)
class LargeMoverConfig:
    large_share: float = 0.5  # share of two-mode maps above which a clip has a large mover
    min_maps: int = 8  # fewer two-mode maps: no large mover
    bimodal: float = 0.7  # Otsu separability of log e above which a map has two modes
    floor: float = 0.5  # px: the Otsu histogram's reference (GlobalMaskConfig.min_flow_scale)
    fb_thr: float = 1.0  # px: forward-backward consistency threshold of the optical flow
    min_valid: int = 100  # pixels each mode needs for the map to count
    max_offset: int = 5  # largest |j - i| used (per frame at least its nearest maps)
    vote: float = 0.5  # mover score threshold
    smooth: int = 5  # box filter size of the score (odd)
    open_iters: int = 2  # 3x3 opening of the thresholded mover mask
    chunk: int = 4  # edges per jitted chunk

    def __post_init__(self):
        if not 0 < self.large_share <= 1 or self.min_maps < 1 or not 0 < self.bimodal < 1 or not self.floor > 0:
            raise ValueError(f"LargeMoverConfig: need 0 < large_share <= 1, min_maps >= 1, 0 < bimodal < 1, "
                             f"floor > 0; got {self}")
        if self.smooth < 1 or self.smooth % 2 == 0 or self.open_iters < 0 or self.chunk < 1:
            raise ValueError(f"LargeMoverConfig: need an odd smooth >= 1, open_iters >= 0, chunk >= 1; got {self}")


class LargeMover(NamedTuple):
    found: bool  # the clip has a large mover
    share: float  # share of the used directed maps with two residual modes
    n_two_mode: int  # directed maps with two residual modes
    mask: np.ndarray  # (N, H, W) bool: the upper mode's vote (all False unless found)


def _one_map(D_n, K_n, K_m, T_n, T_m, f_nm, f_mn, cfg: LargeMoverConfig):
    """One directed map with the pair's own geometry, all (H, W) / (3, 3) / (4, 4) / (2, H, W).
    Returns (two-mode flag, valid (H, W) bool, upper mode (H, W) bool)."""
    H, W = D_n.shape
    ys, xs = jnp.meshgrid(jnp.arange(H, dtype=D_n.dtype), jnp.arange(W, dtype=D_n.dtype), indexing="ij")
    x2, y2 = xs + f_nm[0], ys + f_nm[1]
    back = jnp.stack([map_coordinates(f_mn[c], [y2, x2], order=1, mode="nearest") for c in range(2)])
    fb = jnp.sqrt(jnp.sum((f_nm + back) ** 2, axis=0))
    inside = (x2 >= 0) & (x2 <= W - 1) & (y2 >= 0) & (y2 <= H - 1)
    valid = (fb < cfg.fb_thr) & inside & (D_n > 0)
    e = flow_error_map(ego_flow(D_n, K_n, K_m, T_n, T_m), f_nm)
    thr, eta = otsu_log(e, valid, cfg.floor)
    high = valid & (e > thr)
    n_high = jnp.sum(high)
    two = (eta > cfg.bimodal) & (n_high >= cfg.min_valid) & (jnp.sum(valid) - n_high >= cfg.min_valid)
    return two, valid, high


@functools.partial(jax.jit, static_argnames=("cfg", "n_frames"))
def _chunk(acc, pair, fij, fji, ids, w, cfg: LargeMoverConfig, n_frames: int):
    """One chunk of B forward edges: acc = (upper-mode votes, two-mode valid maps) (N, H, W) += the chunk's.
    pair = PairGeometry arrays (P, ...); ids (3, B) int32: edge rows, frames i, frames j; w (2, B) the
    directions' weights. Returns (acc, two-mode flags (2, B) of the weighted directions)."""
    e, ei, ej = ids
    Di, Dj, Ki, Kj, Ti, Tj = (a[e] for a in pair)
    f1, f2 = fij[e].astype(jnp.float32), fji[e].astype(jnp.float32)
    one = jax.vmap(functools.partial(_one_map, cfg=cfg))
    two_i, v_i, h_i = one(Di, Ki, Kj, Ti, Tj, f1, f2)
    two_j, v_j, h_j = one(Dj, Kj, Ki, Tj, Ti, f2, f1)
    wi = (w[0] * two_i)[:, None, None]
    wj = (w[1] * two_j)[:, None, None]
    num = acc[0] + jax.ops.segment_sum(h_i * wi, ei, n_frames) + jax.ops.segment_sum(h_j * wj, ej, n_frames)
    den = acc[1] + jax.ops.segment_sum(v_i * wi, ei, n_frames) + jax.ops.segment_sum(v_j * wj, ej, n_frames)
    return (num, den), jnp.stack([two_i, two_j]) & (w > 0)


def _window_counts(n: int, k: int) -> np.ndarray:
    """(n,) in-range samples of a centred k-window."""
    i = np.arange(n)
    return (np.minimum(i + k // 2, n - 1) - np.maximum(i - k // 2, 0) + 1).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _mover_mask(num, den, counts, cfg: LargeMoverConfig):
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


def large_mover_masks(flow_ij, flow_ji, edges, n_frames: int, geometry,
                      cfg: LargeMoverConfig | None = None) -> LargeMover:
    """The upper residual mode of the pairwise cameras, where most maps have two modes. Flows (E, 2, H, W) of
    edges (E, 2) in the symmetrised make_pairs layout (edge e + E/2 = reverse of e); geometry: the
    `align.masks.PairGeometry` of the E/2 forward edges (each pair's PairViewer, its world one of the two)."""
    cfg = cfg or LargeMoverConfig()
    fwd = check_symmetric_edges(edges)
    half = len(fwd)
    depth = np.shape(geometry.depth_i)
    if len(depth) != 3 or depth[0] != half:
        raise ValueError(f"large_mover_masks: geometry depths {depth}, need ({half}, H, W)")
    H, W = depth[1:]
    fij, fji = np.asarray(flow_ij)[:half], np.asarray(flow_ji)[:half]
    if fij.shape != (half, 2, H, W) or fji.shape != (half, 2, H, W):
        raise ValueError(f"large_mover_masks: flows must be ({2 * half}, 2, {H}, {W}), got {np.shape(flow_ij)}")
    idx, use_i, use_j = directed_maps(fwd, n_frames, cfg.max_offset)
    pair = tuple(jnp.asarray(a, jnp.float32) for a in geometry)
    m = int(np.max(idx)) + 1  # the flows the maps use, in their stored dtype
    fij_d, fji_d = jnp.asarray(fij[:m]), jnp.asarray(fji[:m])
    acc = (jnp.zeros((n_frames, H, W), jnp.float32), jnp.zeros((n_frames, H, W), jnp.float32))
    twos = []
    B = cfg.chunk
    for sl, real in padded_chunks(len(idx), B):
        e = idx[sl]
        ids = np.stack([e, fwd[e, 0], fwd[e, 1]]).astype(np.int32)
        w = np.stack([use_i[sl] & real, use_j[sl] & real]).astype(np.float32)
        acc, two = _chunk(acc, pair, fij_d, fji_d, ids, w, cfg, n_frames)
        twos.append(np.asarray(two))
    n_two = int(np.concatenate(twos, 1).sum())
    share = n_two / max(int(use_i.sum() + use_j.sum()), 1)
    found = n_two >= cfg.min_maps and share >= cfg.large_share
    counts = np.outer(_window_counts(H, cfg.smooth), _window_counts(W, cfg.smooth))
    mask = np.asarray(_mover_mask(*acc, counts, cfg)) if found else np.zeros((n_frames, H, W), bool)
    return LargeMover(found=bool(found), share=float(share), n_two_mode=n_two, mask=mask)
