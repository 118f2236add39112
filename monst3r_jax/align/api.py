"""`global_align(pairs, config)`: pairwise predictions -> poses, intrinsics, depths, masks, points.

Stages (`stages`): optical flow (if the pairs file has none and the flow term is on), static/dynamic masks
from the pairs, MST initialisation, the solver on the exact official objective, the mask update and the
re-solve, the finalisation. The whole video is one window of the window plan (`window.window_plan`); long
videos (``AlignConfig.window_wise``) or a ``preset`` (a previous output's frames) run the window driver.

Two modes, decided here:
* ``parity=True`` (with the Adam solver): the official pipeline, quirks included (stale focal in the MST init,
  min-max normalised self masks, per-iteration flow gating) — for reproducing numbers.
* ``parity=False`` (default): the MST focal quirk fixed, robust self masks (``align.masks.robust_self_masks``),
  updated after the solve with the global solution (``align.masks.update_masks_global``, the paper's
  S_global = S_t ∨ [α > ‖F_cam − F_est‖]), and the LM solver (second-order, far fewer iterations) unless
  asked otherwise.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.known import check_known, preset_known
from monst3r_jax.align.mst import mst_init
from monst3r_jax.align.objective import make_align_data
from monst3r_jax.align.pairs_io import PairsData
from monst3r_jax.align.params import decoded
from monst3r_jax.align.progress import reports_progress
from monst3r_jax.align.result import AlignHistory, AlignResult, Preset
from monst3r_jax.align.solution import Problem
from monst3r_jax.align.solvers import resolve_solver
from monst3r_jax.align.stages import (
    final_objective,
    finalise,
    global_mask_update,
    prepare_flow_and_masks,
    release,
    run_solver,
    stage,
)
from monst3r_jax.utils import release_memory


def _update_and_resolve(sol, solver, pairs, data, cfg, kcfg, init_masks, resolve_masks, progress, timings,
                        hold=None):
    """The global mask update and (``resolve_masks``) the re-solve from ``sol`` with the new static mask."""
    # the solver's programs stay loaded for the re-solve (reloading the LM step took 0.6 s): with the
    # confidences shared instead of copied as logs (AlignData) the mask update's programs fit beside them
    release_memory()
    with stage(timings, "mask_update"):
        c2w, k, _, d = decoded(sol.params)
        masks = global_mask_update(c2w, k, d, pairs, cfg, init_masks)
    sols = []
    if resolve_masks:
        release_memory()
        with stage(timings, "resolve"):
            data = data._replace(static=jnp.asarray(~masks))  # only the static mask changes
            sols.append(run_solver(solver, sol.params, Problem(data, kcfg), hold, progress))
    return masks, data, sols


@reports_progress
def global_align(pairs: PairsData, config: AlignConfig | None = None, solver=None, parity: bool = False,
                 dynamic_masks: np.ndarray | None = None, flow_backend=None, lm_iters: int | None = None,
                 progress: bool = True, clean: bool = True, update_masks: bool = True, resolve_masks: bool = True,
                 preset: Preset | None = None, mask_refiner=None, known_focal=None,
                 known_c2w: np.ndarray | None = None) -> AlignResult:
    """Run the whole global alignment on saved or freshly computed pairwise predictions.

    ``solver``: a solver object (`LMSolver`, `AdamSolver`, ...), a name ('lm', 'adam'), or None for
    ``config.solver`` (None: Adam in parity mode, LM otherwise); ``lm_iters`` caps the LM iterations.
    ``preset``: a previous output's last frames (`result.Preset`), the first frames of ``pairs``, held.

    Default mode only: when the self masks are computed here (no ``dynamic_masks`` given, none in the pairs
    file) and ``update_masks``, they are updated with the global solution after the solve (given masks are
    trusted as they are); ``resolve_masks`` then runs the solver once more from its result with the updated
    static mask (on the three 24-frame bench scenes it lowers both ATE and AbsRel; `benchmarks/align_e2e.py`).

    ``mask_refiner`` (e.g. ``monst3r_jax.sam2.refiner.SAM2MaskRefiner``): called as
    ``mask_refiner(images (N, H, W, 3) uint8, masks (N, H, W) bool) -> (refined, sam2_only)`` on the self masks
    when they are computed here (the official ``refine_motion_mask_w_sam2``, PIPELINE §5.6 step 5); the solve
    uses ``refined`` and the result keeps ``sam2_only`` as ``sam2_masks``.

    Known inputs (`align.known`), preset and held exactly by every solver: ``known_focal`` (a scalar or (N,)
    pixels at the pairs' resolution; the mean when the focal is shared), ``known_c2w`` (N, 4, 4) camera-to-world
    poses (then ``norm_pw_scale`` is turned off: the held poses fix the scale).
    """
    cfg = config or AlignConfig()
    known = known_focal is not None or known_c2w is not None
    if known:
        known_focal, known_c2w = check_known(pairs.n_frames, known_focal, known_c2w)
        if cfg.window_wise or preset is not None:
            raise ValueError("known focal / poses are not available in the window-wise mode")
        if known_c2w is not None:
            cfg = cfg.replace(norm_pw_scale=False)
    solver = resolve_solver(solver if solver is not None else cfg.solver, parity, lm_iters)
    kcfg = cfg.replace(solver=None)  # what the kernels see: the solver is not part of their programs
    if (cfg.window_wise or preset is not None) and mask_refiner is not None:
        raise ValueError("SAM2 mask refinement is not available in the window-wise mode")
    if cfg.window_wise or preset is not None:  # long videos: windows with frozen overlap frames
        from monst3r_jax.align.window import global_align_windowed

        return global_align_windowed(pairs, cfg, solver=solver, parity=parity, dynamic_masks=dynamic_masks,
                                     flow_backend=flow_backend, progress=progress, clean=clean,
                                     update_masks=update_masks, resolve_masks=resolve_masks, preset=preset)
    timings: dict[str, float] = {}
    pairs, dynamic_masks, self_masks = prepare_flow_and_masks(pairs, kcfg, parity, dynamic_masks, flow_backend,
                                                             progress, timings)
    sam2_masks = None
    if mask_refiner is not None and self_masks:
        with stage(timings, "sam2"):
            dynamic_masks, sam2_masks = mask_refiner(pairs.images, dynamic_masks)
        release(cfg)
    with stage(timings, "init"):
        params0 = mst_init(pairs, kcfg, parity=parity).params
        hold = None
        if known:
            params0, hold = preset_known(params0, known_focal, known_c2w, kcfg.norm_pw_scale)
    release(cfg)
    with stage(timings, "solve"):
        data = make_align_data(pairs, kcfg, dynamic_masks=dynamic_masks)
        sols = [run_solver(solver, params0, Problem(data, kcfg), hold, progress)]
    init_masks = dynamic_masks
    if self_masks and update_masks and not parity:
        dynamic_masks, data, more = _update_and_resolve(sols[-1], solver, pairs, data, cfg, kcfg, init_masks,
                                                        resolve_masks, progress, timings, hold)
        sols += more
    release(cfg)  # the solver's programs are not needed for the outputs
    params = sols[-1].params
    losses = final_objective(sols[-1], params, data, kcfg)
    c2w, k, f, d = decoded(params)
    n = pairs.n_frames
    c2w, k, d = np.asarray(c2w, np.float64), np.asarray(k, np.float64), np.asarray(d, np.float32)
    if k.shape[0] != n:
        k = np.broadcast_to(k, (n, 3, 3)).copy()
    f = np.broadcast_to(np.asarray(f, np.float64).reshape(-1), (n,)).copy()
    pts3d, conf, im_conf = finalise(c2w, k, d, pairs, clean, timings)
    release(cfg)  # the caller writes outputs next; this call's programs and temporaries are not needed
    return AlignResult(c2w=c2w, focals=f, intrinsics=k, depths=d, dynamic_masks=dynamic_masks, pts3d=pts3d,
                       conf=conf, init_conf=im_conf.copy(), init_c2w=np.asarray(decoded(params0)[0]),
                       losses=losses, timings=timings, history=AlignHistory(solutions=sols, windows=[(0, 0, n)]),
                       init_dynamic_masks=init_masks, sam2_masks=sam2_masks)
