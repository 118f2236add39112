"""Differentiating the aligned result w.r.t. the pairwise predictions: implicit adjoint at the LM optimum.

``aligned_params(params0, data, cfg, lm)`` runs `lm.LMSolver` and returns its optimum ``p*`` as a function of
``data`` that ``jax.grad`` / ``jax.vjp`` can differentiate (w.r.t. ``pred_i``, ``pred_j``, ``conf_i``, ``conf_j``
and ``flow_ij`` / ``flow_ji`` when present). The solve itself is not differentiated (a Python loop with host-side
acceptance tests): the gradient comes from the implicit function theorem at the optimum.

Chart and gauge
---------------
The optimum is a stationary point in the tangent chart the LM steps in: ``p(z) = retract(p*, dc, dl)``
(`lm_blocks.retract`: so(3) / translation / log-scale / 20 ln f / log-depth increments, re-encoded into
the official parameterisation), ``z = (dl (N, H, W), dc (K,))``, ``K = 6N + 1 + 7E``. Exactly the
coordinates the LM holds are removed, read from the same `hold.Hold` (``Solution.hold``): the gauge (a
gauge frame's pose unless held poses fix the rigid motion; sigma_0 unless the common pair scale is a
physical unknown, as with frozen depths and ``norm_pw_scale=False``) and the held values. On the
remaining coordinates ``F(z, data) = objective(p(z), data)`` has ``grad_z F(0, data) = 0`` and a positive
definite Hessian ``H`` at a strict local minimum, so
    dz*/d data = -H^-1 d(grad_z F)/d data,    d L(p*)/d data = -(d grad_z F / d data)^T H^-1 (dp/dz)^T dL/dp.

The held coordinates have zero derivative (as in the solver, they never move).

Non-smooth pieces
-----------------
The alignment and temporal norms are differentiated as they are: correct wherever no norm is at 0 at the
optimum. That is NOT automatic: the objective is a sum of un-squared norms (a group-lasso-like problem),
whose minima often sit exactly on a kink - an alignment residual pinned at ||r|| ~ 0 (the LM's IRLS floor
``eps``) or two consecutive camera centres merged by the temporal term (t_rel = 0). There the re-solve is
only piecewise smooth (the pinned residual stays 0 under small changes, an equality constraint) and this
adjoint, which treats the norm as smooth, is wrong. :func:`nonsmooth_margins` reports the distances to
those kinks and :func:`stationarity` the chart gradient; check both when the derivative matters (a proper
treatment - active kinks as constraints, a KKT adjoint - is not implemented). The flow term's kept-element
mask (loss < pxl_thre), its normalising counts and the whole-term gate (flow_i + flow_j >
flow_loss_thre) are piecewise constant in z and data, so automatic differentiation holds them fixed at
their values at ``p*`` - the values the LM holds while it tries a step; the smooth-L1 switch |d| = 1 is a
kink of the second derivative only.

Linear solve (matrix-free)
--------------------------
The Hessian is never formed. Hessian-vector products are ``jax.jvp`` of ``jax.grad`` of the chunked,
checkpointed objective (forward-over-reverse). The depth-depth block of ``H`` is exactly diagonal (a
pixel's log-depth enters only its own residuals; the flow mask/counts have no derivative), so ONE HVP with
the all-ones depth vector gives that diagonal ``Dd``; the depths are eliminated exactly and conjugate
gradients run on the camera Schur complement ``S = C - B^T Dd^-1 B`` (K unknowns; one ``S v`` = 2 HVPs).
This takes the stiff per-pixel curvatures (1/||r|| of the norms) out of the iteration, so CG converges
in O(K) iterations at most, independently of H W.

One backward pass costs ``(3 + 2 n_cg)`` HVPs (diagonal, right-hand side, back-substitution, CG) plus one
forward-over-reverse product for the data cotangent. Eagerly (``jax.grad`` outside jit) each operator is
compiled once and the CG loop runs on the host; under ``jax.jit`` the same algebra uses ``jax.scipy.sparse.linalg.cg``
(one larger XLA graph, slower to compile). Memory: that of ``jax.grad(objective)`` plus a few (N, H, W) and (K,)
vectors. The CG has no preconditioner; its iteration count grows with the conditioning of S (K = 6N + 1 + 7E).

Regulariser: ``damping`` (default 0) solves ``(H + mu I) x = u``, mu = ``damping`` x a curvature scale (a bias,
only for a near-singular H); pixels with no positive depth curvature are held. Accuracy: the IRLS-LM stops at a
round-off floor; :func:`newton_polish` (exact Newton steps, same solve) goes below it (tests/align/test_implicit.py).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.hold import Hold
from monst3r_jax.align.kinks import nonsmooth_margins  # noqa: F401  (part of this module's API)
from monst3r_jax.align.lm import LMConfig, LMSolver, lm_config, lm_hold
from monst3r_jax.align.lm_blocks import n_cams, retract
from monst3r_jax.align.objective import AlignData, flow_enabled, objective
from monst3r_jax.align.params import AlignParams
from monst3r_jax.align.solution import Problem

DIFF_FIELDS = ("pred_i", "pred_j", "conf_i", "conf_j", "flow_ij", "flow_ji")


@dataclasses.dataclass(frozen=True)
class ImplicitConfig:
    """Backward-pass settings (hashable: a static argument)."""

    cg_tol: float = 1e-10  # relative residual of the Schur-complement CG
    cg_maxiter: int | None = None  # None: 10 K
    damping: float = 0.0  # regulariser mu (relative to the mean curvature), see the module docstring


@dataclasses.dataclass(frozen=True)
class _Spec:
    cfg: AlignConfig
    with_flow: bool
    hold: Hold  # with the gauge (`Hold.with_gauge`): the coordinates the solver held
    opts: ImplicitConfig


def _split(data: AlignData):
    diff = {k: getattr(data, k) for k in DIFF_FIELDS if getattr(data, k) is not None}
    rest = data._replace(**{k: None for k in diff})
    return diff, rest


def _free_masks(spec: _Spec, pose_fixed, n: int, e: int, dtype):
    """(N, 1, 1) depth mask and (K,) camera mask, 1 = free coordinate of the chart (``spec.hold``'s)."""
    fd = 1.0 - spec.hold.depth_fixed.astype(float)[:, None, None]
    return jnp.asarray(fd, dtype), jnp.asarray(~spec.hold.camera_fixed(e), dtype)


class _Ops(NamedTuple):
    hvp: object  # v -> H v on the free coordinates (held rows and columns are zero)
    pull: object  # ct -> u = (dp/dz)^T ct on the free coordinates
    mixed: object  # x -> -(d grad_z F / d data)^T x  (dict like diff)
    fd: jnp.ndarray  # (N, 1, 1) free depth frames
    fc: jnp.ndarray  # (K,) free camera coordinates


def _ops(spec: _Spec, p_hat: AlignParams, diff: dict, rest: AlignData, pose_fixed) -> _Ops:
    cfg = spec.cfg
    n, e = p_hat.poses.shape[0], p_hat.pw_poses.shape[0]
    dt = p_hat.log_depth.dtype
    fd, fc = _free_masks(spec, pose_fixed, n, e, dt)
    pose_fixed = jnp.asarray(pose_fixed, bool)
    epoch = cfg.flow_start_iter if spec.with_flow else 0
    p_hat = jax.lax.stop_gradient(p_hat)

    def chart(z):
        dl, dc = z
        return retract(p_hat, dc, dl, pose_fixed, cfg.norm_pw_scale)

    def F(z, d):
        return objective(chart(z), rest._replace(**d), cfg, epoch=epoch)[0]

    z0 = (jnp.zeros_like(p_hat.log_depth), jnp.zeros(n_cams(n, e), dt))
    grad_z, grad_d = jax.grad(F), jax.grad(F, argnums=1)

    def hvp(v):
        v = (v[0] * fd, v[1] * fc)
        hv = jax.jvp(lambda z: grad_z(z, diff), (z0,), (v,))[1]
        return hv[0] * fd, hv[1] * fc

    def pull(ct):
        ud, uc = jax.vjp(chart, z0)[1](ct)[0]
        return ud * fd, uc * fc

    def mixed(x):  # the z-directional derivative of grad_data F (forward-over-reverse)
        return jax.tree.map(lambda a: -a, jax.jvp(lambda z: grad_d(z, diff), (z0,), (x,))[1])

    return _Ops(hvp, pull, mixed, fd, fc)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _op_call(spec, name, p_hat, diff, rest, pose_fixed, arg):
    return getattr(_ops(spec, p_hat, diff, rest, pose_fixed), name)(arg)


def _backward(spec: _Spec, p_hat: AlignParams, diff: dict, rest: AlignData, pose_fixed, ct: AlignParams):
    """Cotangent of ``diff`` for the output cotangent ``ct`` (see the module docstring).

    Concrete inputs (eager ``jax.grad``): each operator is compiled once (``_op_call``) and the CG runs on
    the host, so the compiled graph holds one HVP, not one per use. Traced inputs (under ``jax.jit``): the
    same algebra with ``jax.scipy.sparse.linalg.cg`` (a larger graph to compile)."""
    opts = spec.opts
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((p_hat, diff, rest, pose_fixed, ct)))
    if traced:
        hvp, pull, mixed, fd, fc = _ops(spec, p_hat, diff, rest, pose_fixed)
    else:
        def call(name):
            return functools.partial(_op_call, spec, name, p_hat, diff, rest, pose_fixed)
        hvp, pull, mixed = call("hvp"), call("pull"), call("mixed")
        n, e = p_hat.poses.shape[0], p_hat.pw_poses.shape[0]
        fd, fc = _free_masks(spec, pose_fixed, n, e, p_hat.log_depth.dtype)
    xd, xc = _solve_h(hvp, fd, fc, pull(ct), opts, traced)
    return mixed((xd, xc))


def _solve_h(hvp, fd, fc, u, opts: ImplicitConfig, traced: bool):
    """x = H^-1 u on the free coordinates: depths eliminated exactly (diagonal block), CG on the Schur
    complement of the cameras."""
    zd, zc = jnp.zeros(fd.shape[:1] + u[0].shape[1:], fd.dtype), jnp.zeros(fc.shape, fc.dtype)
    Dd = hvp((fd * jnp.ones_like(zd), zc))[0]  # exact: the depth-depth block is diagonal
    mu_d = opts.damping * jnp.sum(Dd) / jnp.maximum(jnp.sum(Dd > 0), 1)
    mu_c = opts.damping * jnp.abs(hvp((zd, fc))[1]).mean() if opts.damping else 0.0
    Dd = Dd + mu_d
    ok = Dd > 1e-12 * jnp.max(Dd)
    inv_dd = jnp.where(ok, 1.0 / jnp.where(ok, Dd, 1.0), 0.0) * fd
    ud, uc = u

    def schur(xc):  # S xc = C xc - B^T Dd^-1 B xc (+ regulariser)
        bx = hvp((zd, xc))
        return bx[1] - hvp((inv_dd * bx[0], zc))[1] + mu_c * xc * fc

    rhs = uc - hvp((inv_dd * ud, zc))[1]
    maxiter = opts.cg_maxiter or 10 * fc.shape[0]
    if traced:
        xc, _ = jax.scipy.sparse.linalg.cg(schur, rhs, tol=opts.cg_tol, atol=0.0, maxiter=maxiter)
    else:
        xc = _host_cg(schur, rhs, opts.cg_tol, maxiter)
    xc = xc * fc
    xd = inv_dd * (ud - hvp((zd, xc))[0])
    return xd, xc


def _host_cg(A, b, tol: float, maxiter: int):
    """Plain conjugate gradients, stopping at ||r|| <= tol ||b||."""
    x = jnp.zeros_like(b)
    r = b
    pvec = r
    rr = float(jnp.vdot(r, r))
    stop = tol * tol * rr
    for _ in range(maxiter):
        if rr <= stop or rr == 0.0:
            break
        ap = A(pvec)
        alpha = rr / float(jnp.vdot(pvec, ap))
        x = x + alpha * pvec
        r = r - alpha * ap
        rr_new = float(jnp.vdot(r, r))
        pvec = r + (rr_new / rr) * pvec
        rr = rr_new
    return x


def _zero_cotangent(x):
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(x.shape, jax.dtypes.float0)


def _bwd(spec, res, ct):
    p_hat, diff, rest, pose_fixed = res
    g = _backward(spec, p_hat, diff, rest, pose_fixed, ct)
    return g, jax.tree.map(_zero_cotangent, rest)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _attach(spec: _Spec, p_hat: AlignParams, diff: dict, rest: AlignData, pose_fixed):
    return p_hat


def _attach_fwd(spec, p_hat, diff, rest, pose_fixed):
    return p_hat, (p_hat, diff, rest, pose_fixed)


def _attach_bwd(spec, res, ct):
    g, g_rest = _bwd(spec, res, ct)
    return (jax.tree.map(jnp.zeros_like, res[0]), g, g_rest, _zero_cotangent(res[3]))


_attach.defvjp(_attach_fwd, _attach_bwd)


class _InfoBox:
    """Carries the solver's info dict (host values) out of the custom_vjp primal (identity-hashed)."""

    def __init__(self):
        self.info = None


@dataclasses.dataclass(frozen=True)
class _SolveSpec:
    spec: _Spec
    lm: LMConfig
    box: _InfoBox


def _solve_primal(ss: _SolveSpec, params0, diff, rest):
    leaves = jax.tree.leaves((params0, diff, rest))
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        raise TypeError("aligned_params: runs the LM loop eagerly and cannot be traced (jax.jit/vmap/jvp); "
                        "solve with LMSolver and differentiate implicit_attach(p_star, ...) instead")
    sol = LMSolver(ss.lm).solve(params0, Problem(rest._replace(**diff), ss.spec.cfg), ss.spec.hold)
    ss.box.info = sol
    return sol.params, jnp.asarray(ss.spec.hold.pose_fixed)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _solve(ss: _SolveSpec, params0, diff, rest):
    return _solve_primal(ss, params0, diff, rest)[0]


def _solve_fwd(ss, params0, diff, rest):
    p_star, pose_fixed = _solve_primal(ss, params0, diff, rest)
    return p_star, (p_star, diff, rest, pose_fixed)


def _solve_bwd(ss, res, ct):
    g, g_rest = _bwd(ss.spec, res, ct)
    return jax.tree.map(jnp.zeros_like, res[0]), g, g_rest


_solve.defvjp(_solve_fwd, _solve_bwd)


def _with_flow(data, cfg, with_flow, name):
    wf = flow_enabled(data, cfg) if with_flow is None else bool(with_flow)
    if wf and not flow_enabled(data, cfg):
        raise ValueError(f"{name}: with_flow=True but the data has no flows or flow_loss_weight is 0")
    return wf


def implicit_attach(p_star: AlignParams, data: AlignData, cfg: AlignConfig, fixed_frame: int | None = None,
                    with_flow: bool | None = None, frozen_frames=None, freeze_focal: bool = False,
                    opts: ImplicitConfig = ImplicitConfig(), hold: Hold | None = None) -> AlignParams:
    """``p_star`` (an optimum of the objective for ``data``, e.g. from `LMSolver`) as a differentiable
    function of ``data``: the value is ``p_star``, the VJP the implicit adjoint. The held coordinates must be
    the ones the optimum was computed with: ``hold`` = ``Solution.hold``, or the shorthands ``fixed_frame``
    (the gauge frame, required when no frame is frozen), ``frozen_frames`` and ``freeze_focal``;
    ``with_flow`` = ``Solution.with_flow`` (None: whenever the data has flows).
    Jit-compatible (the arguments after ``cfg`` are static Python values)."""
    spec, pose_fixed = _gauge_spec(p_star, data, cfg, fixed_frame, with_flow, frozen_frames, freeze_focal,
                                   "implicit_attach", hold)
    spec = dataclasses.replace(spec, opts=opts)
    diff, rest = _split(data)
    return _attach(spec, p_star, diff, rest, pose_fixed)


def aligned_params(params0: AlignParams, data: AlignData, cfg: AlignConfig, lm: LMConfig = LMConfig(),
                   frozen_frames=None, freeze_focal: bool = False, opts: ImplicitConfig = ImplicitConfig(),
                   return_info: bool = False, hold: Hold | None = None):
    """LM optimum of the objective from ``params0`` (`LMSolver`), differentiable w.r.t. the float fields
    of ``data`` by the implicit adjoint (module docstring); no gradient flows to ``params0``. ``hold`` (or
    the shorthands ``frozen_frames`` / ``freeze_focal``): held values; the gauge is added as the LM does.

    Eager (not under ``jax.jit``); works under ``jax.grad`` / ``jax.vjp``. The derivative is exact only at
    a stationary point: solve to a tight ``lm.rtol`` when the gradient matters. Returns ``params`` or
    ``(params, solution)`` (the `Solution`) with ``return_info``.
    """
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(params0)):  # the hold reads params0's values
        raise TypeError("aligned_params: runs the LM loop eagerly and cannot be traced (jax.jit/vmap/jvp); "
                        "solve with LMSolver and differentiate implicit_attach(p_star, ...) instead")
    if hold is None:
        hold = Hold.frames(params0.poses.shape[0], frozen=frozen_frames, focal=freeze_focal,
                           name="aligned_params: frozen_frames")
    # the objective the LM minimises (its temporal weight), applied once here: the solve below gets it as is
    cfg, lm = lm_config(cfg, params0.poses.shape[0], lm), dataclasses.replace(lm, temporal_ref_frames=None)
    spec = _Spec(cfg=cfg, with_flow=_with_flow(data, cfg, lm.with_flow, "aligned_params"),
                 hold=lm_hold(params0, cfg, lm, hold), opts=opts)
    ss = _SolveSpec(spec=spec, lm=lm, box=_InfoBox())
    diff, rest = _split(data)
    out = _solve(ss, params0, diff, rest)
    return (out, ss.box.info) if return_info else out


def _gauge_spec(p, data, cfg, fixed_frame, with_flow, frozen_frames, freeze_focal, name, hold=None):
    n = p.poses.shape[0]
    if hold is None:
        hold = Hold.frames(n, frozen=frozen_frames, focal=freeze_focal, name=f"{name}: frozen_frames")
        if not any(hold.poses) and (fixed_frame is None or not 0 <= int(fixed_frame) < n):
            raise ValueError(f"{name}: fixed_frame must be in 0..{n - 1} (Solution.hold.gauge_frame) when no "
                             f"frames are frozen, got {fixed_frame}")
        hold = hold.with_gauge(p, cfg.norm_pw_scale, fixed_frame)
    elif hold.n != n:
        raise ValueError(f"{name}: the hold is for {hold.n} frames, the parameters have {n}")
    spec = _Spec(cfg=cfg, with_flow=_with_flow(data, cfg, with_flow, name), hold=hold, opts=ImplicitConfig())
    return spec, jnp.asarray(hold.pose_fixed)


@functools.partial(jax.jit, static_argnums=0)
def _chart_grad(spec, p, diff, rest, pose_fixed):
    ops = _ops(spec, p, diff, rest, pose_fixed)
    n, e = p.poses.shape[0], p.pw_poses.shape[0]
    z0 = (jnp.zeros_like(p.log_depth), jnp.zeros(n_cams(n, e), p.log_depth.dtype))
    g = jax.grad(lambda z: objective(retract(p, z[1], z[0], pose_fixed, spec.cfg.norm_pw_scale), rest._replace(**diff),
                                     spec.cfg, epoch=spec.cfg.flow_start_iter if spec.with_flow else 0)[0])(z0)
    return g[0] * ops.fd, g[1] * ops.fc


def stationarity(p: AlignParams, data: AlignData, cfg: AlignConfig, fixed_frame: int | None = None,
                 with_flow: bool | None = None, frozen_frames=None, freeze_focal: bool = False):
    """Gradient of the objective in the solver's chart at ``p`` on the free coordinates: ((N, H, W), (K,)).
    The implicit adjoint assumes it is ~0 (an unconverged solve biases the derivative)."""
    spec, pose_fixed = _gauge_spec(p, data, cfg, fixed_frame, with_flow, frozen_frames, freeze_focal,
                                   "stationarity")
    diff, rest = _split(data)
    return _chart_grad(spec, p, diff, rest, pose_fixed)


def newton_polish(p: AlignParams, data: AlignData, cfg: AlignConfig, fixed_frame: int | None = None,
                  with_flow: bool | None = None, frozen_frames=None, freeze_focal: bool = False, steps: int = 2,
                  opts: ImplicitConfig = ImplicitConfig()) -> AlignParams:
    """``steps`` exact Newton steps on the chart gradient from ``p`` (same gauge as the `LMSolver`; same
    matrix-free Hessian solve as the adjoint). Near a smooth strict minimum this converges quadratically,
    below the floor where the IRLS-LM (linearly convergent, acceptance by objective comparisons) stops;
    no line search, so start from an `LMSolver` optimum. Eager only."""
    spec, pose_fixed = _gauge_spec(p, data, cfg, fixed_frame, with_flow, frozen_frames, freeze_focal,
                                   "newton_polish")
    spec = dataclasses.replace(spec, opts=opts)
    diff, rest = _split(data)
    n, e = p.poses.shape[0], p.pw_poses.shape[0]
    fd, fc = _free_masks(spec, pose_fixed, n, e, p.log_depth.dtype)
    for _ in range(steps):
        g = _chart_grad(spec, p, diff, rest, pose_fixed)
        hvp = functools.partial(_op_call, spec, "hvp", p, diff, rest, pose_fixed)
        xd, xc = _solve_h(hvp, fd, fc, g, opts, traced=False)
        p = _retract_jit(p, -xc, -xd, pose_fixed, cfg.norm_pw_scale)
    return p


_retract_jit = jax.jit(retract, static_argnums=4)
