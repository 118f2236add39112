"""pnp_ransac refinement options: object-space cost (SQPnP's) and the refit acceptance rule."""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from scipy.spatial.transform import Rotation

from monst3r_jax.geometry.pnp import pnp_ransac
from monst3r_jax.geometry.pnp_refine import refine_pose, refine_pose_gn


def _small_angle_deg(Ra, Rb):
    dR = np.asarray(Ra, np.float64).T @ np.asarray(Rb, np.float64)
    return np.degrees(np.linalg.norm([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2)


def test_object_cost_reaches_float64_optimum():
    """The 'object' LM reaches the float64 minimiser of sum w |(I - v v^T/|v|^2)(R x + t)|^2 (scipy)."""
    rng = np.random.default_rng(3)
    K, f = 400, 250.0
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix()
    t = np.array([0.2, -0.1, 4.0])
    x = rng.normal(size=(K, 3))
    c = x @ R.T + t
    m = c[:, :2] / c[:, 2:] + rng.normal(scale=1.0 / f, size=(K, 2))
    R0 = Rotation.from_rotvec(rng.normal(size=3) * 0.03).as_matrix() @ R
    t0 = t + rng.normal(size=3) * 0.05
    w = (rng.random(K) < 0.8).astype(np.float64)
    v = np.concatenate([m, np.ones((K, 1))], 1)

    def res64(p):
        cc = x @ (Rotation.from_rotvec(p[:3]).as_matrix() @ R0).T + p[3:]
        r = cc - v * (np.sum(v * cc, 1) / np.sum(v * v, 1))[:, None]
        return (r * np.sqrt(w)[:, None]).ravel()

    p = scipy.optimize.least_squares(res64, np.concatenate([np.zeros(3), t0]), xtol=1e-14, ftol=1e-14).x
    R_ref, t_ref = Rotation.from_rotvec(p[:3]).as_matrix() @ R0, p[3:]
    args = [jnp.asarray(a, jnp.float32) for a in (R0, t0, x.T, m.T, w)]
    Rj, tj, ok = jax.jit(lambda *a: refine_pose_gn(*a, f, steps=8, cost="object"))(*args)
    assert bool(ok)
    assert _small_angle_deg(Rj, R_ref) < 2e-3
    assert np.linalg.norm(np.asarray(tj) - t_ref) < 2e-4 * np.linalg.norm(t_ref)
    # the optimistix refiner on the same cost reaches the same minimiser
    Ro, to, oko = jax.jit(lambda *a: refine_pose(*a, f, max_steps=16, cost="object"))(*args)
    assert bool(oko)
    assert _small_angle_deg(Ro, R_ref) < 2e-3
    assert np.linalg.norm(np.asarray(to) - t_ref) < 2e-4 * np.linalg.norm(t_ref)
    # and it is a different estimator from the pixel one (weights points by depth^2): not the same pose
    Rp, _, _ = jax.jit(lambda *a: refine_pose_gn(*a, f, steps=8))(*args)
    assert _small_angle_deg(Rp, R_ref) > 1e-3


F, PP, HW, P = 300.0, np.array([320.0, 240.0]), (480, 640), 600


def _problems(n, noise_px=1.0, near_frac=0.3, near_px=20.0):
    """Points 2-8 m in front of random cameras, Gaussian pixel noise; a fraction ``near_frac`` of the
    pixels are outliers displaced uniformly within ``near_px`` of the truth, so about (5 / 20)^2 of them
    fall inside the 5 px threshold of any pose near the truth -- a different few for each pose."""
    rng = np.random.default_rng(7)
    pts, pix, Rs = [], [], []
    for s in range(n):
        R = Rotation.random(random_state=s).as_matrix()
        t = rng.normal(size=3)
        u = rng.uniform([0, 0], [HW[1], HW[0]], size=(P, 2))
        z = rng.uniform(2.0, 8.0, size=P)
        cam = np.concatenate([(u - PP) / F * z[:, None], z[:, None]], 1)
        pts.append((cam - t) @ R)
        obs = u + rng.normal(scale=noise_px, size=u.shape)
        near = rng.random(P) < near_frac
        ang, rad = rng.uniform(0, 2 * np.pi, P), near_px * np.sqrt(rng.random(P))
        obs[near] = u[near] + np.stack([np.cos(ang), np.sin(ang)], 1)[near] * rad[near, None]
        pix.append(obs)
        Rs.append(R)
    return np.float32(pts), np.float32(pix), np.stack(Rs)


def test_refit_kept_when_it_drops_near_threshold_points():
    """The refit of a (rough, 4-point) P3P pose keeps every good point but trades the few outliers inside
    the threshold for a different few, so it loses an inlier about half of the time. The former rule
    (refine_min_keep=1: never lose an inlier) then returns the raw P3P pose; the default (0.5) keeps the
    refit: several times lower error on those problems, and never worse by more than float32 noise."""
    n = 16
    pts, pix, Rs = _problems(n)
    keys = jax.random.split(jax.random.key(0), n)

    def solve(keep):
        fn = lambda p, u, k: pnp_ransac(p, u, jnp.ones(P, bool), F, jnp.asarray(PP, jnp.float32), k,  # noqa: E731
                                        num_hypotheses=8, refine_min_keep=keep)
        return jax.jit(jax.vmap(fn))(pts, pix, keys)

    new, old = solve(0.5), solve(1.0)
    assert bool(jnp.all(new.success)) and bool(jnp.all(old.success))
    err_new = np.array([_small_angle_deg(np.asarray(new.w2c[b, :3, :3]), Rs[b]) for b in range(n)])
    err_old = np.array([_small_angle_deg(np.asarray(old.w2c[b, :3, :3]), Rs[b]) for b in range(n)])
    assert np.sum(err_new < 0.5 * err_old) >= 3, (err_new, err_old)  # the former rule left these unrefined
    assert err_new.mean() < 0.7 * err_old.mean(), (err_new, err_old)
    assert np.all(err_new < err_old + 1e-2), (err_new, err_old)


def test_object_normal_equations_match_autodiff():
    """The closed-form A^T Q A sums equal J^T W J and J^T W r of the object residuals (float64 autodiff)."""
    from monst3r_jax.geometry.pnp_refine import _normal_equations_object, _object_residuals
    from monst3r_jax.geometry.rotation import rotvec_to_rotmat

    rng = np.random.default_rng(5)
    K = 50
    R0 = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    t0 = np.array([0.3, -0.2, 3.0])
    x, m = rng.normal(size=(3, K)), rng.normal(scale=0.4, size=(2, K))
    w = rng.uniform(0.0, 2.0, K)  # general (not only 0/1) weights
    with jax.enable_x64():
        args = [jnp.asarray(a, jnp.float64) for a in (R0, t0, x, m, w)]

        def res(y):
            R = rotvec_to_rotmat(y[:3]) @ args[0]
            return _object_residuals(R, args[1] + y[3:], args[2], args[3])  # (3, K)

        y0 = jnp.zeros(6, jnp.float64)
        J = jax.jacfwd(res)(y0)  # (3, K, 6)
        r = res(y0)
        H_ref = jnp.einsum("k,ika,ikb->ab", args[4], J, J)
        g_ref = jnp.einsum("k,ika,ik->a", args[4], J, r)
        H, g = _normal_equations_object(*args)
        np.testing.assert_allclose(np.asarray(H), np.asarray(H_ref), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-10, atol=1e-10)


def test_select_ranked_matches_cumsum_search():
    """The bit-packed two-level index finds the same k-th True entry as searchsorted(cumsum(mask), k + 1)."""
    from monst3r_jax.geometry.pnp_refine import mask_index, select_ranked

    rng = np.random.default_rng(0)
    for P, frac in ((37, 0.5), (1000, 0.03), (4097, 0.9), (64, 1.0), (96, 0.0)):
        mask = rng.random(P) < frac
        ix = mask_index(jnp.asarray(mask))
        n = int(mask.sum())
        assert int(ix.count) == n
        if n == 0:
            assert 0 <= int(select_ranked(ix, jnp.zeros(3, jnp.int32))[0]) < P  # in range, gated by callers
            continue
        ranks = np.concatenate([np.arange(min(n, 50)), [n - 1], rng.integers(0, n, 200)]).astype(np.int32)
        expect = np.searchsorted(np.cumsum(mask), ranks + 1, side="left")
        got = np.asarray(jax.jit(select_ranked)(ix, jnp.asarray(ranks)))
        np.testing.assert_array_equal(got, expect)
        assert mask[got].all()
