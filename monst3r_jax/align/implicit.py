"""Differentiating the aligned result w.r.t. the pairwise predictions: implicit adjoint at the LM optimum.

``aligned_params(params0, data, cfg, lm)`` runs :func:`lm.solve_lm` and returns its optimum ``p*`` as a
function of ``data`` that ``jax.grad`` / ``jax.vjp`` can differentiate (w.r.t. ``pred_i``, ``pred_j``,
``conf_i``, ``conf_j`` and, when present, ``flow_ij`` / ``flow_ji``). The solve itself is not differentiated
(it is a Python loop with host-side acceptance tests): the gradient comes from the implicit function
theorem at the optimum.

Chart and gauge
---------------
The optimum is a stationary point in the tangent chart the LM steps in: ``p(z) = retract(p*, dc, dl)``
(`lm_blocks.retract`: so(3) / translation / log-scale / 20 ln f / log-depth increments, re-encoded into
the official parameterisation), ``z = (dl (N, H, W), dc (K,))``, ``K = 6N + 1 + 7E``. The objective is
invariant to a rigid world motion and to a common shift of the raw pair log-scales, so exactly the
coordinates the LM holds are removed: the pose of the gauge frame (``info['fixed_frame']``; with
``frozen_frames`` their poses and depths instead), sigma_0, and the focal with ``freeze_focal``. On the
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

Cost of one backward pass: ``(3 + 2 n_cg)`` HVPs (diagonal, right-hand side, back-substitution, CG) plus
one forward-over-reverse product for the data cotangent; one HVP is ~3-4x an objective + gradient
evaluation. Eagerly (``jax.grad`` outside jit) each operator is compiled once and the CG loop runs on the
host; under ``jax.jit`` the same algebra uses ``jax.scipy.sparse.linalg.cg`` (one larger XLA graph; on the
loaded 2-core CPU, 6 x 10 test problem: first eager grad ~33 s, first jitted value_and_grad ~51 s, both
mostly compilation; cotangents equal to 2e-11 relative).
Memory: that of ``jax.grad(objective)`` plus a few (N, H, W) and (K,) vectors (no (E, H, W, .)
intermediate beyond the objective's own chunks). The CG has no preconditioner; its iteration count grows
with the conditioning of S (K = 6N + 1 + 7E: 1475 for N = 24, E = 190), so a camera-block preconditioner
would be the next step for large graphs.

Regulariser: ``damping`` (default 0) adds ``damping`` times a curvature scale (the mean depth diagonal for
the depths, mean |H 1| over the free camera coordinates for the cameras), i.e. solves ``(H + mu I) x = u``:
a documented bias, only for a (near) singular H (e.g. a frame whose depths see no residual). Pixels whose
depth curvature is not positive (zero confidence everywhere) are treated as held (their row is zero).

Accuracy: the adjoint is the derivative of the exact stationary point. The IRLS-LM converges linearly and
stops at a round-off floor (it compares objective values): on the 6 x 10 test problem in float64 its
chart gradient was ~4e-9 at rtol 1e-15; :func:`newton_polish` (exact Newton steps with the same solve)
takes it to < 1e-11. Finite differences of the polished re-solve match the adjoint to <= 7e-7 relative
(tests/align/test_implicit.py).

``aligned_params`` runs eagerly (like ``solve_lm``), under ``jax.grad``/``jax.vjp`` but not under
``jax.jit``; :func:`implicit_attach` attaches the same adjoint to an optimum obtained any other way and
can be used under ``jax.jit``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.lm import LMConfig, solve_lm
from monst3r_jax.align.lm_blocks import n_cams, retract
from monst3r_jax.align.objective import AlignData, flow_enabled, objective
from monst3r_jax.align.params import AlignParams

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
    depth_fixed: tuple  # (N,) bool: frozen frames
    focal_fixed: bool
    opts: ImplicitConfig


def _split(data: AlignData):
    diff = {k: getattr(data, k) for k in DIFF_FIELDS if getattr(data, k) is not None}
    rest = data._replace(**{k: None for k in diff})
    return diff, rest


def _free_masks(spec: _Spec, pose_fixed, n: int, e: int, dtype):
    """(N, 1, 1) depth mask and (K,) camera mask, 1 = free coordinate of the chart; ``pose_fixed`` (N,) bool."""
    fixed = jnp.concatenate([jnp.repeat(jnp.asarray(pose_fixed, bool), 6),
                             jnp.full((1,), spec.focal_fixed), jnp.zeros(7 * e, bool)])
    fixed = fixed.at[6 * n + 1 + 6].set(True)  # sigma_0: the common log-scale shift
    fd = 1.0 - np.asarray(spec.depth_fixed, float)[:, None, None]
    return jnp.asarray(fd, dtype), (~fixed).astype(dtype)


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
    frozen: tuple  # (N,) bool
    box: _InfoBox


def _solve_primal(ss: _SolveSpec, params0, diff, rest):
    leaves = jax.tree.leaves((params0, diff, rest))
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        raise TypeError("aligned_params: runs the LM loop eagerly and cannot be traced (jax.jit/vmap/jvp); "
                        "solve with solve_lm and differentiate implicit_attach(p_star, ...) instead")
    frozen = np.asarray(ss.frozen, bool)
    p_star, info = solve_lm(params0, rest._replace(**diff), ss.spec.cfg, ss.lm,
                            frozen_frames=frozen if frozen.any() else None, freeze_focal=ss.spec.focal_fixed)
    ss.box.info = info
    n = params0.poses.shape[0]
    pose_fixed = frozen if frozen.any() else np.arange(n) == info["fixed_frame"]
    return p_star, jnp.asarray(pose_fixed)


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


def _frame_mask(sel, n: int, name: str) -> np.ndarray:
    m = np.zeros(n, bool)
    if sel is None:
        return m
    sel = np.asarray(sel)
    if sel.dtype == bool:
        if sel.shape != (n,):
            raise ValueError(f"{name}: bool frame mask must be ({n},), got {sel.shape}")
        return sel.copy()
    sel = sel.astype(int).reshape(-1)
    if sel.size and (sel.min() < 0 or sel.max() >= n):
        raise ValueError(f"{name}: frame indices must be in 0..{n - 1}, got {sel.tolist()}")
    m[sel] = True
    return m


def _with_flow(data, cfg, with_flow, name):
    wf = flow_enabled(data, cfg) if with_flow is None else bool(with_flow)
    if wf and not flow_enabled(data, cfg):
        raise ValueError(f"{name}: with_flow=True but the data has no flows or flow_loss_weight is 0")
    return wf


def implicit_attach(p_star: AlignParams, data: AlignData, cfg: AlignConfig, fixed_frame: int | None = None,
                    with_flow: bool | None = None, frozen_frames=None, freeze_focal: bool = False,
                    opts: ImplicitConfig = ImplicitConfig()) -> AlignParams:
    """``p_star`` (an optimum of the objective for ``data``, e.g. from ``solve_lm``) as a differentiable
    function of ``data``: the value is ``p_star``, the VJP the implicit adjoint. The gauge must be the one
    the optimum was computed with: ``fixed_frame`` = ``info['fixed_frame']`` of ``solve_lm`` (ignored when
    ``frozen_frames`` is given), ``with_flow`` = ``info['with_flow']`` (None: whenever the data has flows).
    Jit-compatible (the arguments after ``cfg`` are static Python values)."""
    spec, pose_fixed = _gauge_spec(p_star, data, cfg, fixed_frame, with_flow, frozen_frames, freeze_focal,
                                   "implicit_attach")
    spec = dataclasses.replace(spec, opts=opts)
    diff, rest = _split(data)
    return _attach(spec, p_star, diff, rest, pose_fixed)


def aligned_params(params0: AlignParams, data: AlignData, cfg: AlignConfig, lm: LMConfig = LMConfig(),
                   frozen_frames=None, freeze_focal: bool = False, opts: ImplicitConfig = ImplicitConfig(),
                   return_info: bool = False):
    """LM optimum of the objective from ``params0`` (``solve_lm``), differentiable w.r.t. the float fields
    of ``data`` by the implicit adjoint (module docstring); no gradient flows to ``params0``.

    Eager (not under ``jax.jit``); works under ``jax.grad`` / ``jax.vjp``. The derivative is exact only at
    a stationary point: solve to a tight ``lm.rtol`` when the gradient matters. Returns ``params`` or
    ``(params, info)`` (``solve_lm``'s info) with ``return_info``.
    """
    n = params0.poses.shape[0]
    frozen = _frame_mask(frozen_frames, n, "aligned_params: frozen_frames")
    spec = _Spec(cfg=cfg, with_flow=_with_flow(data, cfg, lm.with_flow, "aligned_params"),
                 depth_fixed=tuple(bool(b) for b in frozen), focal_fixed=bool(freeze_focal), opts=opts)
    ss = _SolveSpec(spec=spec, lm=lm, frozen=tuple(bool(b) for b in frozen), box=_InfoBox())
    diff, rest = _split(data)
    out = _solve(ss, params0, diff, rest)
    return (out, ss.box.info) if return_info else out


def _gauge_spec(p, data, cfg, fixed_frame, with_flow, frozen_frames, freeze_focal, name):
    n = p.poses.shape[0]
    frozen = _frame_mask(frozen_frames, n, f"{name}: frozen_frames")
    if frozen.any():
        pose_fixed = frozen
    else:
        if fixed_frame is None or not 0 <= int(fixed_frame) < n:
            raise ValueError(f"{name}: fixed_frame must be in 0..{n - 1} (info['fixed_frame'] of "
                             f"solve_lm) when no frames are frozen, got {fixed_frame}")
        pose_fixed = np.arange(n) == int(fixed_frame)
    spec = _Spec(cfg=cfg, with_flow=_with_flow(data, cfg, with_flow, name),
                 depth_fixed=tuple(bool(b) for b in frozen), focal_fixed=bool(freeze_focal), opts=ImplicitConfig())
    return spec, jnp.asarray(pose_fixed)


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


def nonsmooth_margins(p: AlignParams, data: AlignData, cfg: AlignConfig) -> dict:
    """Distances of ``p`` from the objective's kinks (host floats): ``align`` = min ||r|| over the alignment
    residuals with positive weight, ``temporal_rot`` / ``temporal_trans`` = min ||R_rel - I||_F / ||t_rel||
    over consecutive frames (inf for one frame). Where one is ~0 the optimum sits on a kink and the implicit
    derivative (which differentiates the norm as if smooth there) is not the derivative of the re-solve."""
    from monst3r_jax.align.params import cam_to_world, focal_values, pair_transforms, principal_point
    from monst3r_jax.geometry.camera import depth_to_points, transform_points

    n, h, w = p.log_depth.shape
    e = p.pw_poses.shape[0]
    c2w = cam_to_world(p)
    pp = jnp.broadcast_to(principal_point((h, w), p.log_depth.dtype), (n, 2))
    world = transform_points(c2w, depth_to_points(jnp.exp(p.log_depth), focal_values(p), pp))  # (N, H, W, 3)
    P = pair_transforms(p, cfg.norm_pw_scale)

    def edge(k):  # one edge at a time: no (E, H, W, 3) temporaries
        big = jnp.asarray(jnp.inf, world.dtype)
        out = []
        for fr, pred, conf in ((data.ei, data.pred_i, data.conf_i), (data.ej, data.pred_j, data.conf_j)):
            r = jnp.linalg.norm(world[fr[k]] - transform_points(P[k], pred[k]), axis=-1)
            out.append(jnp.min(jnp.where(conf[k] > 1, r, big)))  # weight ln conf > 0
        return jnp.minimum(*out)

    align = float(jnp.min(jax.lax.map(edge, jnp.arange(e))))
    if n < 2:
        return dict(align=align, temporal_rot=float("inf"), temporal_trans=float("inf"))
    R, t = c2w[:, :3, :3], c2w[:, :3, 3]
    rrel = jnp.einsum("nji,njk->nik", R[:-1], R[1:]) - jnp.eye(3, dtype=R.dtype)
    trel = jnp.einsum("nji,nj->ni", R[:-1], t[1:] - t[:-1])
    return dict(align=align, temporal_rot=float(jnp.min(jnp.linalg.norm(rrel.reshape(n - 1, 9), axis=-1))),
                temporal_trans=float(jnp.min(jnp.linalg.norm(trel, axis=-1))))


def newton_polish(p: AlignParams, data: AlignData, cfg: AlignConfig, fixed_frame: int | None = None,
                  with_flow: bool | None = None, frozen_frames=None, freeze_focal: bool = False, steps: int = 2,
                  opts: ImplicitConfig = ImplicitConfig()) -> AlignParams:
    """``steps`` exact Newton steps on the chart gradient from ``p`` (same gauge as ``solve_lm``; same
    matrix-free Hessian solve as the adjoint). Near a smooth strict minimum this converges quadratically,
    below the floor where the IRLS-LM (linearly convergent, acceptance by objective comparisons) stops;
    no line search, so start from a solve_lm optimum. Eager only."""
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
