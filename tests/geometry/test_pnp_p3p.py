"""P3P minimal solver and the pose refiners used by pnp_ransac."""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from scipy.spatial.transform import Rotation

from monst3r_jax.geometry.pnp_p3p import p3p
from monst3r_jax.geometry.pnp_refine import _residuals, pixel_system, refine_pose, refine_pose_gn


def random_p3p(n, seed=0):
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    t = rng.normal(size=(n, 3))
    cam = rng.uniform(-1, 1, (n, 3, 3))
    cam[..., 2] = rng.uniform(1, 6, (n, 3))
    x = np.einsum("bji,bkj->bki", R, cam - t[:, None])  # x = R^T (c - t)
    y = cam / np.linalg.norm(cam, axis=-1, keepdims=True)
    return y.astype(np.float32), x.astype(np.float32), R, t


def test_p3p_recovers_true_pose():
    y, x, R, t = random_p3p(4000)
    Rs, ts, ok = map(np.asarray, jax.jit(p3p)(y, x))
    err = np.linalg.norm(Rs - R[:, None], axis=(-2, -1)) + np.linalg.norm(ts - t[:, None], axis=-1)
    best = np.where(ok, err, np.inf).min(1)
    # float32: measured 99.2% of random problems within 1e-3 (float64: 100% within 1e-10)
    assert (best < 1e-3).mean() > 0.98
    assert (best < 1e-2).mean() > 0.99
    assert np.isfinite(Rs).all() and np.isfinite(ts).all()
    # every valid slot is a proper rotation and a true P3P solution: the 3 points project onto their rays
    Rv, tv = Rs[ok], ts[ok]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", Rv, Rv), np.broadcast_to(np.eye(3), Rv.shape), atol=1e-4)
    xv = np.broadcast_to(x[:, None], (*ok.shape, 3, 3))[ok]
    yv = np.broadcast_to(y[:, None], (*ok.shape, 3, 3))[ok]
    c = np.einsum("nij,nkj->nki", Rv, xv) + tv[:, None]
    cos = np.sum(c * yv, -1) / np.linalg.norm(c, axis=-1)
    assert np.percentile(1 - cos, 99) < 1e-5
    # invalid slots hold the identity
    np.testing.assert_array_equal(Rs[~ok], np.broadcast_to(np.eye(3), Rs[~ok].shape))


def test_p3p_degenerate_is_invalid_not_nan():
    y, x, _, _ = random_p3p(4)
    x[0] = x[0, :1]  # three identical world points
    x[1, 2] = x[1, 0] + 0.5 * (x[1, 1] - x[1, 0])  # collinear world points
    y[2] = 0.0  # zero bearings
    Rs, ts, ok = map(np.asarray, jax.jit(p3p)(y, x))
    assert not ok[:3].any()
    assert np.isfinite(Rs).all() and np.isfinite(ts).all()


def noisy_problem(K=400, seed=0, f=250.0):
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix()
    t = np.array([0.2, -0.1, 4.0])
    x = rng.normal(size=(K, 3))
    c = x @ R.T + t
    m = c[:, :2] / c[:, 2:] + rng.normal(scale=1.0 / f, size=(K, 2))
    R0 = Rotation.from_rotvec(rng.normal(size=3) * 0.03).as_matrix() @ R  # perturbed start
    t0 = t + rng.normal(size=3) * 0.05
    w = (rng.random(K) < 0.8).astype(np.float64)
    return R0, t0, x.T.copy(), m.T.copy(), w, f


def test_normal_equations_match_autodiff():
    R0, t0, x, m, w, f = (jnp.asarray(a, jnp.float32) if isinstance(a, np.ndarray) else a
                          for a in noisy_problem(60))
    y0 = jnp.concatenate([jnp.zeros(3), t0])
    J = jax.jacfwd(lambda y: _residuals(y, (R0, x, m, w, f)).reshape(-1))(y0)
    r = _residuals(y0, (R0, x, m, w, f)).reshape(-1)
    H, g, _, _, _ = pixel_system(R0, t0, x, m, w, f)
    # w is 0/1 so J^T J of the weighted residuals equals the weighted normal equations
    np.testing.assert_allclose(np.asarray(H), np.asarray(J.T @ J), rtol=1e-4, atol=1e-3 * float(jnp.abs(H).max()))
    np.testing.assert_allclose(np.asarray(g), np.asarray(J.T @ r), rtol=1e-4, atol=1e-4 * float(jnp.abs(g).max()))


def test_refiners_reach_float64_optimum():
    R0, t0, x, m, w, f = noisy_problem()

    def res64(p):  # float64 reference: scipy least squares on the same residual
        R = Rotation.from_rotvec(p[:3]).as_matrix() @ R0
        c = x.T @ R.T + p[3:]
        return ((f * (c[:, :2] / c[:, 2:] - m.T)) * w[:, None]).ravel()

    p = scipy.optimize.least_squares(res64, np.concatenate([np.zeros(3), t0]), xtol=1e-14, ftol=1e-14).x
    R_ref, t_ref = Rotation.from_rotvec(p[:3]).as_matrix() @ R0, p[3:]
    args = [jnp.asarray(a, jnp.float32) for a in (R0, t0, x, m, w)]
    for fn in (jax.jit(lambda *a: refine_pose_gn(*a, f, steps=8)), jax.jit(lambda *a: refine_pose(*a, f))):
        R, t, ok = fn(*args)
        assert bool(ok)
        dR = np.asarray(R, np.float64).T @ R_ref
        # small-angle error from the skew part (arccos of the trace is too coarse near 0 in float32)
        ang = np.linalg.norm([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
        assert np.degrees(ang) < 2e-3
        assert np.linalg.norm(np.asarray(t) - t_ref) < 2e-4 * np.linalg.norm(t_ref)
