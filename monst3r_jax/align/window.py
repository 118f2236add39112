"""Window-wise global alignment for long videos (PIPELINE §5.11 "window-wise" and "prev_video_results").

Windows (official rule, ``window_plan``): overlap = int(ws * ratio), stride = ws - overlap, starts =
range(0, N - ws + 1, stride) plus N - ws when (N - ws) is not a multiple of the stride. Window w covers
[start, start + ws); frames [start, opt_start) are FROZEN (pose and depths) at the values the previous
windows gave them and [opt_start, end) are optimised, with opt_start = start + overlap, except the last
window, which optimises from the previous window's end. Window 0 optimises all its frames and the shared
focal; later windows hold the focal. Only edges with both ends inside the window are used. Deviation:
N < ws (the official code breaks) runs one window over all frames.

Initialisation: the MST init runs once on the whole graph (as the official). What differs by mode:

* ``parity=True`` (Adam only): the official behaviour: new frames keep their MST values even though the
  frozen frames have moved, pair poses are the MST ones copied for every window, and the pair-scale
  normaliser is the constant of the global MST pair poses (norm_pw_scale off inside the window).
* default: the new frames' MST values are moved by the Sim(3) that maps the frozen frames' MST world points
  onto their solved world points (conf-weighted Procrustes), and each window's pair poses are re-fitted by
  Procrustes of pred1 onto the window's current world points, so the window starts self-consistent.

Pair-scale gauge. With frozen frames the world scale is fixed, so the pair scales' common factor is a
physical unknown: such windows run with norm_pw_scale off (the exact objective) for both solvers; the LM
(``lm_schur.lm_direction``) then leaves the common log-scale free (it holds sigma_0 only while no depth is
frozen). Windows without frozen frames keep the official normalisation (geometric mean 0.5).

Continuation (``prev_output``): the last K = int(ws * ratio) frames of a previous output folder are frames
0..K-1 of ``pairs`` (the official prepends them to the new clip); their pose, depth and focal (mean of fx,
fy over the rows) are preset and frozen in every window, the focal too. The result reports exactly the
folder's values for them (the solver only sees their float32 encoding).
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.mst import image_confidence, mst_init
from monst3r_jax.align.objective import loss_report, make_align_data, objective
from monst3r_jax.align.pairs_io import PairsData
from monst3r_jax.align.params import (
    BASE_SCALE,
    FOCAL_BREAK,
    AlignParams,
    cam_to_world,
    encode_params,
    encode_rigid,
    freeze_mask,
)
from monst3r_jax.geometry.procrustes import rigid_points_registration
from monst3r_jax.geometry.rotation import rotmat_to_quat_xyzw, signed_log1p


class Window(NamedTuple):
    start: int  # first frame of the window
    opt_start: int  # frames [start, opt_start) frozen, [opt_start, end) optimised
    end: int  # one past the last frame


def window_overlap(window_size: int, overlap_ratio: float) -> int:
    """Overlap in frames, int(ws * ratio) as the official (float product, truncated)."""
    return int(window_size * overlap_ratio)


def window_plan(n_frames: int, window_size: int, overlap_ratio: float, n_prev: int = 0) -> list[Window]:
    """Windows over ``n_frames`` frames (module docstring). ``n_prev`` frames at the start are preset (frozen
    in window 0 too, official prev_video_results)."""
    if window_size < 2:
        raise ValueError(f"window_size must be >= 2, got {window_size}")
    if not 0.0 <= overlap_ratio < 1.0:
        raise ValueError(f"window_overlap_ratio must be in [0, 1), got {overlap_ratio}")
    if n_frames < 1:
        raise ValueError(f"window_plan: need at least one frame, got {n_frames}")
    if not 0 <= n_prev < min(window_size, n_frames):
        raise ValueError(f"window_plan: {n_prev} preset frames must be fewer than the window size {window_size} "
                         f"and the {n_frames} frames")
    ov = window_overlap(window_size, overlap_ratio)
    if n_frames <= window_size:
        return [Window(0, n_prev, n_frames)]
    stride = window_size - ov
    starts = list(range(0, n_frames - window_size + 1, stride))
    if (n_frames - window_size) % stride != 0:
        starts.append(n_frames - window_size)
    out = []
    for k, s in enumerate(starts):
        e = s + window_size
        if k == 0:
            o = n_prev
        elif k == len(starts) - 1:
            o = out[-1].end
        else:
            o = s + ov
        out.append(Window(s, o, e))
    return out


def sub_pairs(pairs: PairsData, start: int, end: int) -> tuple[PairsData, np.ndarray]:
    """Pairs with both frames in [start, end), re-indexed to 0..end-start-1. Returns (pairs, edge ids (E_w,))."""
    ed = pairs.edges
    keep = np.flatnonzero((ed[:, 0] >= start) & (ed[:, 0] < end) & (ed[:, 1] >= start) & (ed[:, 1] < end))
    if keep.size == 0:
        raise ValueError(f"window [{start}, {end}) has no pair with both frames inside it")

    def take(a):
        return None if a is None else a[keep]

    sub = PairsData(edges=(ed[keep] - start).astype(np.int32), pts1=pairs.pts1[keep], conf1=pairs.conf1[keep],
                    pts2=pairs.pts2[keep], conf2=pairs.conf2[keep], images=pairs.images[start:end],
                    flow_ij=take(pairs.flow_ij), flow_ji=take(pairs.flow_ji),
                    dynamic_masks=None if pairs.dynamic_masks is None else pairs.dynamic_masks[start:end],
                    meta=pairs.meta)
    return sub, keep


# ----------------------------------------------------------------------------- geometry helpers (numpy f64)


def _world_points(c2w, depth, f):
    """(K,4,4), (K,H,W), scalar focal -> (K,H,W,3) world points (pp = (W/2, H/2), integer grid)."""
    k, h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    cam = np.stack([(u - w / 2) / f * depth, (v - h / 2) / f * depth, depth], -1)
    return np.einsum("kij,khwj->khwi", c2w[:, :3, :3], cam) + c2w[:, None, None, :3, 3]


_batched_procrustes = jax.jit(jax.vmap(rigid_points_registration))


def _pair_fit(sub: PairsData, world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-edge Sim(3) of pred1 onto world points of frame i, conf1-weighted -> s (E,), R (E,3,3), T (E,3)."""
    e = sub.n_edges
    h, w = sub.hw
    s, R, T = _batched_procrustes(jnp.asarray(sub.pts1.reshape(e, h * w, 3)),
                                  jnp.asarray(world[sub.edges[:, 0]].reshape(e, h * w, 3), jnp.float32),
                                  jnp.asarray(sub.conf1.reshape(e, -1)))
    return np.asarray(s, np.float64), np.asarray(R, np.float64), np.asarray(T, np.float64)


def _encode_pw(R, T, s) -> np.ndarray:
    """(E,3,3), (E,3), (E,) pair similarity -> (E, 8) official pair parameters (un-normalised scale)."""
    q = np.asarray(rotmat_to_quat_xyzw(jnp.asarray(R, jnp.float32)))
    T = jnp.asarray(T / s[:, None], jnp.float32)
    return np.concatenate([q, np.asarray(signed_log1p(T)), np.log(s)[:, None].astype(np.float32)], -1)


def _decode(poses, log_depth, focals):
    c2w = np.asarray(cam_to_world(AlignParams(jnp.zeros((1, 8)), jnp.asarray(log_depth), jnp.asarray(poses),
                                              jnp.asarray(focals))), np.float64)
    return c2w, np.exp(np.asarray(log_depth, np.float64)), float(np.exp(np.asarray(focals)[0] / FOCAL_BREAK))


# ----------------------------------------------------------------------------- the driver


@dataclasses.dataclass
class _State:
    """Global parameter arrays (official encoding, float32): solved frames are copied verbatim between windows."""
    poses: np.ndarray  # (N, 7)
    log_depth: np.ndarray  # (N, H, W)
    focals: np.ndarray  # (1,)


def global_align_windowed(pairs: PairsData, config: AlignConfig | None = None, window_size: int | None = None,
                          overlap_ratio: float | None = None, solver: str | None = None, parity: bool = False,
                          dynamic_masks: np.ndarray | None = None, flow_backend=None, lm_iters: int | None = None,
                          progress: bool = True, clean: bool = True, update_masks: bool = True,
                          prev_output=None, keep_windows: bool = False,
                          init_params: AlignParams | None = None, lm_config=None):
    """Window-wise alignment (module docstring) -> ``api.AlignResult`` over all frames.

    Args:
      window_size, overlap_ratio: default ``config.window_size`` / ``config.window_overlap_ratio``.
      prev_output: a previous output folder (``outputs.read_output_folder``); its last int(ws * ratio) frames
        are frames 0..K-1 of ``pairs`` (the images must match) and are preset + frozen.
      keep_windows: store every window's solved parameters in ``history['window_params']``.
      init_params: whole-graph initial parameters instead of the MST init (tests, warm starts).
      lm_config: ``lm.LMConfig`` for every window (default ``LMConfig()``).
    history: 'windows' (list of (start, opt_start, end)), 'solver' (per-window solver info).
    """
    from monst3r_jax.align.api import AlignResult, _global_mask_update, prepare_flow_and_masks

    cfg = config or AlignConfig()
    ws = cfg.window_size if window_size is None else int(window_size)
    ratio = cfg.window_overlap_ratio if overlap_ratio is None else float(overlap_ratio)
    solver = solver or ("adam" if parity else "lm")
    if solver not in ("adam", "lm"):
        raise ValueError(f"solver must be 'adam' or 'lm', got {solver!r}")
    if parity and solver != "adam":
        raise ValueError("window-wise parity mode reproduces the official Adam loop: use solver='adam'")
    if not cfg.shared_focal:
        raise NotImplementedError("window-wise alignment supports a shared focal only (AlignConfig.shared_focal)")
    n, (h, w) = pairs.n_frames, pairs.hw
    timings: dict[str, float] = {}
    t = time.perf_counter()

    prev = None
    n_prev = 0
    if prev_output is not None:
        from monst3r_jax.outputs import read_output_folder

        rec = read_output_folder(prev_output)
        n_prev = window_overlap(ws, ratio)
        if n_prev < 1:
            raise ValueError(f"prev_output needs an overlap of at least one frame (window {ws}, ratio {ratio})")
        if len(rec.c2w) < n_prev:
            raise ValueError(f"{prev_output}: {len(rec.c2w)} frames, the overlap needs at least {n_prev}")
        if rec.depths.shape[1:] != (h, w):
            raise ValueError(f"{prev_output}: depth maps are {rec.depths.shape[1:]}, the pairs are {(h, w)}")
        if n_prev >= min(ws, n):
            raise ValueError(f"prev_output: {n_prev} preset frames leave nothing to optimise ({n} frames, window {ws})")
        if not np.array_equal(rec.images[-n_prev:], pairs.images[:n_prev]):
            raise ValueError(f"{prev_output}: its last {n_prev} frames differ from the first {n_prev} frames of the "
                             "pairs (continuation expects them prepended)")
        k = rec.intrinsics[-n_prev:]
        prev = dict(c2w=np.asarray(rec.c2w[-n_prev:], np.float64), depth=np.asarray(rec.depths[-n_prev:]),
                    K=np.asarray(k, np.float64), f=float(np.mean((k[:, 0, 0] + k[:, 1, 1]) / 2)))
    plan = window_plan(n, ws, ratio, n_prev)

    pairs, dynamic_masks, self_masks = prepare_flow_and_masks(pairs, cfg, parity, dynamic_masks, flow_backend,
                                                             progress, timings)
    t = time.perf_counter()
    if dynamic_masks.shape != (n, h, w):
        raise ValueError(f"dynamic_masks must be ({n}, {h}, {w}), got {dynamic_masks.shape}")

    if init_params is None:
        init = mst_init(pairs, cfg, parity=parity)
        p0 = init.params
    else:
        p0 = init_params
    timings["init"] = time.perf_counter() - t
    t = time.perf_counter()
    mst = _State(np.array(p0.poses), np.array(p0.log_depth), np.array(p0.focals))
    st = _State(mst.poses.copy(), mst.log_depth.copy(), mst.focals.copy())
    if prev is not None:
        pp = encode_params(prev["c2w"], prev["f"], prev["depth"], jnp.zeros((0, 8)))
        st.poses[:n_prev], st.log_depth[:n_prev], st.focals[:] = (np.asarray(pp.poses), np.asarray(pp.log_depth),
                                                                  np.asarray(pp.focals))
    # parity: the official constant normaliser from the global MST pair poses
    sig_shift = float(np.log(BASE_SCALE) - np.mean(np.asarray(p0.pw_poses[:, 7], np.float64)))
    im_conf = image_confidence(pairs)
    focal_frozen = prev is not None
    hist: dict = {"windows": [tuple(wi) for wi in plan], "solver": []}
    if keep_windows:
        hist["window_params"] = []

    for k, win in enumerate(plan):
        s0, o, e = win
        nw = e - s0
        sub, eids = sub_pairs(pairs, s0, e)
        frozen = np.arange(nw) < (o - s0)
        has_frozen = bool(frozen.any())
        poses, logd = st.poses[s0:e].copy(), st.log_depth[s0:e].copy()
        focals = st.focals.copy()
        if parity:
            pw = np.array(p0.pw_poses)[eids]
            pw[:, 7] += sig_shift
            wcfg = cfg.replace(norm_pw_scale=False)
        else:
            if has_frozen:  # move the free frames' MST values onto the solved frozen frames (Sim(3))
                fz = slice(s0, o)
                c_m, d_m, f_m = _decode(mst.poses[fz], mst.log_depth[fz], mst.focals)
                c_s, d_s, f_s = _decode(st.poses[fz], st.log_depth[fz], st.focals)
                src, dst = _world_points(c_m, d_m, f_m), _world_points(c_s, d_s, f_s)
                sc, R, T = (np.asarray(a, np.float64) for a in rigid_points_registration(
                    jnp.asarray(src.reshape(-1, 3), jnp.float32), jnp.asarray(dst.reshape(-1, 3), jnp.float32),
                    jnp.asarray(im_conf[fz].reshape(-1))))
                cf, df, _ = _decode(mst.poses[o:e], mst.log_depth[o:e], mst.focals)
                cf = cf.copy()
                cf[:, :3, :3] = R @ cf[:, :3, :3]
                cf[:, :3, 3] = sc * cf[:, :3, 3] @ R.T + T
                poses[o - s0:] = np.asarray(encode_rigid(cf))
                logd[o - s0:] = np.log(sc * df).astype(np.float32)
            c2w_w, d_w, f_w = _decode(poses, logd, focals)
            ps, pR, pT = _pair_fit(sub, _world_points(c2w_w, d_w, f_w))
            if has_frozen:
                # frozen frames fix the scale: both solvers run the exact, un-normalised objective (docstring)
                wcfg = cfg.replace(norm_pw_scale=False)
            else:  # free gauge: bring the window to geometric mean 0.5 like the MST init does
                kk = BASE_SCALE / float(np.exp(np.mean(np.log(ps))))
                cw = c2w_w.copy()
                cw[:, :3, 3] *= kk
                poses, logd = np.asarray(encode_rigid(cw)), (logd + np.float32(np.log(kk))).astype(np.float32)
                ps, pT = ps * kk, pT * kk
                wcfg = cfg
            pw = _encode_pw(pR, pT, ps)
        params = AlignParams(pw_poses=jnp.asarray(pw, jnp.float32), log_depth=jnp.asarray(logd),
                             poses=jnp.asarray(poses), focals=jnp.asarray(focals))
        data = make_align_data(sub, wcfg, dynamic_masks=dynamic_masks[s0:e])
        freeze_f = focal_frozen or k > 0

        def solve(p, d, wcfg=wcfg, frozen=frozen, has_frozen=has_frozen, freeze_f=freeze_f):
            if solver == "adam":
                from monst3r_jax.align.adam import adam_solve

                fm = freeze_mask(p, poses=frozen, depths=frozen, focals=freeze_f)
                q, _, hh = adam_solve(p, d, wcfg, frozen=fm)
                return q, {kk_: np.asarray(v) for kk_, v in hh.items()}
            from monst3r_jax.align.lm import LMConfig, solve_lm

            return solve_lm(p, d, wcfg, lm_config or LMConfig(), max_iters=lm_iters,
                            frozen_frames=frozen if has_frozen else None, freeze_focal=freeze_f)

        params, info = solve(params, data)
        jax.block_until_ready(params)
        hist["solver"].append(info)
        if keep_windows:
            hist["window_params"].append(params)
        st.poses[o:e] = np.asarray(params.poses)[o - s0:]
        st.log_depth[o:e] = np.asarray(params.log_depth)[o - s0:]
        if not freeze_f:
            st.focals[:] = np.asarray(params.focals)
        timings[f"window_{k}"] = time.perf_counter() - t - sum(v for k_, v in timings.items()
                                                               if k_.startswith("window_"))
        if progress:
            print(f"window {k + 1}/{len(plan)}: frames [{s0}, {e}), optimised [{o}, {e}), {sub.n_edges} pairs, "
                  f"{timings[f'window_{k}']:.1f}s", flush=True)
    timings["solve"] = time.perf_counter() - t
    t = time.perf_counter()

    c2w, d, f = _decode(st.poses, st.log_depth, st.focals)
    d = d.astype(np.float32)
    K = np.broadcast_to(np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1.0]]), (n, 3, 3)).copy()
    if prev is not None:  # the preset frames are by definition the folder's values
        c2w[:n_prev], d[:n_prev], K[:n_prev] = prev["c2w"], prev["depth"], prev["K"]
    # whole-graph objective at the stitched solution: pair poses re-fitted, no normalisation (scale is fixed)
    ps, pR, pT = _pair_fit(pairs, _world_points(c2w, d, f))
    full = AlignParams(pw_poses=jnp.asarray(_encode_pw(pR, pT, ps)), log_depth=jnp.asarray(st.log_depth),
                       poses=jnp.asarray(st.poses), focals=jnp.asarray(st.focals))
    ecfg = cfg.replace(norm_pw_scale=False)
    data = make_align_data(pairs, ecfg, dynamic_masks=dynamic_masks)
    total, terms = objective(full, data, ecfg, epoch=cfg.niter)
    timings["evaluate"] = time.perf_counter() - t
    init_masks = dynamic_masks
    if self_masks and update_masks and not parity:
        dynamic_masks = _global_mask_update(full, pairs, cfg, init_masks)
        timings["mask_update"] = time.perf_counter() - t
    from monst3r_jax.outputs import unproject_to_world

    pts3d = unproject_to_world(d, K.astype(np.float32), c2w.astype(np.float32))
    conf = im_conf
    if clean:
        from monst3r_jax.cleanup import clean_pointcloud

        t = time.perf_counter()
        conf = clean_pointcloud(im_conf, K, c2w, d, pts3d)
        timings["clean"] = time.perf_counter() - t
    init_c2w, _, _ = _decode(mst.poses, mst.log_depth, mst.focals)
    return AlignResult(c2w=c2w, focals=K[:, 0, 0].copy(),
                       intrinsics=K, depths=d, dynamic_masks=dynamic_masks, pts3d=pts3d, conf=conf,
                       init_conf=im_conf.copy(), init_c2w=init_c2w,
                       losses=loss_report(total, terms),
                       timings=timings, history=hist, init_dynamic_masks=init_masks)
