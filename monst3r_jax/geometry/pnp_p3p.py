"""Minimal P3P solver (Lambda-Twist style), fully batched and branch-free for vmap/jit.

Given three world points ``x_i`` and their unit bearing vectors ``y_i`` in the camera, the unknown depths
``lam_i`` (distance along the ray) satisfy three quadrics

    |lam_i y_i - lam_j y_j|^2 = a_ij = |x_i - x_j|^2,   i.e.  lam^T M_ij lam = a_ij.

Eliminating the right-hand sides gives two homogeneous conics ``D1 = a23 M12 - a12 M23`` and
``D2 = a23 M13 - a13 M23`` with ``lam^T D1 lam = lam^T D2 lam = 0``. A real root ``gamma`` of the cubic
``det(D1 + gamma D2) = 0`` makes ``D0 = D1 + gamma D2`` a degenerate (rank-2, indefinite) conic, which
factors into two planes through the origin. Intersecting each plane with the conic ``D1`` (or ``D2``)
gives up to two rays, so up to four solutions, always returned in four fixed slots with a validity flag.
Each solution is polished with a few Newton steps on the three original quadrics, and the pose follows
from the two triangles (world / camera) with orthonormal frames, so R is always a rotation.

This follows the structure of Persson & Nordberg, "Lambda Twist" (ECCV 2018); the linear algebra here
(adjugate-based cubic, cross-product null vectors, homogeneous quadratic on the plane) is our own.
All operations are elementwise over leading batch axes; nothing is data-dependent in shape.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["p3p", "NUM_P3P_SOLUTIONS"]

NUM_P3P_SOLUTIONS = 4
_HI = jax.lax.Precision.HIGHEST  # full fp32 on GPU/TPU as well (no TF32/bf16 passes)


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


def _normalize(v, eps: float = 1e-30):
    n2 = _dot(v, v)
    ok = n2 > eps
    return jnp.where(ok[..., None], v / jnp.sqrt(jnp.where(ok, n2, 1.0))[..., None], 0.0), ok


def _largest_cross(A):
    """(..., 3, 3) rank-2 symmetric A -> its (unnormalised) null vector: the largest row cross product."""
    c = jnp.stack(
        [jnp.cross(A[..., 0, :], A[..., 1, :]), jnp.cross(A[..., 0, :], A[..., 2, :]),
         jnp.cross(A[..., 1, :], A[..., 2, :])],
        axis=-2,
    )  # (..., 3 candidates, 3)
    k = jnp.argmax(_dot(c, c), axis=-1)
    return jnp.take_along_axis(c, k[..., None, None], axis=-2)[..., 0, :]


def _det3(A):
    return _dot(A[..., 0, :], jnp.cross(A[..., 1, :], A[..., 2, :]))


def _adj3(A):
    """Adjugate (A adj(A) = det(A) I) of (..., 3, 3)."""
    r0, r1, r2 = A[..., 0, :], A[..., 1, :], A[..., 2, :]
    return jnp.stack([jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)], axis=-1)


def _cubic_real_root(c3, c2, c1, c0):
    """One real root of c3 g^3 + c2 g^2 + c1 g + c0 (the largest when there are three), + validity."""
    ok = jnp.abs(c3) > 1e-12 * (jnp.abs(c2) + jnp.abs(c1) + jnp.abs(c0) + 1e-30)
    c3s = jnp.where(ok, c3, 1.0)
    a, b, c = c2 / c3s, c1 / c3s, c0 / c3s
    p = b - a * a / 3.0
    q = 2.0 * a**3 / 27.0 - a * b / 3.0 + c
    disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
    one = disc > 0
    sq = jnp.sqrt(jnp.where(one, disc, 0.0))
    t_one = jnp.cbrt(-q / 2.0 + sq) + jnp.cbrt(-q / 2.0 - sq)
    pn = jnp.where(one, -1.0, jnp.minimum(p, -1e-30))  # p < 0 whenever there are three real roots
    arg = jnp.clip(1.5 * q / pn * jnp.sqrt(-3.0 / pn), -1.0, 1.0)
    t_three = 2.0 * jnp.sqrt(-pn / 3.0) * jnp.cos(jnp.arccos(arg) / 3.0)
    g = jnp.where(one, t_one, t_three) - a / 3.0
    for _ in range(2):  # Newton polish on the monic cubic
        f = ((g + a) * g + b) * g + c
        df = (3.0 * g + 2.0 * a) * g + b
        g = jnp.where(jnp.abs(df) > 1e-20, g - f / jnp.where(jnp.abs(df) > 1e-20, df, 1.0), g)
    return g, ok & jnp.isfinite(g)


def _frame(p):
    """(..., 3 points, 3) -> (..., 3, 3) orthonormal frame (columns) of the triangle, + validity."""
    u, ok1 = _normalize(p[..., 1, :] - p[..., 0, :])
    w, ok2 = _normalize(jnp.cross(u, p[..., 2, :] - p[..., 0, :]))
    v = jnp.cross(w, u)
    return jnp.stack([u, v, w], axis=-1), ok1 & ok2


def _sym(d0, d1, d2, o01, o02, o12):
    """(..., 3, 3) symmetric matrix from its diagonal and upper entries."""
    return jnp.stack([jnp.stack([d0, o01, o02], -1), jnp.stack([o01, d1, o12], -1), jnp.stack([o02, o12, d2], -1)],
                     -2)


def _line_directions(D1, D2):
    """The 4 candidate directions of the depth vector lam (..., 4, 3) and their validity (..., 4): the lines of
    the degenerate member D0 = D1 + gamma D2 of the conic pencil, intersected with the conic D1 (or D2)."""
    # det(D1 + g D2) = det D1 + g tr(adj(D1) D2) + g^2 tr(adj(D2) D1) + g^3 det D2
    c1 = jnp.sum(jnp.swapaxes(_adj3(D1), -1, -2) * D2, axis=(-2, -1))
    c2 = jnp.sum(jnp.swapaxes(_adj3(D2), -1, -2) * D1, axis=(-2, -1))
    gam, ok_g = _cubic_real_root(_det3(D2), c2, c1, _det3(D1))
    D0 = D1 + gam[..., None, None] * D2

    # spectrum of the rank-2 D0: sigma1 > 0 > sigma2 (needs the sum of principal minors to be < 0)
    e3, ok_e3 = _normalize(_largest_cross(D0))
    tr = D0[..., 0, 0] + D0[..., 1, 1] + D0[..., 2, 2]
    minors = (D0[..., 0, 0] * D0[..., 1, 1] - D0[..., 0, 1] ** 2 + D0[..., 0, 0] * D0[..., 2, 2]
              - D0[..., 0, 2] ** 2 + D0[..., 1, 1] * D0[..., 2, 2] - D0[..., 1, 2] ** 2)
    ok_sig = minors < 0
    sdisc = jnp.sqrt(jnp.maximum(tr * tr - 4.0 * minors, 0.0))
    s1, s2 = 0.5 * (tr + sdisc), 0.5 * (tr - sdisc)
    eye = jnp.eye(3, dtype=D0.dtype)
    e1, ok_e1 = _normalize(_largest_cross(D0 - s1[..., None, None] * eye))
    e2 = jnp.cross(e3, e1)
    r1, r2 = jnp.sqrt(jnp.maximum(s1, 0.0)), jnp.sqrt(jnp.maximum(-s2, 0.0))
    # the conic on the plane is D1 restricted = -gamma D2 restricted: use the larger of the two
    Q = jnp.where((jnp.abs(gam) < 1.0)[..., None, None], D2, D1)
    base_ok = ok_g & ok_e3 & ok_sig & ok_e1

    lams, oks = [], []
    for sgn in (1.0, -1.0):
        n = r1[..., None] * e1 + sgn * r2[..., None] * e2  # plane normal, lam . n = 0
        m, ok_m = _normalize(jnp.cross(n, e3))
        A = _dot(e3, jnp.einsum("...ij,...j->...i", Q, e3, precision=_HI))
        B = _dot(e3, jnp.einsum("...ij,...j->...i", Q, m, precision=_HI))
        C = _dot(m, jnp.einsum("...ij,...j->...i", Q, m, precision=_HI))
        disc = B * B - A * C
        ok_d = disc >= 0
        qq = -(B + jnp.where(B >= 0, 1.0, -1.0) * jnp.sqrt(jnp.maximum(disc, 0.0)))
        # roots of A al^2 + 2B al be + C be^2 = 0 as directions (al, be): (qq, A) and (C, qq)
        for al, be in ((qq, A), (C, qq)):
            d = al[..., None] * e3 + be[..., None] * m
            lams.append(d)
            oks.append(base_ok & ok_m & ok_d)
    return jnp.stack(lams, axis=-2), jnp.stack(oks, axis=-1)


def _pose_from_depths(lam, ok, y, x):
    """R (..., 4, 3, 3), t (..., 4, 3), ok (..., 4) of the camera points lam_i y_i registered to x."""
    ok = ok & jnp.all(lam > 0, axis=-1) & jnp.all(jnp.isfinite(lam), axis=-1)
    cam = lam[..., :, None] * y[..., None, :, :]  # (..., 4, 3 points, 3)
    Fc, okc = _frame(cam)
    Fw, okw = _frame(x)
    R = jnp.matmul(Fc, jnp.swapaxes(Fw, -1, -2)[..., None, :, :], precision=_HI)
    xm = jnp.mean(x, axis=-2)[..., None, :]
    t = jnp.mean(cam, axis=-2) - jnp.einsum("...ij,...j->...i", R, xm, precision=_HI)
    ok = ok & okc & okw[..., None] & jnp.all(jnp.isfinite(R), axis=(-2, -1)) & jnp.all(jnp.isfinite(t), -1)
    R = jnp.where(ok[..., None, None], R, jnp.eye(3, dtype=R.dtype))
    t = jnp.where(ok[..., None], t, 0.0)
    return R, t, ok


def p3p(bearings, points, newton_steps: int = 3):
    """All P3P poses of three correspondences.

    Args:
      bearings: (..., 3, 3) unit bearing vectors y_i (rows) in the camera frame (OpenCV: z forward).
      points: (..., 3, 3) world points x_i (rows), same order.
    Returns:
      R (..., 4, 3, 3), t (..., 4, 3) world-to-camera (``c = R x + t``) and valid (..., 4) bool.
      Invalid slots hold the identity / zero translation (finite, never NaN).
    """
    y, x = bearings, points
    y0, y1, y2 = y[..., 0, :], y[..., 1, :], y[..., 2, :]
    b12, b13, b23 = _dot(y0, y1), _dot(y0, y2), _dot(y1, y2)
    a12 = _dot(x[..., 0, :] - x[..., 1, :], x[..., 0, :] - x[..., 1, :])
    a13 = _dot(x[..., 0, :] - x[..., 2, :], x[..., 0, :] - x[..., 2, :])
    a23 = _dot(x[..., 1, :] - x[..., 2, :], x[..., 1, :] - x[..., 2, :])
    z = jnp.zeros_like(b12)
    o = jnp.ones_like(b12)
    M12 = _sym(o, o, z, -b12, z, z)
    M13 = _sym(o, z, o, z, -b13, z)
    M23 = _sym(z, o, o, z, z, -b23)
    D1 = a23[..., None, None] * M12 - a12[..., None, None] * M23
    D2 = a23[..., None, None] * M13 - a13[..., None, None] * M23
    d, ok = _line_directions(D1, D2)  # (..., 4, 3), (..., 4)

    # scale: sum_ij lam^T M_ij lam = sum_ij a_ij; sign: positive depths
    Ms = jnp.stack([M12, M13, M23], axis=-3)[..., None, :, :, :]  # (..., 1, 3, 3, 3)
    avec = jnp.stack([a12, a13, a23], axis=-1)[..., None, :]  # (..., 1, 3)
    den = jnp.einsum("...i,...kij,...j->...", d, Ms, d, precision=_HI)  # (..., 4)
    ok = ok & (den > 1e-30)
    lam = d * jnp.sqrt(jnp.sum(avec, -1) / jnp.where(ok, den, 1.0))[..., None]
    lam = jnp.where((jnp.sum(lam, -1) < 0)[..., None], -lam, lam)

    for _ in range(newton_steps):  # Newton on the three quadrics in lam (3 x 3 system)
        Ml = jnp.einsum("...kij,...j->...ki", Ms, lam, precision=_HI)  # (..., 4, 3, 3): row k = M_k lam
        res = jnp.einsum("...ki,...i->...k", Ml, lam, precision=_HI) - avec
        J = 2.0 * Ml
        det = _det3(J)
        good = jnp.abs(det) > 1e-30
        step = jnp.einsum("...ij,...j->...i", _adj3(J), res, precision=_HI) / jnp.where(good, det, 1.0)[..., None]
        lam = jnp.where(good[..., None], lam - step, lam)
    return _pose_from_depths(lam, ok, y, x)
