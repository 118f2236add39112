"""Rotations and safe elementwise helpers (pure JAX, batched over leading axes).

Conventions (PIPELINE §10, bench README §2):
* Quaternions used by the optimiser are roma's **XYZW** (scalar last); ``pred_traj.txt`` is WXYZ.
* Rotation matrices act on column vectors: ``x' = R @ x``.

Every function here is differentiable with finite gradients at the usual singular points (zero vector,
identity rotation, rotation by pi): the ``jnp.where`` branches are fed "safe" arguments so the unselected
branch never produces NaN in the backward pass (the double-where trick).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.lax import Precision

# full float32 products: on GPUs the default matmul precision may be TF32 (10-bit mantissa)
HIGHEST = Precision.HIGHEST

__all__ = [
    "safe_norm",
    "quat_xyzw_to_rotmat",
    "rotmat_to_quat_xyzw",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "rotvec_to_rotmat",
    "rotmat_to_rotvec",
    "skew",
    "signed_log1p",
    "signed_expm1",
]


def _check_last(x, n: int, name: str, what: str = "") -> jnp.ndarray:
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{name}: expected shape (..., {n}){what}, got {tuple(x.shape)}")
    return x


def _check_mat3(R, name: str) -> jnp.ndarray:
    R = jnp.asarray(R)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected shape (..., 3, 3), got {tuple(R.shape)}")
    return R


def safe_norm(x, axis: int = -1, keepdims: bool = False) -> jnp.ndarray:
    """Euclidean norm with value 0 **and gradient 0** at the zero vector (torch ``norm`` semantics).

    ``jnp.linalg.norm`` has a NaN gradient at 0; this matters for e.g. ``||t_rel||`` when two adjacent
    poses are identical (PIPELINE §10).
    """
    x = jnp.asarray(x)
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def signed_log1p(x) -> jnp.ndarray:
    """sign(x) * log(1 + |x|), derivative 1/(1+|x|) everywhere (also 1 at x = 0)."""
    x = jnp.asarray(x)
    neg = x < 0
    y = jnp.log1p(jnp.where(neg, -x, x))
    return jnp.where(neg, -y, y)


def signed_expm1(x) -> jnp.ndarray:
    """sign(x) * (exp(|x|) - 1): the inverse of :func:`signed_log1p` (translation parameterisation)."""
    x = jnp.asarray(x)
    neg = x < 0
    y = jnp.expm1(jnp.where(neg, -x, x))
    return jnp.where(neg, -y, y)


def quat_wxyz_to_xyzw(q) -> jnp.ndarray:
    """(..., 4) [w, x, y, z] -> (..., 4) [x, y, z, w]."""
    q = _check_last(q, 4, "quat_wxyz_to_xyzw")
    return jnp.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q) -> jnp.ndarray:
    """(..., 4) [x, y, z, w] -> (..., 4) [w, x, y, z]."""
    q = _check_last(q, 4, "quat_xyzw_to_wxyz")
    return jnp.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def quat_xyzw_to_rotmat(q) -> jnp.ndarray:
    """(..., 4) XYZW quaternion (any non-zero norm; it is normalised here) -> (..., 3, 3).

    A zero quaternion maps to the identity (instead of NaN).
    """
    q = _check_last(q, 4, "quat_xyzw_to_rotmat")
    n = safe_norm(q, keepdims=True)
    ok = n > 0
    q = jnp.where(ok, q / jnp.where(ok, n, 1.0), jnp.array([0.0, 0.0, 0.0, 1.0], q.dtype))
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
        [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
        [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def rotmat_to_quat_xyzw(R) -> jnp.ndarray:
    """(..., 3, 3) rotation -> (..., 4) unit XYZW quaternion, same choice of sign as roma.rotmat_to_unitquat.

    Shepperd's method: the largest of (R00, R11, R22, trace) picks the branch; in the trace branch w > 0,
    otherwise the component of the picked axis is positive. Only the picked (well-conditioned) candidate is
    normalised, so gradients are finite everywhere.
    """
    R = _check_mat3(R, "rotmat_to_quat_xyzw")
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cands = []
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        c = [None] * 4
        c[i] = 1 - tr + 2 * R[..., i, i]
        c[j] = R[..., j, i] + R[..., i, j]
        c[k] = R[..., k, i] + R[..., i, k]
        c[3] = R[..., k, j] - R[..., j, k]
        cands.append(jnp.stack(c, axis=-1))
    cands.append(
        jnp.stack(
            [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1], 1 + tr],
            axis=-1,
        )
    )
    cands = jnp.stack(cands, axis=-2)  # (..., 4 candidates, 4)
    decision = jnp.stack([R[..., 0, 0], R[..., 1, 1], R[..., 2, 2], tr], axis=-1)  # (..., 4)
    choice = jnp.argmax(decision, axis=-1)
    q = jnp.take_along_axis(cands, choice[..., None, None], axis=-2)[..., 0, :]
    n = safe_norm(q, keepdims=True)
    return q / jnp.where(n > 0, n, 1.0)


def skew(v) -> jnp.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrix [v]_x."""
    v = _check_last(v, 3, "skew")
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], axis=-2)


def rodrigues_coefficients(rv):
    """(sin t / t, (1 - cos t) / t^2) of (..., 3) axis-angle vectors (t = |rv|), each (...,), so that
    exp([rv]_x) = I + a K + b K^2 with K = [rv]_x; Taylor series below 1e-4 rad (finite gradients at 0)."""
    th2 = jnp.sum(rv * rv, axis=-1)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    return a, b


def rotvec_to_rotmat(rv) -> jnp.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) via Rodrigues; Taylor series below 1e-4 rad (finite grads at 0)."""
    rv = _check_last(rv, 3, "rotvec_to_rotmat")
    a, b = rodrigues_coefficients(rv)
    K = skew(rv)
    eye = jnp.eye(3, dtype=rv.dtype)
    return eye + a[..., None, None] * K + b[..., None, None] * jnp.matmul(K, K, precision=HIGHEST)


def rotmat_to_rotvec(R) -> jnp.ndarray:
    """(..., 3, 3) -> (..., 3) axis-angle with angle in [0, pi].

    Goes through the quaternion (robust near pi, where the skew part of R vanishes) and uses
    angle/sin(angle/2) ~ 2/w (1 + n^2/(3 w^2)...) near the identity so the gradient at R = I is finite.
    """
    q = rotmat_to_quat_xyzw(R)
    q = jnp.where(q[..., 3:] < 0, -q, q)  # w >= 0 -> angle in [0, pi]
    v, w = q[..., :3], q[..., 3]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < 1e-10
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    w_safe = jnp.where(small, w, 1.0)
    factor = jnp.where(small, 2.0 / w_safe * (1.0 - n2 / (3.0 * w_safe**2)), 2.0 * jnp.arctan2(n, w) / n)
    return v * factor[..., None]
