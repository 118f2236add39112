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
physical unknown: such windows run with norm_pw_scale off (the exact objective) for both solvers, and the
window's `hold.Hold` leaves the common log-scale free (the LM and the implicit adjoint read it from there).
Windows without frozen frames keep the official normalisation (geometric mean 0.5).

Continuation (``preset``, `result.Preset`; the CLI's ``--prev-output`` reads its last K = int(ws * ratio)
frames from a previous output folder): they are frames 0..K-1 of ``pairs`` (the official prepends them to
the new clip); their pose, depth and focal (mean of fx, fy over the rows) are preset and frozen in every
window, the focal too. The result reports exactly the preset's values for them (the solver only sees their
float32 encoding).

Mask update: as in `api.global_align`, from the stitched solution, then (``resolve_masks``) the windows are
solved once more from it with the updated static mask.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.hold import Hold
from monst3r_jax.align.mst import image_confidence, mst_init
from monst3r_jax.align.objective import loss_report, make_align_data, objective
from monst3r_jax.align.pairs_io import PairsData
from monst3r_jax.align.params import (
    BASE_SCALE,
    FOCAL_BREAK,
    AlignParams,
    cam_to_world,
    decoded,
    encode_params,
    encode_rigid,
)
from monst3r_jax.align.progress import reports_progress
from monst3r_jax.align.result import AlignHistory, AlignResult, Preset
from monst3r_jax.align.solution import Problem, Stop
from monst3r_jax.align.solvers import resolve_solver, solver_from_name
from monst3r_jax.align.stages import finalise, global_mask_update, prepare_flow_and_masks, run_solver, stage
from monst3r_jax.geometry.procrustes import rigid_points_registration
from monst3r_jax.geometry.rotation import rotmat_to_quat_xyzw, signed_log1p
from monst3r_jax.geometry.unproject import unproject_np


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
    """(K,4,4), (K,H,W), scalar focal -> (K,H,W,3) world points, float64 (pp = (W/2, H/2), integer grid)."""
    k, h, w = depth.shape
    K = np.broadcast_to(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]), (k, 3, 3))
    return unproject_np(np.asarray(depth, np.float64), K, np.asarray(c2w, np.float64))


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

    @classmethod
    def of(cls, p) -> _State:
        return cls(np.array(p.poses), np.array(p.log_depth), np.array(p.focals))

    def copy(self) -> _State:
        return _State(self.poses.copy(), self.log_depth.copy(), self.focals.copy())


@dataclasses.dataclass(frozen=True)
class _Run:
    """What every window of one pass shares."""
    pairs: PairsData
    cfg: AlignConfig
    solver: object
    parity: bool
    ref: _State  # the values the windows' free frames start from (the MST init; the first pass for a re-solve)
    pw0: np.ndarray  # (E, 8) the MST pair poses (parity mode)
    sig_shift: float  # parity: the official constant normaliser from the global MST pair poses
    im_conf: np.ndarray  # (N, H, W)
    focal_frozen: bool


def _moved_free_frames(run: _Run, st: _State, s0: int, o: int, e: int, poses, logd):
    """The free frames' reference values moved by the Sim(3) that maps the frozen frames' reference world
    points onto their solved ones (conf-weighted Procrustes)."""
    ref, fz = run.ref, slice(s0, o)
    c_m, d_m, f_m = _decode(ref.poses[fz], ref.log_depth[fz], ref.focals)
    c_s, d_s, f_s = _decode(st.poses[fz], st.log_depth[fz], st.focals)
    src, dst = _world_points(c_m, d_m, f_m), _world_points(c_s, d_s, f_s)
    sc, R, T = (np.asarray(a, np.float64) for a in rigid_points_registration(
        jnp.asarray(src.reshape(-1, 3), jnp.float32), jnp.asarray(dst.reshape(-1, 3), jnp.float32),
        jnp.asarray(run.im_conf[fz].reshape(-1))))
    cf, df, _ = _decode(ref.poses[o:e], ref.log_depth[o:e], ref.focals)
    cf = cf.copy()
    cf[:, :3, :3] = R @ cf[:, :3, :3]
    cf[:, :3, 3] = sc * cf[:, :3, 3] @ R.T + T
    poses[o - s0:] = np.asarray(encode_rigid(cf))
    logd[o - s0:] = np.log(sc * df).astype(np.float32)
    return poses, logd


def _window_start(run: _Run, st: _State, win: Window, sub: PairsData, eids):
    """Initial parameters of one window and the config it is solved with (module docstring)."""
    s0, o, e = win
    has_frozen = o > s0
    poses, logd = st.poses[s0:e].copy(), st.log_depth[s0:e].copy()
    focals = st.focals.copy()
    if run.parity:
        pw = np.array(run.pw0)[eids]
        pw[:, 7] += run.sig_shift
        wcfg = run.cfg.replace(norm_pw_scale=False)
    else:
        if has_frozen:
            poses, logd = _moved_free_frames(run, st, s0, o, e, poses, logd)
        c2w_w, d_w, f_w = _decode(poses, logd, focals)
        ps, pR, pT = _pair_fit(sub, _world_points(c2w_w, d_w, f_w))
        if has_frozen:  # frozen frames fix the scale: both solvers run the exact, un-normalised objective
            wcfg = run.cfg.replace(norm_pw_scale=False)
        else:  # free gauge: bring the window to geometric mean 0.5 like the MST init does
            kk = BASE_SCALE / float(np.exp(np.mean(np.log(ps))))
            cw = c2w_w.copy()
            cw[:, :3, 3] *= kk
            poses, logd = np.asarray(encode_rigid(cw)), (logd + np.float32(np.log(kk))).astype(np.float32)
            ps, pT = ps * kk, pT * kk
            wcfg = run.cfg
        pw = _encode_pw(pR, pT, ps)
    params = AlignParams(pw_poses=jnp.asarray(pw, jnp.float32), log_depth=jnp.asarray(logd),
                         poses=jnp.asarray(poses), focals=jnp.asarray(focals))
    return params, wcfg


def _solve_windows(run: _Run, plan, start: _State, masks, progress: bool, keep_windows: bool, timings: dict,
                   tag: str = ""):
    """One pass over the windows from ``start``. Returns (state, [Solution per window], [params] or None)."""
    st = start.copy()
    sols, kept = [], ([] if keep_windows else None)
    for k, win in enumerate(plan):
        s0, o, e = win
        with stage(timings, f"{tag}window_{k}"):
            sub, eids = sub_pairs(run.pairs, s0, e)
            params, wcfg = _window_start(run, st, win, sub, eids)
            data = make_align_data(sub, wcfg, dynamic_masks=masks[s0:e])
            freeze_f = run.focal_frozen or k > 0
            hold = Hold.frames(e - s0, frozen=np.arange(e - s0) < (o - s0), focal=freeze_f)
            sol = run_solver(run.solver, params, Problem(data, wcfg), hold, progress)
            params = sol.params
        sols.append(sol)
        if keep_windows:
            kept.append(params)
        st.poses[o:e] = np.asarray(params.poses)[o - s0:]
        st.log_depth[o:e] = np.asarray(params.log_depth)[o - s0:]
        if not freeze_f:
            st.focals[:] = np.asarray(params.focals)
        if progress:
            print(f"window {k + 1}/{len(plan)}: frames [{s0}, {e}), optimised [{o}, {e}), {sub.n_edges} pairs, "
                  f"{timings[f'{tag}window_{k}']:.1f}s", flush=True)
    return st, sols, kept


def _stitched(run: _Run, st: _State, preset: Preset | None, masks):
    """Decoded whole-video solution (preset frames = the preset's values) and the whole-graph objective at it
    (pair poses re-fitted, no normalisation: the scale is fixed). Returns (c2w, depths, K, losses, params)."""
    pairs, cfg = run.pairs, run.cfg
    n, (h, w) = pairs.n_frames, pairs.hw
    c2w, d, f = _decode(st.poses, st.log_depth, st.focals)
    d = d.astype(np.float32)
    K = np.broadcast_to(np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1.0]]), (n, 3, 3)).copy()
    if preset is not None:  # the preset frames are by definition the preset's values
        m = preset.n
        c2w[:m], d[:m], K[:m] = preset.c2w, preset.depths, preset.intrinsics
    ps, pR, pT = _pair_fit(pairs, _world_points(c2w, d, f))
    full = AlignParams(pw_poses=jnp.asarray(_encode_pw(pR, pT, ps)), log_depth=jnp.asarray(st.log_depth),
                       poses=jnp.asarray(st.poses), focals=jnp.asarray(st.focals))
    ecfg = cfg.replace(norm_pw_scale=False)
    data = make_align_data(pairs, ecfg, dynamic_masks=masks)
    total, terms = objective(full, data, ecfg, epoch=cfg.niter)
    return c2w, d, K, loss_report(total, terms), full


def _check_preset(preset: Preset | None, pairs: PairsData, ws: int) -> int:
    if preset is None:
        return 0
    n, hw, m = pairs.n_frames, pairs.hw, preset.n
    if preset.depths.shape[1:] != hw:
        raise ValueError(f"{preset.source}: depth maps are {preset.depths.shape[1:]}, the pairs are {hw}")
    if m >= min(ws, n):
        raise ValueError(f"{preset.source}: {m} preset frames leave nothing to optimise ({n} frames, window {ws})")
    if not np.array_equal(preset.images, pairs.images[:m]):
        raise ValueError(f"{preset.source}: its last {m} frames differ from the first {m} frames of the pairs "
                         "(continuation expects them prepended)")
    return m


@reports_progress
def global_align_windowed(pairs: PairsData, config: AlignConfig | None = None, window_size: int | None = None,
                          overlap_ratio: float | None = None, solver=None, parity: bool = False,
                          dynamic_masks: np.ndarray | None = None, flow_backend=None, lm_iters: int | None = None,
                          progress: bool = True, clean: bool = True, update_masks: bool = True,
                          resolve_masks: bool = True, preset: Preset | None = None, keep_windows: bool = False,
                          init_params: AlignParams | None = None, lm_config=None) -> AlignResult:
    """Window-wise alignment (module docstring) -> `AlignResult` over all frames.

    Args:
      window_size, overlap_ratio: default ``config.window_size`` / ``config.window_overlap_ratio``.
      solver: as `api.global_align` (object, name or None); ``lm_config``: the `LMConfig` of a named LM.
      preset: frames 0..K-1 of ``pairs`` given and held (`result.Preset`; the images must match).
      keep_windows: store every window's solved parameters in ``history.window_params``.
      init_params: whole-graph initial parameters instead of the MST init (tests, warm starts).
    """
    cfg = config or AlignConfig()
    ws = cfg.window_size if window_size is None else int(window_size)
    ratio = cfg.window_overlap_ratio if overlap_ratio is None else float(overlap_ratio)
    if isinstance(solver, str) and lm_config is not None and solver == "lm":
        solver = solver_from_name("lm", lm_iters, lm_config)
    solver = resolve_solver(solver if solver is not None else cfg.solver, parity, lm_iters)
    if parity and getattr(solver, "name", None) != "adam":
        raise ValueError("window-wise parity mode reproduces the official Adam loop: use solver='adam'")
    if not cfg.shared_focal:
        raise NotImplementedError("window-wise alignment supports a shared focal only (AlignConfig.shared_focal)")
    kcfg = cfg.replace(solver=None)
    n, (h, w) = pairs.n_frames, pairs.hw
    n_prev = _check_preset(preset, pairs, ws)
    plan = window_plan(n, ws, ratio, n_prev)
    timings: dict[str, float] = {}
    pairs, dynamic_masks, self_masks = prepare_flow_and_masks(pairs, kcfg, parity, dynamic_masks, flow_backend,
                                                             progress, timings)
    if dynamic_masks.shape != (n, h, w):
        raise ValueError(f"dynamic_masks must be ({n}, {h}, {w}), got {dynamic_masks.shape}")
    with stage(timings, "init"):
        p0 = mst_init(pairs, kcfg, parity=parity).params if init_params is None else init_params
    mst = _State.of(p0)
    start = mst.copy()
    if preset is not None:
        pp = encode_params(preset.c2w, preset.focal, preset.depths, jnp.zeros((0, 8)))
        start.poses[:n_prev], start.log_depth[:n_prev], start.focals[:] = (np.asarray(pp.poses),
                                                                           np.asarray(pp.log_depth),
                                                                           np.asarray(pp.focals))
    run = _Run(pairs=pairs, cfg=kcfg, solver=solver, parity=parity, ref=mst, pw0=np.asarray(p0.pw_poses),
               sig_shift=float(np.log(BASE_SCALE) - np.mean(np.asarray(p0.pw_poses[:, 7], np.float64))),
               im_conf=image_confidence(pairs), focal_frozen=preset is not None)
    with stage(timings, "solve"):
        st, sols, kept = _solve_windows(run, plan, start, dynamic_masks, progress, keep_windows, timings)
    with stage(timings, "evaluate"):
        c2w, d, K, losses, full = _stitched(run, st, preset, dynamic_masks)
    init_masks = dynamic_masks
    if self_masks and update_masks and not parity:
        with stage(timings, "mask_update"):
            fc, fk, _, fd = decoded(full)
            dynamic_masks = global_mask_update(fc, fk, fd, pairs, kcfg, init_masks)
        if resolve_masks:
            with stage(timings, "resolve"):
                rerun = dataclasses.replace(run, ref=st)
                st, more, kept = _solve_windows(rerun, plan, st, dynamic_masks, progress, keep_windows, timings,
                                                tag="resolve_")
                sols += more
                c2w, d, K, losses, _ = _stitched(run, st, preset, dynamic_masks)
    pts3d, conf, im_conf = finalise(c2w, K, d, pairs, clean, timings)
    init_c2w, _, _ = _decode(mst.poses, mst.log_depth, mst.focals)
    if sols and any(s.stop == Stop.NON_FINITE for s in sols) and progress:
        print("window-wise alignment: a window's solver met non-finite values (see the warnings)", flush=True)
    return AlignResult(c2w=c2w, focals=K[:, 0, 0].copy(), intrinsics=K, depths=d, dynamic_masks=dynamic_masks,
                       pts3d=pts3d, conf=conf, init_conf=im_conf.copy(), init_c2w=init_c2w, losses=losses,
                       timings=timings,
                       history=AlignHistory(solutions=sols, windows=[tuple(wi) for wi in plan], window_params=kept),
                       init_dynamic_masks=init_masks)
