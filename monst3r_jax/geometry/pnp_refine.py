"""Pose refinement on inliers and reprojection scoring for PnP.

Two costs, each with one normal-equation system: the pixel reprojection error (:func:`pixel_system`) and SQPnP's
object-space error (:func:`object_system`, what cv2 refits its inliers with). Refiners:
* :func:`refine_pose_gn`: a fixed number of damped Gauss-Newton (Levenberg-Marquardt) steps with the analytic
  Jacobian and 6x6 normal equations (:func:`_damped_steps`; no while loop: cheap under vmap).
* :func:`refine_inliers_gn`: pnp_ransac's default (pixel cost, rounds of refine_pose_gn steps on the current inliers,
  each followed by their re-selection) with one fused pass per pose for the normal equations, the cost and the
  inlier mask (:func:`pixel_system` with ``valid``).
* :func:`refine_pose`: ``optimistix.least_squares`` with Gauss-Newton + normal-equation Cholesky on the same residual
  function ``_residuals(y, args)``. Same optimum; a materialised Jacobian in a while loop, several times slower on
  the CPU (`python benchmarks/pnp.py --kw "{'refine_solver': 'optimistix'}"`).
Every refiner's rounds (refit on the inliers, re-selection, the keep rule) are :func:`refine_rounds`;
:func:`refine_inliers` picks the refiner. Coordinates: world points are pre-normalised by the caller (centred, unit
RMS radius), image points are normalised image coordinates ``m = (pixel - pp) / f``; the pose is world-to-camera
``c = R x + t``. Reprojection errors are reported in pixels (``f * |c_xy / c_z - m|``). Layout: points are
**structure-of-arrays**, x (3, P) and m (2, P): elementwise work on (P, 3) arrays (minor dimension 3) is 10-50x
slower on the CPU than on contiguous (P,) rows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.geometry.rotation import rodrigues_coefficients, rotvec_to_rotmat, skew

__all__ = ["count_inliers", "inlier_mask", "object_system", "pixel_system", "refine_inliers", "refine_inliers_gn",
           "refine_pose", "refine_pose_gn", "refine_rounds"]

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


def _residuals(y, args):
    """Weighted pixel reprojection residuals (2, K); y = (rotvec update (3), translation (3))."""
    R0, x, m, w, f = args
    R = jnp.matmul(rotvec_to_rotmat(y[:3]), R0, precision=_HI)
    c0, c1, z = _transform(R, y[3:], x)
    zs = jnp.where(z > _MIN_DEPTH, z, _MIN_DEPTH)
    return jnp.stack([c0 / zs - m[0], c1 / zs - m[1]]) * (f * w)


def _residuals_object(y, args):
    """Weighted object-space residuals (3, K) (see :func:`_object_residuals`); same y and args as
    :func:`_residuals` (f unused)."""
    R0, x, m, w, _ = args
    R = jnp.matmul(rotvec_to_rotmat(y[:3]), R0, precision=_HI)
    return _object_residuals(R, y[3:], x, m) * jnp.sqrt(w)


def refine_pose(R0, t0, x, m, w, f, max_steps: int = 10, cost: str = "pixel"):
    """Least-squares refinement of a world-to-camera pose on weighted points (``optimistix``).

    R0 (3, 3), t0 (3,) start; x (3, K), m (2, K), w (K,) weights (1 for inliers, 0 otherwise); f scalar;
    ``cost``: "pixel" (reprojection error) or "object" (SQPnP's object-space error).
    The rotation is parameterised as exp([omega]) R0 (a local update, no singularity), the translation
    directly. Returns (R, t, ok); ok is False when the solver produced non-finite values.
    """
    _check_cost(cost, "refine_pose")
    # imported here: optimistix + lineax + equinox take ~0.3 s to import, and the default refiner does not use them
    import lineax as lx
    import optimistix as optx

    fn = _residuals if cost == "pixel" else _residuals_object
    y0 = jnp.concatenate([jnp.zeros(3, t0.dtype), t0])
    solver = optx.GaussNewton(rtol=1e-5, atol=1e-7, linear_solver=lx.Normal(lx.Cholesky()))
    sol = optx.least_squares(fn, solver, y0, args=(R0, x, m, w, f), max_steps=max_steps, throw=False)
    y = sol.value
    R = jnp.matmul(rotvec_to_rotmat(y[:3]), R0, precision=_HI)
    ok = jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(R))
    return jnp.where(ok, R, R0), jnp.where(ok, y[3:], t0), ok


def pixel_cost(R, t, x, m, w, f):
    """f^2 sum w |c_xy / c_z - m|^2 at the pose (a point behind the camera divides by _MIN_DEPTH)."""
    c0, c1, z = _transform(R, t, x)
    zs = jnp.where(z > _MIN_DEPTH, z, _MIN_DEPTH)
    return f * f * jnp.sum(w * ((c0 / zs - m[0]) ** 2 + (c1 / zs - m[1]) ** 2))


def _row_sums(rows):
    """Sums over the (contiguous) point axis of a list of equally shaped (..., K) arrays -> (..., len(rows)).

    Stacked in groups of 7: XLA:CPU emits each group as one concatenate fusion (+ one reduction), whereas a
    single stack of ~30 rows became one fusion per row plus a copy into the stack (measured 1.6x slower for
    the pixel normal equations; groups of more than 8 rows fall back to the slow form)."""
    return jnp.concatenate([jnp.sum(jnp.stack(rows[i:i + 7], -2), -1) for i in range(0, len(rows), 7)], -1)


def pixel_system(R, t, x, m, w, f, valid=None, thr_norm=None):
    """The pixel cost's Gauss-Newton system in one fused pass over the points: H (6, 6), g (6,) (rotation
    update on the left) and :func:`pixel_cost` at the pose with weights ``w`` (K,), or, when ``valid`` and
    ``thr_norm`` are given, with the inlier mask of the pose (:func:`inlier_mask`; ``w`` unused).
    Returns (H, g, cost, mask (K,) bool or None, count () or None).

    Per point, with q = R x, c = q + t, s = f / c_z, p = c_xy / c_z: the residual rows are
    r_u = f (p_u - m_u), r_v = f (p_v - m_v); d r_u / d(omega, t) = (q x a_u, a_u) with a_u = s (1, 0, -p_u)
    and d r_v = (q x a_v, a_v) with a_v = s (0, 1, -p_v)  (since d c / d omega = -[q]_x)."""
    q0, q1, q2 = _transform(R, jnp.zeros_like(t), x)
    c0, c1, z = q0 + t[0], q1 + t[1], q2 + t[2]
    front = z > _MIN_DEPTH
    mask = None
    if valid is not None:
        e2 = (c0 - z * m[0]) ** 2 + (c1 - z * m[1]) ** 2
        mask = valid & front & (e2 < (thr_norm * z) ** 2)
        w = mask.astype(t.dtype)
    zs = jnp.where(front, z, 1.0)
    sw = jnp.sqrt(w * front)  # the weights go on both factors as sqrt(w)
    sc = f / zs * sw
    pu, pv = c0 / zs, c1 / zs
    ru, rv = f * (pu - m[0]) * sw, f * (pv - m[1]) * sw
    # pixel_cost's term (behind the camera, z <= _MIN_DEPTH, it divides by _MIN_DEPTH, not dropping the point)
    pu2, pv2 = jnp.where(front, pu, c0 / _MIN_DEPTH), jnp.where(front, pv, c1 / _MIN_DEPTH)
    cst = w * ((pu2 - m[0]) ** 2 + (pv2 - m[1]) ** 2)
    # H, g and the cost are 28 sums over the contiguous point axis: 1.5-2x faster on the CPU than forming
    # J (6, 2K) and a (6, 2K) x (2K, 6) matmul. The barrier asks for the per-point quantities to be written
    # once, not recomputed in each reduction; XLA:CPU expands barriers before fusion (the optimised program
    # is the same without it), so it acts on GPU/TPU only (`monst3r_jax.jit.materialize` is the CPU means).
    q0, q1, q2, pu, pv, sc, ru, rv, cst = jax.lax.optimization_barrier((q0, q1, q2, pu, pv, sc, ru, rv, cst))
    Ju = (-q1 * pu * sc, (q2 + q0 * pu) * sc, -q1 * sc, sc, None, -pu * sc)  # None: structurally zero
    Jv = (-(q1 * pv + q2) * sc, q0 * pv * sc, q0 * sc, None, sc, -pv * sc)

    def pair_sum(a_u, a_v, b_u, b_v):
        terms = [a * b for a, b in ((a_u, b_u), (a_v, b_v)) if a is not None and b is not None]
        return sum(terms[1:], terms[0]) if terms else jnp.zeros_like(sc)

    iu = np.triu_indices(6)
    ent = [pair_sum(Ju[i], Jv[i], Ju[j], Jv[j]) for i, j in zip(*iu)]
    ent += [pair_sum(Ju[i], Jv[i], ru, rv) for i in range(6)]
    ent += [cst]
    S = _row_sums(ent)  # (28,)
    Hu = jnp.zeros((6, 6), S.dtype).at[iu].set(S[:21])
    count = jnp.sum(mask, dtype=jnp.int32) if mask is not None else None
    return Hu + jnp.triu(Hu, 1).T, S[21:27], f * f * S[27], mask, count


def _object_residuals(R, t, x, m):
    """Object-space residuals (3, K): the component of c = R x + t orthogonal to the line of sight
    v = (m, 1), r = (I - v v^T / |v|^2) c (SQPnP's error; cv2's final refit minimises it)."""
    c = _transform(R, t, x)
    v = (m[0], m[1], jnp.ones_like(m[0]))
    nv2 = m[0] * m[0] + m[1] * m[1] + 1.0
    s = (v[0] * c[0] + v[1] * c[1] + c[2]) / nv2
    return jnp.stack([c[k] - v[k] * s for k in range(3)])


def object_cost(R, t, x, m, w, f=None):
    """sum w |r|^2 of :func:`_object_residuals` (``f`` unused: the same signature as :func:`pixel_cost`)."""
    r = _object_residuals(R, t, x, m)
    return jnp.sum(w * jnp.sum(r * r, 0))


def object_system(R, t, x, m, w, f=None):
    """The object cost's Gauss-Newton system: H (6, 6) and g (6,) of the object-space residuals (rotation
    update on the left; ``f`` unused).

    With q = R x, Q = I - v v^T / n (n = |v|^2; symmetric, idempotent) and A = d c / d(omega, t) =
    [-[q]_x | I] (3 x 6), the Jacobian of r = Q c is Q A, so per point H = A^T Q A = A^T A - a a^T / n with
    a = A^T v = (q x v, v), and g = A^T Q c = A^T r = (q x r, r). Summed in closed form over the contiguous
    point axis (the 3K x 6 Jacobian is never formed):
      H_ww = sum(|q|^2) I - sum(q q^T) - sum(u u^T / n),   u = q x v
      H_wt = [sum q]_x - sum(u v^T / n),   H_tt = sum(1) I - sum(v v^T / n).
    """
    q = _transform(R, jnp.zeros_like(t), x)
    one = jnp.ones_like(m[0])
    v = (m[0], m[1], one)
    n_inv = 1.0 / (m[0] * m[0] + m[1] * m[1] + 1.0)
    r = tuple(_object_residuals(R, t, x, m))
    u = (q[1] - q[2] * v[1], q[2] * v[0] - q[0], q[0] * v[1] - q[1] * v[0])  # q x v (v_z = 1)
    q, u, r, n_inv = jax.lax.optimization_barrier((q, u, r, n_inv))  # see pixel_system
    wn = w * n_inv
    sums = {}
    for i in range(3):
        sums[f"q{i}"] = w * q[i]
        sums[f"r{i}"] = w * r[i]
        sums[f"qxr{i}"] = w * (q[(i + 1) % 3] * r[(i + 2) % 3] - q[(i + 2) % 3] * r[(i + 1) % 3])
        for j in range(3):
            sums[f"uv{i}{j}"] = wn * u[i] * v[j]
            if j >= i:
                sums[f"qq{i}{j}"] = w * q[i] * q[j]
                sums[f"uu{i}{j}"] = wn * u[i] * u[j]
                sums[f"vv{i}{j}"] = wn * v[i] * v[j]
    sums["w"] = w
    keys = list(sums)
    tot = dict(zip(keys, _row_sums([sums[k] for k in keys])))

    def sym(name, i, j):
        return tot[f"{name}{min(i, j)}{max(i, j)}"]

    qq2 = tot["qq00"] + tot["qq11"] + tot["qq22"]
    sq = (tot["q0"], tot["q1"], tot["q2"])
    skew = ((0.0, -sq[2], sq[1]), (sq[2], 0.0, -sq[0]), (-sq[1], sq[0], 0.0))  # [sum q]_x
    Hww = [[(qq2 if i == j else 0.0) - sym("qq", i, j) - sym("uu", i, j) for j in range(3)] for i in range(3)]
    Hwt = [[skew[i][j] - tot[f"uv{i}{j}"] for j in range(3)] for i in range(3)]
    Htt = [[(tot["w"] if i == j else 0.0) - sym("vv", i, j) for j in range(3)] for i in range(3)]
    top = [Hww[i] + Hwt[i] for i in range(3)]
    bot = [[Hwt[j][i] for j in range(3)] + Htt[i] for i in range(3)]
    Hm = jnp.stack([jnp.stack([jnp.asarray(e, tot["w"].dtype) for e in row]) for row in top + bot])
    g = jnp.stack([tot["qxr0"], tot["qxr1"], tot["qxr2"], tot["r0"], tot["r1"], tot["r2"]])
    return Hm, g


def _matmul3(A, B):
    """(..., 3, 3) @ (..., 3, 3) as broadcast products and a sum (fuses with its neighbours; a batched
    dot_general is a separate, much slower library call on CPU for such small matrices)."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def _rotate_left(omega, R):
    """exp([omega]_x) R (Rodrigues as :func:`rotvec_to_rotmat`, with elementwise products instead of matmuls)."""
    a, b = rodrigues_coefficients(omega)
    KR = _matmul3(skew(omega), R)
    return R + a[..., None, None] * KR + b[..., None, None] * _matmul3(skew(omega), KR)


def _solve_spd(A, b):
    """Solve A x = b for a symmetric positive definite (n, n) A by an unrolled LDL^T factorisation
    (elementwise ops on the batch; under vmap on CPU ~2x cheaper than ``jnp.linalg.solve``'s LAPACK calls).
    A matrix that is not positive definite gives non-finite or meaningless values (callers check)."""
    n = A.shape[-1]
    L = [[None] * n for _ in range(n)]
    d = [None] * n
    for j in range(n):
        d[j] = A[..., j, j] - sum((L[j][k] * L[j][k] * d[k] for k in range(j)), jnp.zeros_like(A[..., j, j]))
        for i in range(j + 1, n):
            acc = A[..., i, j] - sum((L[i][k] * L[j][k] * d[k] for k in range(j)), jnp.zeros_like(A[..., i, j]))
            L[i][j] = acc / d[j]
    y = [None] * n
    for i in range(n):  # L y = b
        y[i] = b[..., i] - sum((L[i][k] * y[k] for k in range(i)), jnp.zeros_like(b[..., i]))
    x = [None] * n
    for i in reversed(range(n)):  # D L^T x = y
        x[i] = y[i] / d[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), jnp.zeros_like(b[..., i]))
    return jnp.stack(x, axis=-1)


_COSTS = {"pixel": (lambda *a: pixel_system(*a)[:2], pixel_cost), "object": (object_system, object_cost)}


def _check_cost(cost: str, where: str) -> None:
    if cost not in _COSTS:
        raise ValueError(f"{where}: cost must be 'pixel' or 'object', got {cost!r}")


def _lm_step(R, t, Hm, g, lam):
    """Damped Gauss-Newton step (H + lam diag(H)) delta = -g -> candidate pose and finiteness flag."""
    dtype = t.dtype
    A = Hm + lam * jnp.diag(jnp.diag(Hm)) + 1e-9 * jnp.trace(Hm) * jnp.eye(6, dtype=dtype)
    delta = -_solve_spd(A, g)
    ok = jnp.all(jnp.isfinite(delta))
    delta = jnp.where(ok, delta, 0.0)
    return _rotate_left(delta[:3], R), t + delta[3:], ok


def _damped_steps(R, t, cst, lam, steps: int, evaluate, linearise=None, system=None):
    """``steps`` Levenberg-Marquardt steps from (R, t) with cost ``cst`` and damping ``lam``, unrolled (a
    handful of steps: XLA fuses across them). Each solves (H + lam diag(H)) delta = -g, keeps the step only
    if the cost decreases, and divides lam by 3 on success, multiplies it by 4 on failure.

    ``system``: (H, g) at (R, t), or None to get it from ``linearise(R, t)``. ``evaluate(R2, t2, last)`` ->
    (cost at the candidate, its (H, g) or None): a system given there serves the next step if the candidate
    is kept; with None the next step linearises again. Returns (R, t) (not checked for finiteness)."""
    for k in range(steps):
        if system is None:
            system = linearise(R, t)
        R2, t2, ok = _lm_step(R, t, *system, lam)
        c2, nxt = evaluate(R2, t2, k == steps - 1)
        better = ok & (c2 < cst)
        R, t, cst = jnp.where(better, R2, R), jnp.where(better, t2, t), jnp.where(better, c2, cst)
        system = None if nxt is None else tuple(jnp.where(better, a, b) for a, b in zip(nxt, system))
        lam = jnp.where(better, lam / 3.0, lam * 4.0)
    return R, t


def _finite_or(R, t, R0, t0):
    ok = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    return jnp.where(ok, R, R0), jnp.where(ok, t, t0), ok


def refine_pose_gn(R0, t0, x, m, w, f, steps: int = 8, damping: float = 1e-3, cost: str = "pixel"):
    """Fixed-step Levenberg-Marquardt with the analytic Jacobian (:func:`_damped_steps`), each step linearised at
    the current pose; arguments and return as :func:`refine_pose`. ``cost``: "pixel" minimises :func:`_residuals`
    (pixel reprojection error), "object" the object-space error of :func:`_object_residuals` (SQPnP's, what cv2
    refits the final inliers with; it weights a point's angular error by its squared depth)."""
    _check_cost(cost, "refine_pose_gn")
    system, value = _COSTS[cost]
    R, t = _damped_steps(R0, t0, value(R0, t0, x, m, w, f), jnp.asarray(damping, t0.dtype), steps,
                         evaluate=lambda R2, t2, last: (value(R2, t2, x, m, w, f), None),
                         linearise=lambda R, t: system(R, t, x, m, w, f))
    return _finite_or(R, t, R0, t0)


def refine_rounds(R, t, fit, select, rounds: int, min_keep: float):
    """The rounds of every refiner: ``rounds`` x (a refit on the current inliers, their re-selection).

    ``select(R, t, last)`` -> (inlier mask (K,) bool, count () int32, aux): aux is what the next refit may reuse
    (None when ``last``, the final selection, or always); ``fit(R, t, mask, aux)`` -> (R2, t2, ok). A round is kept
    when its fit is finite (``ok``), the round started with >= 6 inliers and it keeps at least ``min_keep`` of them
    (cv2 keeps its refit unconditionally; min_keep 1 rejected refits that only dropped near-threshold points).
    Returns (R, t, mask, count). The rounds are one ``lax.fori_loop`` (not ``rounds`` unrolled copies: PairViewer
    kernels 855 -> 647, `benchmarks/compile_profile.py`); every selection inside it is the non-final one."""
    w, cnt, aux = select(R, t, rounds == 0)
    if rounds == 0:
        return R, t, w, cnt

    def one_round(_, carry):
        R, t, w, cnt, aux = carry
        R2, t2, ok = fit(R, t, w, aux)
        w2, cnt2, aux2 = select(R2, t2, False)
        take = ok & (cnt >= 6) & (cnt2 >= min_keep * cnt)
        pick = lambda a, b: jnp.where(take, a, b)  # noqa: E731
        return (pick(R2, R), pick(t2, t), pick(w2, w), pick(cnt2, cnt), jax.tree_util.tree_map(pick, aux2, aux))

    R, t, w, cnt, _ = jax.lax.fori_loop(0, rounds, one_round, (R, t, w, cnt, aux))
    return R, t, w, cnt


def refine_inliers_gn(R, t, x, m, valid, thr_norm, f, rounds: int = 3, steps: int = 2, min_keep: float = 0.5,
                      damping: float = 1e-3):
    """:func:`refine_rounds` of :func:`refine_pose_gn` steps with the pixel cost, in fewer passes over the
    points: the normal equations, the cost and the inlier count of a pose come from one fused pass
    (:func:`pixel_system`), and the system at the re-selected inliers is reused by the next round's first
    step. x (3, K), m (2, K), valid (K,) bool. Returns (R, t, mask (K,) bool, count ())."""
    dtype = t.dtype

    def select(R, t, last):
        if last:
            w = inlier_mask(R, t, x, m, valid, thr_norm)
            return w, jnp.sum(w, dtype=jnp.int32), None
        Hm, g, cst, w, cnt = pixel_system(R, t, x, m, None, f, valid, thr_norm)
        return w, cnt, (Hm, g, cst)

    def fit(R, t, w, aux):
        wf = w.astype(dtype)
        Hm, g, cst = aux

        def evaluate(R2, t2, last):
            if last:
                return pixel_cost(R2, t2, x, m, wf, f), None
            H2, g2, c2, _, _ = pixel_system(R2, t2, x, m, wf, f)
            return c2, (H2, g2)

        Rc, tc = _damped_steps(R, t, cst, jnp.asarray(damping, dtype), steps, evaluate, system=(Hm, g))
        return _finite_or(Rc, tc, R, t)

    return refine_rounds(R, t, fit, select, rounds, min_keep)


def refine_inliers(R, t, x, m, valid, thr_norm, f, *, solver: str = "gn", cost: str = "pixel", rounds: int = 3,
                   steps: int = 2, min_keep: float = 0.5):
    """Refine a pose on its inliers (:func:`refine_rounds`) with ``solver`` "gn" (:func:`refine_pose_gn`,
    ``steps`` per round; the fused :func:`refine_inliers_gn` for the pixel cost) or "optimistix"
    (:func:`refine_pose`, at most 2 x ``steps``) on ``cost`` "pixel" or "object".
    x (3, K), m (2, K), valid (K,) bool. Returns (R, t, mask (K,) bool, count ())."""
    _check_cost(cost, "refine_inliers")
    if solver == "gn" and cost == "pixel":
        return refine_inliers_gn(R, t, x, m, valid, thr_norm, f, rounds=rounds, steps=steps, min_keep=min_keep)
    if solver not in ("gn", "optimistix"):
        raise ValueError(f"refine_inliers: solver must be 'gn' or 'optimistix', got {solver!r}")

    def select(R, t, last):
        w = inlier_mask(R, t, x, m, valid, thr_norm)
        return w, jnp.sum(w, dtype=jnp.int32), None

    def fit(R, t, w, aux):
        if solver == "gn":
            return refine_pose_gn(R, t, x, m, w.astype(t.dtype), f, steps=steps, cost=cost)
        return refine_pose(R, t, x, m, w.astype(t.dtype), f, max_steps=2 * steps, cost=cost)

    return refine_rounds(R, t, fit, select, rounds, min_keep)
