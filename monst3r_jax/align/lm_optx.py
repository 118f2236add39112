"""Reference path: IRLS with ``optimistix.least_squares`` (Gauss-Newton or Levenberg-Marquardt) as the inner solver.

The official objective (PIPELINE §5.4) is a sum of robust terms (un-squared norms, smooth-L1), not a least-squares
problem. Written as square-root residuals it can be handed to optimistix directly, but sqrt(||r||) has unbounded
curvature at a zero residual, and the stock LM stalls there (the earlier version of this module never reported
success on the exact synthetic problems). So this path does what `lm.py` does, with optimistix in place of the
structured linear algebra:

* **outer loop (IRLS)**: at the current iterate every robust term is replaced by its quadratic majoriser, i.e.
  fixed weights: alignment c / (A max(||r||, eps)) per pixel and view, temporal w_t / max(||r||, eps) per norm,
  flow (w_f / n_kept) x Huber weight (1 on the quadratic branch, 1/|d| beyond) per kept element; the kept set,
  the counts and the gate are held during the inner solve, as in `lm.py`;
* **inner solve**: ``optimistix.least_squares`` on the weighted residuals ``weighted_residuals(y, args)`` (y =
  the official parameter pytree, data and weights in ``args``) with ``optimistix.GaussNewton`` or
  ``optimistix.LevenbergMarquardt`` for a few steps;
* the outer loop stops when the official objective decreases by less than ``rtol`` (relative) or increases (the
  previous iterate is kept). The majoriser touches the objective at the current iterate and lies above it
  elsewhere, so any decrease of the weighted problem decreases the objective.

Trade-off vs `lm.LMSolver`: optimistix knows nothing about the diagonal depth block; with the default dense linear
solvers (``lineax.AutoLinearSolver(well_posed=False)`` for Gauss-Newton, ``lineax.QR`` for LM) it materialises
the (residuals x (N H W + 7N + 8E + 1)) Jacobian, so this is usable on small problems only (tests, a few
thousand pixels). The structured IRLS/Schur solver (`lm.py`) is the fast default.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.hold import Hold
from monst3r_jax.align.objective import AlignData, flow_enabled, objective
from monst3r_jax.align.params import AlignParams, cam_to_world, intrinsics, pair_transforms, principal_point
from monst3r_jax.align.solution import OptxHistory, Problem, Solution, Stop
from monst3r_jax.geometry.camera import depth_to_points, transform_points
from monst3r_jax.geometry.egoflow import ego_flow
from monst3r_jax.geometry.robust import smooth_l1


def raw_residuals(params: AlignParams, data: AlignData, cfg: AlignConfig, with_flow: bool) -> dict:
    """The objective's residual vectors before any norm: align_i / align_j (E, H, W, 3), temporal rr (N-1, 9)
    and rt (N-1, 3), and with the flow the masked flow differences flow_i / flow_j (E, 2, H, W)."""
    n, h, w = params.log_depth.shape
    e = params.pw_poses.shape[0]
    c2w, K = cam_to_world(params), intrinsics(params)
    depth = jnp.exp(params.log_depth)
    pp = jnp.broadcast_to(principal_point((h, w), depth.dtype), (n, 2))
    world = transform_points(c2w, depth_to_points(depth, K[:, 0, 0], pp))
    P = pair_transforms(params, cfg.norm_pw_scale)
    ei, ej = data.ei[:e], data.ej[:e]
    R0, R1, t0, t1 = c2w[:-1, :3, :3], c2w[1:, :3, :3], c2w[:-1, :3, 3], c2w[1:, :3, 3]
    out = {"align_i": world[ei] - transform_points(P, data.pred_i[:e]),
           "align_j": world[ej] - transform_points(P, data.pred_j[:e]),
           "rr": (jnp.swapaxes(R0, 1, 2) @ R1 - jnp.eye(3, dtype=R0.dtype)).reshape(-1, 9),
           "rt": jnp.einsum("nji,nj->ni", R0, t1 - t0)}
    if with_flow:
        for key, src, dst, fl in (("flow_i", ei, ej, data.flow_ij[:e]), ("flow_j", ej, ei, data.flow_ji[:e])):
            m = data.static[src][:, None].astype(depth.dtype)
            out[key] = ego_flow(depth[src], K[src], K[dst], c2w[src], c2w[dst]) * m - fl * m
    return out


def irls_weights(params: AlignParams, data: AlignData, cfg: AlignConfig, with_flow: bool, eps):
    """IRLS weights at ``params`` (module docstring): 1/2 sum w r^2 has the objective's value and gradient
    there (up to a constant). The flow weights come from the same pass over the flows as the official gate
    (flow_i + flow_j > flow_loss_thre: flow weights 0) and the kept counts."""
    r = raw_residuals(params, data, cfg, with_flow)
    e = params.pw_poses.shape[0]

    def inv_norm(v):
        return 1.0 / jnp.maximum(jnp.sqrt(jnp.sum(v * v, -1)), eps)

    wt = cfg.temporal_smoothing_weight
    out = {"align_i": jnp.log(data.conf_i[:e]) * inv_norm(r["align_i"]) / data.area,
           "align_j": jnp.log(data.conf_j[:e]) * inv_norm(r["align_j"]) / data.area,
           "rr": wt * inv_norm(r["rr"]), "rt": wt * cfg.translation_weight * inv_norm(r["rt"])}
    if with_flow:
        hub, mean_loss, n_kept = {}, [], []
        for key, src in (("flow_i", data.ei[:e]), ("flow_j", data.ej[:e])):
            d = r[key]
            ad = jnp.abs(d)
            loss = smooth_l1(d, 0.0)
            kept = data.static[src][:, None] & (loss < cfg.pxl_thre)
            n = jnp.maximum(jnp.sum(kept, dtype=d.dtype), 1.0)
            mean_loss.append(jnp.sum(jnp.where(kept, loss, 0.0)) / n)
            n_kept.append(n)
            hub[key] = kept * jnp.where(ad < 1.0, 1.0, 1.0 / jnp.maximum(ad, 1.0))
        gated = (cfg.flow_loss_thre > 0) & (mean_loss[0] + mean_loss[1] > cfg.flow_loss_thre)
        for k, key in enumerate(("flow_i", "flow_j")):
            out[key] = jnp.where(gated, 0.0, cfg.flow_loss_weight / n_kept[k]) * hub[key]
    return jax.tree.map(jax.lax.stop_gradient, out)


def weighted_residuals(params: AlignParams, args):
    """Residuals of the IRLS model, ``args = (data, cfg, weights)``: 1/2 sum r^2 = 1/2 sum w ||raw||^2."""
    data, cfg, weights = args
    r = raw_residuals(params, data, cfg, "flow_i" in weights)
    out = {}
    for k, v in r.items():
        w = jnp.sqrt(weights[k])
        out[k] = v * (w[..., None] if k in ("align_i", "align_j", "rr", "rt") else w)
    return out


_INNER = {"gauss_newton": optx.GaussNewton, "lm": optx.LevenbergMarquardt}


@eqx.filter_jit  # arrays traced; cfg, the solver, step count, flags and eps static (one compile per setting)
def _outer_step(p, data, cfg, inner, inner_steps, with_flow, eps, epoch):
    weights = irls_weights(p, data, cfg, with_flow, jnp.asarray(eps, p.log_depth.dtype))
    sol = optx.least_squares(weighted_residuals, inner, p, args=(data, cfg, weights), max_steps=inner_steps,
                             throw=False)
    return sol.value, sol.result, sol.stats["num_steps"], objective(sol.value, data, cfg, epoch=epoch)[0]


def solve_lm_optx(params: AlignParams, data: AlignData, cfg: AlignConfig, solver: str = "gauss_newton",
                  outer_iters: int = 20, inner_steps: int = 5, rtol: float = 1e-6, eps: float = 1e-6,
                  with_flow: bool | None = None, linear_solver: lx.AbstractLinearSolver | None = None):
    """IRLS (outer) x ``optimistix.least_squares`` (inner, ``solver`` 'gauss_newton' or 'lm'). Small problems only.

    Returns ``(params, info)``: info['objective'] (official objective after every accepted outer iteration,
    the start first), info['inner_steps'] and info['inner_results'] (optimistix steps and ``optimistix.RESULTS``
    of each accepted outer iteration), info['with_flow'].
    """
    if solver not in _INNER:
        raise ValueError(f"solve_lm_optx: solver must be one of {sorted(_INNER)}, got {solver!r}")
    with_flow = flow_enabled(data, cfg) if with_flow is None else bool(with_flow)
    if with_flow and not flow_enabled(data, cfg):
        raise ValueError("solve_lm_optx: with_flow=True but the data has no flows or flow_loss_weight is 0")
    epoch = cfg.flow_start_iter if with_flow else 0
    # the problem has null directions (rigid world motion, quaternion norms): Gauss-Newton needs a linear solver
    # for rank-deficient systems (min-norm least squares); LM's damping makes QR well posed
    if linear_solver is None:
        linear_solver = lx.AutoLinearSolver(well_posed=False) if solver == "gauss_newton" else lx.QR()
    inner = _INNER[solver](rtol=1e-10, atol=1e-12, linear_solver=linear_solver)
    cur = float(objective(params, data, cfg, epoch=epoch)[0])
    hist, steps, results = [cur], [], []
    for _ in range(outer_iters):
        trial, result, n_steps, new = _outer_step(params, data, cfg, inner, inner_steps, with_flow, eps, epoch)
        new = float(new)
        if not np.isfinite(new) or new >= cur:
            break
        params = trial
        steps.append(int(n_steps))
        results.append(result)
        hist.append(new)
        if (cur - new) <= rtol * abs(cur):
            break
        cur = new
    return params, {"objective": np.asarray(hist), "inner_steps": np.asarray(steps), "inner_results": results,
                    "with_flow": with_flow}


@dataclasses.dataclass(frozen=True)
class OptxSolver:
    """`solve_lm_optx` as a solver object (a reference for small problems; it holds no coordinates: the
    null directions are handled by its rank-revealing linear solves)."""

    inner: str = "gauss_newton"  # or 'lm'
    outer_iters: int = 20
    inner_steps: int = 5
    rtol: float = 1e-6
    eps: float = 1e-6
    with_flow: bool | None = None

    name = "optx"

    def solve(self, params0: AlignParams, problem: Problem, hold: Hold | None = None) -> Solution:
        data, cfg = problem.data, problem.cfg
        if hold is not None and hold.any_values:
            raise NotImplementedError("OptxSolver: held values are not supported (use LMSolver or AdamSolver)")
        p, info = solve_lm_optx(params0, data, cfg, self.inner, self.outer_iters, self.inner_steps, self.rtol,
                                self.eps, self.with_flow)
        wf = info["with_flow"]
        total, terms = objective(p, data, cfg, epoch=cfg.flow_start_iter if wf else 0)
        obj = info["objective"]
        stop = Stop.CONVERGED if len(obj) < self.outer_iters + 1 else Stop.MAX_ITERS
        return Solution(params=p, objective=float(total), terms={k: float(v) for k, v in terms.items()},
                        history=OptxHistory(obj, info["inner_steps"], info["inner_results"]), stop=stop,
                        hold=Hold.frames(params0.poses.shape[0]) if hold is None else hold, with_flow=wf)
