"""`global_align(pairs, config)`: pairwise predictions -> poses, intrinsics, depths, masks, points.

Stages: optical flow (if the pairs file has none and the flow term is on), static/dynamic masks
from the pairs, MST initialisation, then the selected solver on the exact official objective.

Two modes, decided here:
* ``parity=True`` (with ``solver='adam'``): the official pipeline, quirks included (stale focal in
  the MST init, min-max normalised self masks, per-iteration flow gating) — for reproducing numbers.
* ``parity=False`` (default): the MST focal quirk fixed, robust self masks (``align.masks.robust_self_masks``),
  updated after the solve with the global solution (``align.masks.update_masks_global``, the paper's
  S_global = S_t ∨ [α > ‖F_cam − F_est‖]), and ``solver='lm'`` (second-order, far fewer iterations) unless
  asked otherwise.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.mst import image_confidence, mst_init
from monst3r_jax.align.objective import flow_enabled, loss_report, make_align_data, objective
from monst3r_jax.align.pairs_io import PairsData, flow_array
from monst3r_jax.align.params import decoded
from monst3r_jax.jit import persistent_cache_enabled
from monst3r_jax.jit import release_programs as _release_programs
from monst3r_jax.outputs import unproject_to_world
from monst3r_jax.utils import release_memory


@dataclasses.dataclass
class AlignResult:
    c2w: np.ndarray  # (N, 4, 4) camera-to-world
    focals: np.ndarray  # (N,)
    intrinsics: np.ndarray  # (N, 3, 3)
    depths: np.ndarray  # (N, H, W) z-depth
    dynamic_masks: np.ndarray  # (N, H, W) bool
    pts3d: np.ndarray  # (N, H, W, 3) world points
    conf: np.ndarray  # (N, H, W) per-frame max raw confidence (official im_conf), cleaned when `clean`
    init_conf: np.ndarray  # (N, H, W) same, never modified
    init_c2w: np.ndarray  # (N, 4, 4) after the MST init
    losses: dict  # final objective terms
    timings: dict  # seconds per stage
    history: dict  # solver history
    init_dynamic_masks: np.ndarray | None = None  # (N, H, W) bool masks used by the solve (before the global update)
    sam2_masks: np.ndarray | None = None  # (N, H, W) bool SAM2-only masks when a mask_refiner ran (official output)


def _release(cfg: AlignConfig) -> None:
    """Between stages: trim the heap, and drop the compiled programs (``cfg.release_programs``) when a
    persistent compilation cache can give them back (a released program is reloaded in well under a second
    from it; without one it would be compiled again, seconds to tens of seconds per program)."""
    if cfg.release_programs and persistent_cache_enabled():
        _release_programs()
    else:
        release_memory()


def compute_dynamic_masks(pairs: PairsData, cfg: AlignConfig, normalise: str = "minmax", pnp: str = "jax"):
    """Self dynamic masks from the pairs (PIPELINE §5.6): PairViewer per symmetric pair, ego vs optical flow."""
    from monst3r_jax.geometry.motion import motion_masks_from_pairs

    mm = motion_masks_from_pairs(pairs.pts1, pairs.conf1, pairs.pts2, pairs.conf2, pairs.edges, pairs.flow_ij,
                                 pairs.flow_ji, pairs.n_frames, normalise=normalise, pnp=pnp, keep_maps=False,
                                 min_conf_thr=cfg.min_conf_thr)
    return np.asarray(mm.masks)


def prepare_flow_and_masks(pairs: PairsData, cfg: AlignConfig, parity: bool, dynamic_masks, flow_backend,
                           progress: bool, timings: dict):
    """The stages before the init, shared by `global_align` and the window-wise driver: optical flow (if the
    flow term is on and the pairs have none) and the self dynamic masks (official min-max ones in parity mode,
    ``align.masks.robust_self_masks`` otherwise) unless masks are given or stored in the pairs.

    Returns ``(pairs with flows, (N, H, W) bool masks, whether they are self masks)``; adds stage times to
    ``timings``."""
    use_flow = cfg.flow_loss_weight > 0
    self_masks = dynamic_masks is None and pairs.dynamic_masks is None and use_flow
    geometry = None
    flow_job = None
    if self_masks and not parity:
        from monst3r_jax.align.masks import PAIR_VIEWER_CHUNK, SELF_MASK_CONFIG, pair_geometries, robust_self_masks

        mask_cfg = dataclasses.replace(SELF_MASK_CONFIG, chunk=min(cfg.chunk_size, SELF_MASK_CONFIG.chunk))
        if pairs.flow_ij is None:
            if flow_backend is None:
                # DIS flow (OpenCV, no GIL) on one worker thread beside the PairViewer half: that program's
                # load is single-threaded, so the flow costs almost no wall time (room_orbit: -0.9 to -1.6 s,
                # peak +10 MB; with 2 flow workers -1.3 s but +70 MB of peak)
                from concurrent.futures import ThreadPoolExecutor

                from monst3r_jax.flow import DISFlow

                pool = ThreadPoolExecutor(max_workers=1)
                flow_job = pool.submit(DISFlow(progress=progress, num_workers=1), pairs.images, pairs.edges)
                pool.shutdown(wait=False)
            # the PairViewer half before the mask votes, and its programs dropped: its large program (~150 MB
            # loaded) then never shares memory with the votes
            t = time.perf_counter()
            geometry = pair_geometries(pairs.pts1, pairs.conf1, pairs.pts2, pairs.conf2, pairs.edges,
                                       min(mask_cfg.chunk, PAIR_VIEWER_CHUNK), min_conf_thr=cfg.min_conf_thr)
            timings["dynamic_masks"] = time.perf_counter() - t
            _release(cfg)
    t = time.perf_counter()
    if use_flow and pairs.flow_ij is None:
        if flow_job is not None:
            fij, fji = flow_job.result()  # re-raises a failure of the flow thread here
        else:
            from monst3r_jax.flow import DISFlow

            fij, fji = (flow_backend or DISFlow(progress=progress))(pairs.images, pairs.edges)
        pairs = dataclasses.replace(pairs, flow_ij=flow_array(fij), flow_ji=flow_array(fji))
        timings["flow"] = time.perf_counter() - t  # with the flow thread: only the wait for it
        release_memory()
        t = time.perf_counter()
    if dynamic_masks is None:
        if pairs.dynamic_masks is not None:
            dynamic_masks = pairs.dynamic_masks
        elif self_masks:
            if parity:  # the official min-max maps with OpenCV's PnP (the JAX RANSAC samples differently)
                dynamic_masks = compute_dynamic_masks(pairs, cfg, normalise="minmax", pnp="cv2")
            else:
                dynamic_masks = robust_self_masks(pairs.pts1, pairs.conf1, pairs.pts2, pairs.conf2, pairs.edges,
                                                  pairs.flow_ij, pairs.flow_ji, pairs.n_frames, mask_cfg,
                                                  min_conf_thr=cfg.min_conf_thr, geometry=geometry)
            timings["dynamic_masks"] = timings.get("dynamic_masks", 0.0) + time.perf_counter() - t
            _release(cfg)  # the PairViewer / PnP / mask programs are not used again
        else:
            dynamic_masks = np.zeros((pairs.n_frames, *pairs.hw), bool)
    return pairs, np.asarray(dynamic_masks, bool), self_masks


def global_align(pairs: PairsData, config: AlignConfig | None = None, solver: str | None = None,
                 parity: bool = False, dynamic_masks: np.ndarray | None = None, flow_backend=None,
                 lm_iters: int | None = None, progress: bool = True, clean: bool = True,
                 update_masks: bool = True, resolve_masks: bool = True, mask_refiner=None) -> AlignResult:
    """Run the whole global alignment on saved or freshly computed pairwise predictions.

    Default mode only: when the self masks are computed here (no ``dynamic_masks`` given, none in the pairs
    file) and ``update_masks``, they are updated with the global solution after the solve (given masks are
    trusted as they are); ``resolve_masks`` then runs the solver once more from its result with the updated
    static mask (on by default: on the three 24-frame bench scenes it lowers both ATE and AbsRel, e.g.
    room_orbit 0.0339 -> 0.0329 and 0.0088 -> 0.0079, for ~8 s more; BENCHMARKS.md "Global alignment").

    ``mask_refiner`` (e.g. ``monst3r_jax.sam2.refiner.SAM2MaskRefiner``): called as
    ``mask_refiner(images (N, H, W, 3) uint8, masks (N, H, W) bool) -> (refined, sam2_only)`` on the self masks
    when they are computed here (the official ``refine_motion_mask_w_sam2``, PIPELINE §5.6 step 5); the solve
    uses ``refined`` and the result keeps ``sam2_only`` as ``sam2_masks``.
    """
    cfg = config or AlignConfig()
    if cfg.window_wise and mask_refiner is not None:
        raise ValueError("SAM2 mask refinement is not available in the window-wise mode")
    if cfg.window_wise:  # long videos: windows with frozen overlap frames (align/window.py)
        from monst3r_jax.align.window import global_align_windowed

        return global_align_windowed(pairs, cfg, solver=solver, parity=parity, dynamic_masks=dynamic_masks,
                                     flow_backend=flow_backend, lm_iters=lm_iters, progress=progress, clean=clean,
                                     update_masks=update_masks)
    solver = solver or ("adam" if parity else "lm")
    if solver not in ("adam", "lm"):
        raise ValueError(f"solver must be 'adam' or 'lm', got {solver!r}")
    timings: dict[str, float] = {}
    pairs, dynamic_masks, self_masks = prepare_flow_and_masks(pairs, cfg, parity, dynamic_masks, flow_backend,
                                                             progress, timings)
    sam2_masks = None
    if mask_refiner is not None and self_masks:
        t = time.perf_counter()
        dynamic_masks, sam2_masks = mask_refiner(pairs.images, dynamic_masks)
        timings["sam2"] = time.perf_counter() - t
        _release(cfg)
    t = time.perf_counter()
    init = mst_init(pairs, cfg, parity=parity)
    params0 = init.params
    timings["init"] = time.perf_counter() - t
    _release(cfg)
    t = time.perf_counter()
    data = make_align_data(pairs, cfg, dynamic_masks=dynamic_masks)

    def solve(p0, data):
        if solver == "adam":
            from monst3r_jax.align.adam import adam_solve

            p, _, h = adam_solve(p0, data, cfg)
            return p, {k: np.asarray(v) for k, v in h.items()}
        from monst3r_jax.align.lm import LMConfig, solve_lm

        return solve_lm(p0, data, cfg, LMConfig(), max_iters=lm_iters)

    params, hist = solve(params0, data)
    jax.block_until_ready(params)
    timings["solve"] = time.perf_counter() - t
    init_masks = dynamic_masks
    if self_masks and update_masks and not parity:
        # the solver's programs stay loaded for the re-solve (reloading the LM step took 0.6 s): with the
        # confidences shared instead of copied as logs (AlignData) the mask update's programs fit beside them
        # (room_orbit peak 721 MB, in the mask update)
        release_memory()
        t = time.perf_counter()
        dynamic_masks = _global_mask_update(params, pairs, cfg, init_masks)
        timings["mask_update"] = time.perf_counter() - t
        if resolve_masks:
            release_memory()
            t = time.perf_counter()
            data = data._replace(static=jnp.asarray(~dynamic_masks))  # only the static mask changes
            params, hist = solve(params, data)
            jax.block_until_ready(params)
            timings["resolve"] = time.perf_counter() - t
    _release(cfg)  # the solver's programs are not needed for the outputs
    if solver == "lm" and hist.get("with_flow") == flow_enabled(data, cfg):
        total, terms = hist["final_objective"], hist["final_terms"]  # evaluated by the solver at these params
    else:
        total, terms = objective(params, data, cfg, epoch=cfg.niter)
    c2w, k, f, d = decoded(params)
    c2w = np.asarray(c2w, np.float64)
    k = np.asarray(k, np.float64)
    if k.shape[0] != pairs.n_frames:
        k = np.broadcast_to(k, (pairs.n_frames, 3, 3)).copy()
    f = np.broadcast_to(np.asarray(f, np.float64).reshape(-1), (pairs.n_frames,)).copy()
    d = np.asarray(d, np.float32)
    im_conf = image_confidence(pairs)
    pts3d = unproject_to_world(d, k.astype(np.float32), c2w.astype(np.float32))
    conf = im_conf
    if clean:  # the demo's clean_depth=True: lower the confidence of occluding floaters (official clean-up)
        from monst3r_jax.cleanup import clean_pointcloud

        t = time.perf_counter()
        conf = clean_pointcloud(im_conf, k, c2w, d, pts3d)
        timings["clean"] = time.perf_counter() - t
    _release(cfg)  # the caller writes outputs next; this call's programs and temporaries are not needed
    return AlignResult(c2w=c2w, focals=f, intrinsics=k, depths=d, dynamic_masks=dynamic_masks, pts3d=pts3d,
                       conf=conf, init_conf=im_conf.copy(), init_c2w=np.asarray(decoded(params0)[0]),
                       losses=loss_report(total, terms),
                       timings=timings, history=hist, init_dynamic_masks=init_masks, sam2_masks=sam2_masks)


def _global_mask_update(params, pairs: PairsData, cfg: AlignConfig, init_masks):
    """S_t ∨ global test, from the solved poses, intrinsics and depths (align/masks.py)."""
    from monst3r_jax.align.masks import GlobalMaskConfig, update_masks_global

    c2w, k, _, d = decoded(params)
    k = np.asarray(k, np.float32)
    if k.shape[0] != pairs.n_frames:
        k = np.broadcast_to(k, (pairs.n_frames, 3, 3))
    return update_masks_global(np.asarray(c2w), k, np.asarray(d), pairs.flow_ij,
                               pairs.flow_ji, pairs.edges, init_masks,
                               GlobalMaskConfig(chunk=min(cfg.chunk_size, GlobalMaskConfig.chunk))).masks
