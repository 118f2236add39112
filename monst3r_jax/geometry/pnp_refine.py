"""Pose refinement on inliers and reprojection scoring for PnP.

Two refiners share one residual definition (pixel reprojection error, y = (rotvec update, translation));
:func:`refine_pose_gn` can minimise SQPnP's object-space error instead (``cost='object'``):
* :func:`refine_pose_gn` (default): a fixed number of damped Gauss-Newton (Levenberg-Marquardt) steps
  with the analytic 2x6 Jacobian per point and 6x6 normal equations. Fixed trip count, no while loop:
  cheap under vmap (measured ~0.25 ms per step for 4k points on a loaded 2-core CPU).
* :func:`refine_pose` : ``optimistix.least_squares`` with Gauss-Newton + normal-equation Cholesky on the
  same residual function ``_residuals(y, args)``. Same optimum, but ~1.7 ms per step on CPU for 8k
  points (materialised Jacobian in a while loop; the default QR / LM variants were 5-10x slower still),
  i.e. slower than the whole cv2 call, hence not the default.

Coordinates: world points are pre-normalised by the caller (centred, unit RMS radius), image points are
normalised image coordinates ``m = (pixel - pp) / f``; the pose is world-to-camera ``c = R x + t``.
Reprojection errors are reported in pixels (``f * |c_xy / c_z - m|``).

Layout: points are **structure-of-arrays**, x (3, P) and m (2, P): elementwise work on (P, 3) arrays
(minor dimension 3) was measured 10-50x slower on CPU than on contiguous (P,) rows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from monst3r_jax.geometry.rotation import rotvec_to_rotmat

__all__ = ["count_inliers", "inlier_mask", "refine_pose", "refine_pose_gn", "sample_masked"]

_MIN_DEPTH = 1e-6
_HI = jax.lax.Precision.HIGHEST  # full fp32 on GPU/TPU as well


def _transform(R, t, x):
    """c = R x + t written elementwise (a K=3 dot_general is slow on CPU): R (..., 3, 3), t (..., 3),
    x (3, P) -> three (..., P) arrays."""
    xs = (x[0], x[1], x[2])
    return tuple(
        R[..., i, 0, None] * xs[0] + R[..., i, 1, None] * xs[1] + R[..., i, 2, None] * xs[2] + t[..., i, None]
        for i in range(3)
    )


def inlier_mask(R, t, x, m, valid, thr_norm):
    """Inliers of one pose.

    R (..., 3, 3), t (..., 3) world-to-camera; x (3, P) points; m (2, P) normalised image coords;
    valid (P,) bool; thr_norm = threshold_px / f (scalar). Returns (..., P) bool. A point is an inlier when
    it is in front of the camera and its reprojection error is below the threshold; the test is written
    without a division: |c_xy - c_z m|^2 < thr^2 c_z^2.
    """
    c0, c1, z = _transform(R, t, x)
    e2 = (c0 - z * m[0]) ** 2 + (c1 - z * m[1]) ** 2
    return valid & (z > _MIN_DEPTH) & (e2 < (thr_norm * z) ** 2)


def count_inliers(R, t, x, m, valid, thr_norm):
    """(..., ) int32 number of inliers of each pose (see :func:`inlier_mask`)."""
    return jnp.sum(inlier_mask(R, t, x, m, valid, thr_norm), axis=-1, dtype=jnp.int32)


def sample_masked(key, weights_mask, shape, cum=None):
    """Indices drawn uniformly (with replacement) among the True entries of ``weights_mask`` (P,).

    Inverse-CDF sampling on the cumulative count (pass ``cum`` = its cumsum to reuse it), so the shape is
    static and it vmaps. With no True entry the indices are 0 (callers gate on the count).
    """
    if cum is None:
        cum = jnp.cumsum(weights_mask.astype(jnp.int32))
    n = cum[-1]
    r = jax.random.randint(key, shape, 0, jnp.maximum(n, 1))
    return jnp.clip(jnp.searchsorted(cum, r + 1, side="left"), 0, weights_mask.shape[0] - 1)


def _residuals(y, args):
    """Weighted pixel reprojection residuals (2, K); y = (rotvec update (3), translation (3))."""
    R0, x, m, w, f = args
    R = jnp.matmul(rotvec_to_rotmat(y[:3]), R0, precision=_HI)
    c0, c1, z = _transform(R, y[3:], x)
    zs = jnp.where(z > _MIN_DEPTH, z, _MIN_DEPTH)
    return jnp.stack([c0 / zs - m[0], c1 / zs - m[1]]) * (f * w)


def refine_pose(R0, t0, x, m, w, f, max_steps: int = 10):
    """Least-squares reprojection refinement of a world-to-camera pose on weighted points.

    R0 (3, 3), t0 (3,) start; x (3, K), m (2, K), w (K,) weights (1 for inliers, 0 otherwise); f scalar.
    The rotation is parameterised as exp([omega]) R0 (a local update, no singularity), the translation
    directly. Returns (R, t, ok); ok is False when the solver produced non-finite values.
    """
    y0 = jnp.concatenate([jnp.zeros(3, t0.dtype), t0])
    solver = optx.GaussNewton(rtol=1e-5, atol=1e-7, linear_solver=lx.Normal(lx.Cholesky()))
    sol = optx.least_squares(_residuals, solver, y0, args=(R0, x, m, w, f), max_steps=max_steps, throw=False)
    y = sol.value
    R = jnp.matmul(rotvec_to_rotmat(y[:3]), R0, precision=_HI)
    ok = jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(R))
    return jnp.where(ok, R, R0), jnp.where(ok, y[3:], t0), ok


def _cost(R, t, x, m, w, f):
    c0, c1, z = _transform(R, t, x)
    zs = jnp.where(z > _MIN_DEPTH, z, _MIN_DEPTH)
    return f * f * jnp.sum(w * ((c0 / zs - m[0]) ** 2 + (c1 / zs - m[1]) ** 2))


def _normal_equations(R, t, x, m, w, f):
    """Gauss-Newton H (6, 6) and g (6,) of the residuals at the pose (rotation update on the left).

    Per point, with q = R x, c = q + t, s = f / c_z, p = c_xy / c_z: the residual rows are
    r_u = f (p_u - m_u), r_v = f (p_v - m_v); d r_u / d(omega, t) = (q x a_u, a_u) with a_u = s (1, 0, -p_u)
    and d r_v = (q x a_v, a_v) with a_v = s (0, 1, -p_v)  (since d c / d omega = -[q]_x).
    """
    q0, q1, q2 = _transform(R, jnp.zeros_like(t), x)
    c0, c1, z = q0 + t[0], q1 + t[1], q2 + t[2]
    wz = w * (z > _MIN_DEPTH)
    zs = jnp.where(z > _MIN_DEPTH, z, 1.0)
    sc = f / zs
    pu, pv = c0 / zs, c1 / zs
    o = jnp.zeros_like(sc)
    # (6, K) rows (contraction over the contiguous point axis is much faster on CPU than (K, 6))
    Ju = jnp.stack([-q1 * pu * sc, (q2 + q0 * pu) * sc, -q1 * sc, sc, o, -pu * sc], 0)
    Jv = jnp.stack([-(q1 * pv + q2) * sc, q0 * pv * sc, q0 * sc, o, sc, -pv * sc], 0)
    J = jnp.concatenate([Ju, Jv], 1)  # (6, 2K)
    r = jnp.concatenate([f * (pu - m[0]), f * (pv - m[1])])
    Jw = J * jnp.concatenate([wz, wz])
    Hm, g = jnp.matmul(Jw, J.T, precision=_HI), jnp.matmul(Jw, r, precision=_HI)
    return Hm, g


def _object_residuals(R, t, x, m):
    """Object-space residuals (3, K): the component of c = R x + t orthogonal to the line of sight
    v = (m, 1), r = (I - v v^T / |v|^2) c (SQPnP's error; cv2's final refit minimises it)."""
    c = _transform(R, t, x)
    v = (m[0], m[1], jnp.ones_like(m[0]))
    nv2 = m[0] * m[0] + m[1] * m[1] + 1.0
    s = (v[0] * c[0] + v[1] * c[1] + c[2]) / nv2
    return jnp.stack([c[k] - v[k] * s for k in range(3)])


def _cost_object(R, t, x, m, w):
    r = _object_residuals(R, t, x, m)
    return jnp.sum(w * jnp.sum(r * r, 0))


def _normal_equations_object(R, t, x, m, w):
    """Gauss-Newton H (6, 6) and g (6,) of the object-space residuals (rotation update on the left).

    With q = R x, Q = I - v v^T / |v|^2 (symmetric, idempotent) and A = d c / d(omega, t) = [-[q]_x | I]
    (3 x 6), the Jacobian of r = Q c is Q A: row k is A_k - v_k (v . A) / |v|^2.
    """
    q0, q1, q2 = _transform(R, jnp.zeros_like(t), x)
    o, one = jnp.zeros_like(q0), jnp.ones_like(q0)
    A = (jnp.stack([o, q2, -q1, one, o, o]), jnp.stack([-q2, o, q0, o, one, o]),
         jnp.stack([q1, -q0, o, o, o, one]))  # rows of -[q]_x | I, each (6, K)
    v = (m[0], m[1], one)
    nv2 = m[0] * m[0] + m[1] * m[1] + 1.0
    sA = (v[0] * A[0] + v[1] * A[1] + A[2]) / nv2
    J = jnp.concatenate([A[k] - v[k] * sA for k in range(3)], 1)  # (6, 3K)
    r = _object_residuals(R, t, x, m).reshape(-1)
    Jw = J * jnp.concatenate([w, w, w])
    return jnp.matmul(Jw, J.T, precision=_HI), jnp.matmul(Jw, r, precision=_HI)


def refine_pose_gn(R0, t0, x, m, w, f, steps: int = 8, damping: float = 1e-3, cost: str = "pixel"):
    """Fixed-step Levenberg-Marquardt with the analytic Jacobian.

    Same arguments and return as :func:`refine_pose`. ``cost``: "pixel" minimises :func:`_residuals`
    (pixel reprojection error), "object" the object-space error of :func:`_object_residuals` (SQPnP's,
    i.e. what cv2 refits on the final inliers; it weights a point's angular error by its squared depth).
    Each step linearises at the current pose, solves (H + lambda diag(H)) delta = -g and keeps the step
    only if the cost decreases (lambda / 3 on success, x 4 on failure).
    """
    if cost not in ("pixel", "object"):
        raise ValueError(f"refine_pose_gn: cost must be 'pixel' or 'object', got {cost!r}")
    dtype = t0.dtype
    if cost == "pixel":
        normal = lambda R, t: _normal_equations(R, t, x, m, w, f)  # noqa: E731
        cost_fn = lambda R, t: _cost(R, t, x, m, w, f)  # noqa: E731
    else:
        normal = lambda R, t: _normal_equations_object(R, t, x, m, w)  # noqa: E731
        cost_fn = lambda R, t: _cost_object(R, t, x, m, w)  # noqa: E731

    def body(_, carry):
        R, t, lam, cst = carry
        Hm, g = normal(R, t)
        A = Hm + lam * jnp.diag(jnp.diag(Hm)) + 1e-9 * jnp.trace(Hm) * jnp.eye(6, dtype=dtype)
        delta = -jnp.linalg.solve(A, g)
        ok = jnp.all(jnp.isfinite(delta))
        delta = jnp.where(ok, delta, 0.0)
        R2 = jnp.matmul(rotvec_to_rotmat(delta[:3]), R, precision=_HI)
        t2 = t + delta[3:]
        cost2 = cost_fn(R2, t2)
        better = ok & (cost2 < cst)
        R, t = jnp.where(better, R2, R), jnp.where(better, t2, t)
        lam = jnp.where(better, lam / 3.0, lam * 4.0)
        return R, t, lam, jnp.where(better, cost2, cst)

    init = (R0, t0, jnp.asarray(damping, dtype), cost_fn(R0, t0))
    R, t, _, _ = jax.lax.fori_loop(0, steps, body, init)
    ok = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    return jnp.where(ok, R, R0), jnp.where(ok, t, t0), ok
