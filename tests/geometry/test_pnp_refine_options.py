"""pnp_ransac refinement options: object-space cost (SQPnP's) and the refit acceptance rule."""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from scipy.spatial.transform import Rotation

from monst3r_jax.geometry.pnp import PnPOptions, pnp_ransac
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
        opts = PnPOptions(num_hypotheses=8, refine_min_keep=keep)
        fn = lambda p, u, k: pnp_ransac(p, u, jnp.ones(P, bool), F, jnp.asarray(PP, jnp.float32), k, opts)  # noqa: E731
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
    from monst3r_jax.geometry.pnp_refine import _object_residuals, object_system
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
        H, g = object_system(*args)
        np.testing.assert_allclose(np.asarray(H), np.asarray(H_ref), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-10, atol=1e-10)


def test_select_ranked_matches_cumsum_search():
    """The bit-packed two-level index finds the same k-th True entry as searchsorted(cumsum(mask), k + 1)."""
    from monst3r_jax.geometry.pnp_sample import mask_index, select_ranked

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


def test_solve_spd_and_rotate_left_match_float64_references():
    """The unrolled LDL^T solve and the elementwise Rodrigues update used by the GN refiner, against float64
    numpy / scipy references (float32 inputs, tolerances ~100x the float32 round-off of these sizes)."""
    from monst3r_jax.geometry.pnp_refine import _rotate_left, _solve_spd

    rng = np.random.default_rng(11)
    J = rng.normal(size=(32, 40, 6)) * np.array([1, 10, 0.1, 1, 100, 1])  # badly scaled columns like H
    A = np.einsum("bki,bkj->bij", J, J) + 1e-3 * np.eye(6)
    b = rng.normal(size=(32, 6))
    x = np.asarray(jax.jit(_solve_spd)(jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32)), np.float64)
    x_ref = np.linalg.solve(A, b[..., None])[..., 0]
    res = np.einsum("bij,bj->bi", A, x) - b  # backward error, relative to |A| |x|
    scale = np.abs(A).max((1, 2)) * np.abs(x_ref).max(1)
    assert np.all(np.abs(res).max(1) < 1e-4 * scale)
    # an indefinite or zero matrix gives a non-finite or finite-garbage answer, never an exception
    assert np.asarray(jax.jit(_solve_spd)(jnp.zeros((6, 6)), jnp.ones(6))).shape == (6,)

    om = rng.normal(size=(64, 3)) * np.logspace(-6, 0.5, 64)[:, None]  # through the small-angle series
    R0 = Rotation.random(64, random_state=3).as_matrix()
    R = np.asarray(jax.jit(_rotate_left)(jnp.asarray(om, jnp.float32), jnp.asarray(R0, jnp.float32)))
    R_ref = Rotation.from_rotvec(om).as_matrix() @ R0
    np.testing.assert_allclose(R, R_ref, atol=2e-6)


def test_pixel_system_matches_separate_passes():
    """One fused pass = the Gauss-Newton system of the pixel residuals (autodiff) + pixel_cost (+ inlier_mask
    for the inlier-weighted form)."""
    from monst3r_jax.geometry.pnp_refine import _residuals, inlier_mask, pixel_cost, pixel_system

    def _normal_equations(R, t, x, m, w, f):  # J^T J and J^T r at y = (0, t), points behind the camera dropped
        w = w * ((R @ x)[2] + t[2] > 1e-6)
        y = jnp.concatenate([jnp.zeros(3, t.dtype), t])
        r = lambda y: _residuals(y, (R, x, m, jnp.sqrt(w), f)).reshape(-1)  # noqa: E731
        J = jax.jacfwd(r)(y)
        return J.T @ J, J.T @ r(y)

    _cost, _pixel_system = pixel_cost, pixel_system

    rng = np.random.default_rng(2)
    K, f = 512, 300.0
    R0 = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
    t0 = np.array([0.1, -0.2, 3.0])
    x = rng.normal(size=(3, K))
    c = R0 @ x + t0[:, None]
    m = c[:2] / c[2:] + rng.normal(scale=3.0 / f, size=(2, K))
    x[:, :5] = R0.T @ (np.array([[0.5], [-0.3], [-1.0]]) - t0[:, None])  # 5 points behind the camera
    valid = rng.random(K) < 0.9
    args = [jnp.asarray(a, jnp.float32) for a in (R0, t0, x, m)]
    thr = 5.0 / f
    w = jnp.asarray(valid, jnp.float32)
    H, g, cst, _, _ = jax.jit(lambda *a: _pixel_system(*a, w, f))(*args)
    H_ref, g_ref = _normal_equations(*args, w, f)
    tol = dict(rtol=1e-5, atol=1e-5 * float(jnp.abs(H_ref).max()))
    np.testing.assert_allclose(np.asarray(H), np.asarray(H_ref), **tol)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-5, atol=1e-5 * float(jnp.abs(g_ref).max()))
    np.testing.assert_allclose(float(cst), float(_cost(*args, w, f)), rtol=1e-5)
    # the cost of points in front (above: dominated by the 5 behind, which _cost divides by _MIN_DEPTH)
    wf = w.at[:5].set(0.0)
    cst_f = jax.jit(lambda *a: _pixel_system(*a, wf, f)[2])(*args)
    np.testing.assert_allclose(float(cst_f), float(_cost(*args, wf, f)), rtol=1e-5)
    H2, g2, cst2, mask, cnt = jax.jit(lambda *a: _pixel_system(*a, None, f, jnp.asarray(valid), thr))(*args)
    mask_ref = inlier_mask(*args, jnp.asarray(valid), thr)
    np.testing.assert_array_equal(np.asarray(mask), np.asarray(mask_ref))
    assert int(cnt) == int(mask_ref.sum()) and 0 < int(cnt) < K
    wm = mask_ref.astype(jnp.float32)
    np.testing.assert_allclose(np.asarray(H2), np.asarray(_normal_equations(*args, wm, f)[0]), **tol)
    np.testing.assert_allclose(float(cst2), float(_cost(*args, wm, f)), rtol=1e-5)


def test_refine_inliers_gn_matches_reference_loop():
    """The fused refinement loop of pnp_ransac = refine_pose_gn on the inliers + re-selection, round by
    round (the former code path), on rough starts with outliers."""
    from monst3r_jax.geometry.pnp_refine import inlier_mask, refine_inliers_gn

    def reference(R, t, x, m, valid, thr, f, rounds=3, steps=2, keep=0.5):
        w = inlier_mask(R, t, x, m, valid, thr)
        cnt = jnp.sum(w, dtype=jnp.int32)
        for _ in range(rounds):
            R2, t2, ok2 = refine_pose_gn(R, t, x, m, w.astype(jnp.float32), f, steps=steps)
            w2 = inlier_mask(R2, t2, x, m, valid, thr)
            cnt2 = jnp.sum(w2, dtype=jnp.int32)
            take = ok2 & (cnt >= 6) & (cnt2 >= keep * cnt)
            R, t = jnp.where(take, R2, R), jnp.where(take, t2, t)
            w, cnt = jnp.where(take, w2, w), jnp.where(take, cnt2, cnt)
        return R, t, w, cnt

    rng = np.random.default_rng(4)
    B, K, f = 24, 1024, 250.0
    R_true = Rotation.random(B, random_state=4).as_matrix()
    t_true = np.concatenate([rng.normal(size=(B, 2)) * 0.3, rng.uniform(3, 6, (B, 1))], 1)
    x = rng.normal(size=(B, 3, K))
    c = np.einsum("bij,bjk->bik", R_true, x) + t_true[..., None]
    m = c[:, :2] / c[:, 2:] + rng.normal(scale=1.0 / f, size=(B, 2, K))
    out = rng.random((B, K)) < 0.3
    m = np.where(out[:, None], rng.uniform(-0.6, 0.6, (B, 2, K)), m)
    R0 = Rotation.from_rotvec(rng.normal(size=(B, 3)) * 0.02).as_matrix() @ R_true
    t0 = t_true + rng.normal(size=(B, 3)) * 0.05
    valid = rng.random((B, K)) < 0.95
    args = [jnp.asarray(a, jnp.float32) for a in (R0, t0, x, m)] + [jnp.asarray(valid)]
    thr = 5.0 / f
    got = jax.jit(jax.vmap(lambda *a: refine_inliers_gn(*a, thr, f)))(*args)
    ref = jax.jit(jax.vmap(lambda *a: reference(*a, thr, f)))(*args)
    np.testing.assert_allclose(np.asarray(got[0]), np.asarray(ref[0]), atol=2e-5)
    np.testing.assert_allclose(np.asarray(got[1]), np.asarray(ref[1]), atol=2e-5 * 6)
    # float32 round-off of two summation orders may flip a point sitting on the threshold
    assert np.mean(np.asarray(got[2]) != np.asarray(ref[2])) < 1e-3
    assert np.all(np.abs(np.asarray(got[3]) - np.asarray(ref[3])) <= 2)
    # and the refit is a real improvement over the start (rotation error, float64)
    err = lambda R: np.degrees(Rotation.from_matrix(np.einsum("bji,bjk->bik", R, R_true)).magnitude())  # noqa: E731
    assert np.median(err(np.asarray(got[0], np.float64))) < 0.3 * np.median(err(R0))
