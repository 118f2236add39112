"""Second-order global alignment: IRLS + Levenberg-Marquardt with the depths eliminated (Schur complement).

Minimises the official objective of `objective.py` (PIPELINE §5.4) over the official parameters
(`AlignParams`), but takes damped Gauss-Newton steps instead of 300 Adam iterations.

Design
------
* **Robust terms as IRLS.** The alignment distance is an un-squared norm, the flow penalty a smooth-L1,
  the temporal term two norms. At the current iterate each is replaced by its quadratic majoriser
  (weight c/max(||r||, eps), Huber weights for smooth-L1; `lm_blocks`), whose gradient equals the
  objective's. One LM step minimises the damped GN model of that weighted least-squares problem; the
  weights are recomputed every iteration. Steps are accepted only if the **true** objective decreases
  (evaluated with `objective.objective`, i.e. exactly H5's function), so the accepted sequence is monotone.
* **Structure.** The residuals are per pixel and the depth of a pixel appears only in its own frame's
  residuals, so the depth block of J^T W J is diagonal (one scalar per pixel) and is eliminated exactly
  (`lm_schur`): the reduced camera system has K = 6N + 1 + 7E unknowns (1475 for N=24, E=190), is
  assembled frame by frame in a `lax.scan` (no (E, H, W, .) intermediate beyond one frame's occurrences)
  and solved densely by Cholesky; depths are back-substituted. Memory is O(data + D P K_n) per frame.
* **Depth trust region.** The GN model is linear in log-depth while the alignment residual is linear in
  depth: outlier pixels (residual >> depth) would get log-depth steps of ~10 at the MST init. The
  back-substituted step is clipped per pixel to ``LMConfig.max_depth_step`` (default 1); the camera step
  is still the exact Schur solution, and acceptance is by the true objective.
* **Charts.** Tangent updates (so(3) rotation vectors, translations, log scale, log depth, 20 ln f)
  re-encoded into the official quaternion / signed-log1p parameterisation after every step (`retract`).
  The pair-scale normalisation (geometric mean 0.5) is linear in the raw log scales and is applied exactly
  as a projection. Gauge: the objective is invariant to a rigid world motion and a common log-scale
  shift, so the pose of ``fixed_frame`` (default: the frame with the smallest stored translation, i.e.
  the MST world camera, whose translation the official optimiser also never moves) and sigma_0 are held.
* **Flow term.** The official optimiser switches the flow term on at 10 % of its schedule and drops it
  for one iteration whenever flow_i + flow_j > flow_loss_thre. LM has no schedule: it minimises the
  objective as it stands after the switch-on (epoch >= start, flow on) from the first iteration
  (``LMConfig.with_flow``; False = the epoch-0 objective). The gate, the kept-element mask
  (loss < pxl_thre) and the normalising counts are evaluated at the current accepted iterate and held
  fixed while a step is tried (otherwise a step could "win" by pushing the flow term above the gate).
  ``info['objective_official']`` is the un-frozen official value at every accepted iterate.
* **optimistix.** `solve_lm_optx` (module `lm_optx`) runs the same IRLS outer loop with the stock
  ``optimistix.GaussNewton`` / ``LevenbergMarquardt`` (``optimistix.least_squares``) on the full,
  unstructured weighted problem, a reference for small problems only: it cannot exploit the diagonal depth
  block, so its dense linear solves scale with N H W unknowns.

Gradients w.r.t. the predictions (implicit adjoint through the optimum, in this solver's tangent chart with
the same held gauge coordinates): `align.implicit.aligned_params` / `implicit_attach`.
"""

from __future__ import annotations

import dataclasses
import time

import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.lm_blocks import FlowLin, Tables, build_tables, decode, occurrence_groups, retract
from monst3r_jax.align.lm_schur import lm_direction
from monst3r_jax.align.objective import AlignData, flow_enabled, objective
from monst3r_jax.align.params import AlignParams
from monst3r_jax.jit import tuned_jit

# LLVM -O1 for the two LM programs: compiles 1.6x faster (26 -> 17 s for the room_orbit step, loaded machine) and
# ran no slower side by side (13.1 vs 16.9 s per step); the big fusions gain nothing from -O2's extra passes
_LM_CPU = {"xla_backend_optimization_level": 1}


@dataclasses.dataclass(frozen=True)
class LMConfig:
    max_iters: int = 30
    # initial Marquardt damping. With the early stop (rtol) it is also the regulariser of the few iterations that
    # run: the default mode on the three 24-frame bench scenes (whole pipeline, BENCHMARKS.md) gave room_handheld
    # ATE / AbsRel s / s&s 0.0184 / 0.01003 / 0.00895 at 1e-4, 0.0196 / 0.00951 / 0.00844 at 1.75e-2 (official
    # 0.0199 / 0.00956 / 0.00862) and 0.0210 / 0.00905 / 0.00802 at 3e-2: depth improves, poses degrade with it.
    # 1.75e-2 is within the official values on all three (chosen on them: treat as tuned, not validated).
    lam0: float = 1.75e-2
    lam_max: float = 1e8  # stop when the damping exceeds this (no descent step found)
    eps: float = 1e-6  # IRLS norm floor (scene units)
    with_flow: bool | None = None  # None: the flow term whenever the data/config have one
    fixed_frame: int | None = None  # gauge frame; None = smallest stored translation
    # Early stopping: stop after an accepted step whose relative decrease is below this. On the bench scenes the
    # poses and depths vs ground truth are best after 2-4 iterations and then get slightly WORSE while the
    # objective creeps down its last 0.1 % (the predictions' noise gets fitted; BENCHMARKS.md, per-iteration
    # table). 1e-2 stops there; use ~1e-6 to converge the objective itself.
    rtol: float = 1e-2
    max_depth_step: float | None = 1.0  # per-pixel trust region on the log-depth step (lm_schur.lm_direction)
    max_rejects: int = 5  # stop after this many consecutive rejected steps (round-off floor reached)
    # pixels per row band in the per-frame scans (lm_schur.lm_direction): bounds the solver's temporaries; the
    # step does not depend on it (up to float summation order). room_orbit (144 x 256, 20 slots), stride 2:
    # 39 / 79 / 134 MB of step temporaries at 8192 / 18432 / 36864 (6 / 2 / 1 bands per frame), and the step
    # ~20 % faster at 18432 than at 8192 (fewer, larger kernels), no faster per whole frame
    tile_pixels: int | None = 18432
    # frames scanned in up to this many groups by occurrence count, each with only the slots it needs
    # (lm_blocks.occurrence_groups; 1 = one scan with the largest count for every frame). room_orbit LM step,
    # side by side: 3.44 s with one group, 2.87 s with 2, 2.54 s with 3
    max_groups: int = 3
    # camera Hessian from every hessian_stride-th pixel row and column (lm_schur.lm_direction ``stride``: an
    # inexact-Newton step with the exact gradient, depth back-substitution and model decrease; 1 = the exact
    # GN step). room_orbit step, side by side: 3.2-3.9 s at 1, 2.6-2.8 s at 2, 2.3-2.5 s at 3; the three bench
    # scenes' iterations, ATE and AbsRel unchanged at 2 (BENCHMARKS.md, session 9)
    hessian_stride: int = 2


@tuned_jit(static_argnames=("cfg", "with_flow"), extra_cpu_options=_LM_CPU, persist=True)
def _evaluate(params, data, cfg: AlignConfig, with_flow: bool, gated):
    """(objective with the held gate, official objective, flow_i + flow_j, kept flow elements (2,), terms).

    The kept counts are the flow normalisers at ``params``: `_step` linearises there with them (they are a
    by-product of the objective, so the step does not run its own pass over the flows). ``terms``: the
    objective's terms (`objective.objective`), returned so the caller need not evaluate it once more."""
    total, terms = objective(params, data, cfg, epoch=cfg.flow_start_iter if with_flow else 0)
    base = terms["align_i"] + terms["align_j"] + cfg.temporal_smoothing_weight * terms["temporal"]
    kept = jnp.stack([terms["flow_kept_i"], terms["flow_kept_j"]])
    if not with_flow:
        return base, total, jnp.zeros_like(total), kept, terms
    flow = terms["flow_i"] + terms["flow_j"]
    held = base + jnp.where(gated, 0.0, cfg.flow_loss_weight * flow)
    return held, total, flow, kept, terms


@tuned_jit(static_argnames=("cfg", "with_flow", "max_dl", "tile", "groups", "stride"), extra_cpu_options=_LM_CPU,
           persist=True)
def _step(params, data, tab: Tables, lam, cfg: AlignConfig, with_flow: bool, fixed, eps, gated, kept,
          max_dl=None, tile=None, groups=None, stride=1):
    """One LM trial step; ``fixed`` = (pose_fixed (N,), depth_fixed (N,), focal_fixed ()) bool arrays;
    ``kept`` (2,): the flow normalisers at ``params`` (from `_evaluate`)."""
    pose_fixed, depth_fixed, focal_fixed = fixed
    st = decode(params, cfg.norm_pw_scale)
    fl = None
    if with_flow:
        scale = data.area * cfg.flow_loss_weight / jnp.maximum(kept, 1.0)
        fl = FlowLin(scale=jnp.where(gated, 0.0, scale).astype(params.log_depth.dtype), pxl_thre=cfg.pxl_thre)
    dc, dl, pred, value = lm_direction(params, st, data, tab, fl, lam, cfg.temporal_smoothing_weight,
                                       cfg.translation_weight, eps, pose_fixed, max_dl, tile, depth_fixed,
                                       focal_fixed, cfg.norm_pw_scale, groups, stride)
    trial = retract(params, dc, dl, pose_fixed, cfg.norm_pw_scale)
    trial = trial._replace(focals=jnp.where(focal_fixed, params.focals, trial.focals))
    return trial, pred / data.area, value / data.area, jnp.sqrt(jnp.sum(dc * dc)), jnp.max(jnp.abs(dl))


def solve_lm(params: AlignParams, data: AlignData, cfg: AlignConfig, lm: LMConfig = LMConfig(),
             max_iters: int | None = None, verbose: bool = False, frozen_frames=None, freeze_focal: bool = False,
             callback=None):
    """Minimise the official objective from ``params`` with IRLS-LM. Returns ``(params, info)``.

    ``frozen_frames``: frame indices (or an (N,) bool mask) whose pose AND depths are held at their values in
    ``params`` (window-wise mode's overlap frames, preset frames); they also fix the rigid gauge, so no gauge
    frame is held then. ``freeze_focal``: hold the (shared) focal (preset intrinsics).
    ``callback(it, params, row)``: called after every iteration with the current (accepted) parameters and
    that iteration's history row (dict), e.g. to log metrics per iteration or to show progress.

    info: per iteration (numpy arrays) objective (held-gate value after the iteration), objective_official,
    damping (lam used), accepted, rho, step_cam (||dc||), step_depth (max |dl|), pred (model decrease),
    time (s since start); plus 'init_objective', 'fixed_frame', 'with_flow', 'n_cams', and 'final_objective' /
    'final_terms' (the official objective and its terms at the returned parameters, as floats).
    """
    if params.focals.shape[0] != 1:
        raise NotImplementedError("solve_lm: only a shared focal (AlignConfig.shared_focal=True) is supported")
    n = params.poses.shape[0]
    e = int(np.asarray(data.valid).sum())
    if params.pw_poses.shape[0] != e:
        raise ValueError(f"solve_lm: params have {params.pw_poses.shape[0]} pair poses but data has {e} edges")
    if params.log_depth.shape[1:] != data.pred_i.shape[1:3]:
        raise ValueError(f"solve_lm: depth maps {params.log_depth.shape} do not match predictions "
                         f"{data.pred_i.shape}")
    with_flow = flow_enabled(data, cfg) if lm.with_flow is None else bool(lm.with_flow)
    if with_flow and not flow_enabled(data, cfg):
        raise ValueError("solve_lm: with_flow=True but the data has no flows or flow_loss_weight is 0")
    frozen = np.zeros(n, bool)
    if frozen_frames is not None:
        ff = np.asarray(frozen_frames)
        if ff.dtype == bool:
            if ff.shape != (n,):
                raise ValueError(f"solve_lm: frozen_frames bool mask must be ({n},), got {ff.shape}")
            frozen = ff.copy()
        else:
            ff = ff.astype(int).reshape(-1)
            if ff.size and (ff.min() < 0 or ff.max() >= n):
                raise ValueError(f"solve_lm: frozen_frames must be in 0..{n - 1}, got {ff.tolist()}")
            frozen[ff] = True
    fixed = lm.fixed_frame
    if fixed is None:
        fixed = int(np.argmin(np.abs(np.asarray(params.poses[:, 4:7])).sum(-1)))
    if not 0 <= fixed < n:
        raise ValueError(f"solve_lm: fixed_frame must be in 0..{n - 1}, got {fixed}")
    pose_fixed = frozen if frozen.any() else np.arange(n) == fixed
    fixed_arrays = (jnp.asarray(pose_fixed), jnp.asarray(frozen), jnp.asarray(bool(freeze_focal)))
    tab = build_tables(data.ei, data.ej, data.valid)
    groups = occurrence_groups(tab, lm.max_groups) if lm.max_groups > 1 else None
    max_iters = lm.max_iters if max_iters is None else int(max_iters)
    dt = params.log_depth.dtype
    eps = jnp.asarray(lm.eps, dt)

    def evaluate(p, gated):
        h, o, fv, kept, terms = _evaluate(p, data, cfg, with_flow, gated)
        return float(h), float(o), float(fv), kept, terms

    gated = False
    cur, off, fv, kept, terms = evaluate(params, gated)  # terms: the objective's terms at params
    if with_flow and cfg.flow_loss_thre > 0 and fv > cfg.flow_loss_thre:
        gated = True
        cur, off, _, _, terms = evaluate(params, gated)
    init = cur
    lam, nu, rejects = lm.lam0, 2.0, 0
    hist = {k: [] for k in ("objective", "objective_official", "damping", "accepted", "rho", "step_cam",
                            "step_depth", "pred", "time")}
    t0 = time.perf_counter()
    for it in range(max_iters):
        trial, pred, _, sc, sd = _step(params, data, tab, jnp.asarray(lam, dt), cfg, with_flow, fixed_arrays, eps,
                                       jnp.asarray(gated), kept, lm.max_depth_step, lm.tile_pixels, groups,
                                       lm.hessian_stride)
        new, new_off, new_fv, new_kept, new_terms = evaluate(trial, gated)
        pred = float(pred)
        rho = (cur - new) / pred if pred > 0 else -1.0
        ok = bool(np.isfinite(new) and new < cur and np.isfinite(rho))
        hist["damping"].append(lam)
        if ok:
            rel = (cur - new) / max(abs(cur), 1e-30)
            params, cur, off, kept, terms = trial, new, new_off, new_kept, new_terms
            lam = lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu, rejects = 2.0, 0
            if with_flow and cfg.flow_loss_thre > 0:
                g_new = new_fv > cfg.flow_loss_thre
                if g_new != gated:
                    gated = g_new
                    cur, off, _, _, terms = evaluate(params, gated)
        else:
            lam, nu, rejects = lam * nu, nu * 2.0, rejects + 1
        for k, v in (("objective", cur), ("objective_official", off), ("accepted", ok), ("rho", rho),
                     ("step_cam", float(sc)), ("step_depth", float(sd)), ("pred", pred),
                     ("time", time.perf_counter() - t0)):
            hist[k].append(v)
        if callback is not None:
            callback(it, params, {k: v[-1] for k, v in hist.items()})
        if verbose:
            print(f"lm it {it:3d} obj {cur:.8f} lam {hist['damping'][-1]:.2e} rho {rho:+.3f} "
                  f"{'acc' if ok else 'rej'} |dc| {float(sc):.2e} |dl| {float(sd):.2e}", flush=True)
        if (ok and rel < lm.rtol) or lam > lm.lam_max or rejects >= lm.max_rejects:
            break
    info = {k: np.asarray(v) for k, v in hist.items()}
    info.update(init_objective=init, fixed_frame=fixed if not frozen.any() else None,
                frozen_frames=np.flatnonzero(frozen), with_flow=with_flow, n_cams=6 * n + 1 + 7 * e,
                final_objective=off, final_terms={k: float(v) for k, v in terms.items()})
    return params, info
