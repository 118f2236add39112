"""pnp_ransac on synthetic problems: accuracy with outliers, vmap == per-pair calls, degenerate inputs.

All calls share one jitted function with P = 500 so the file compiles twice (single + vmapped).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from monst3r_jax.geometry.pnp import PnPOptions, pnp_ransac

F, PP, HW = 300.0, np.array([320.0, 240.0]), (480, 640)
P, OUTLIER_FRAC, NOISE_PX = 500, 0.3, 0.5


def make_problem(seed):
    """Random camera (w2c) looking at points 2-8 m away; 30% of pixels replaced by uniform random pixels."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(size=3) * 2.0
    pix = rng.uniform([0, 0], [HW[1], HW[0]], size=(P, 2))
    z = rng.uniform(2.0, 8.0, size=P)
    cam = np.concatenate([(pix - PP) / F * z[:, None], z[:, None]], 1)
    world = (cam - t) @ R  # x = R^T (c - t)
    pix_obs = pix + rng.normal(scale=NOISE_PX, size=pix.shape)
    out = rng.random(P) < OUTLIER_FRAC
    pix_obs[out] = rng.uniform([0, 0], [HW[1], HW[0]], size=(out.sum(), 2))
    return world.astype(np.float32), pix_obs.astype(np.float32), R, t


@functools.partial(jax.jit, static_argnames=())
def solve(points, pixels, mask, key):
    return pnp_ransac(points, pixels, mask, F, jnp.asarray(PP, jnp.float32), key)


solve_batch = jax.jit(jax.vmap(lambda p, u, m, k: pnp_ransac(p, u, m, F, jnp.asarray(PP, jnp.float32), k)))


def rot_err_deg(Ra, Rb):
    return np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


def test_synthetic_accuracy_and_vmap():
    seeds = list(range(8))
    probs = [make_problem(s) for s in seeds]
    pts = np.stack([p[0] for p in probs])
    pix = np.stack([p[1] for p in probs])
    msk = np.ones((8, P), bool)
    keys = jax.random.split(jax.random.key(1), 8)
    batch = solve_batch(pts, pix, msk, keys)
    for b, (_, _, R, t) in enumerate(probs):
        single = solve(pts[b], pix[b], msk[b], keys[b])
        assert bool(single.success)
        w2c = np.asarray(single.w2c, np.float64)
        # 0.5 deg and 1% of the translation norm (the brief's acceptance); the GT is w2c (R, t)
        assert rot_err_deg(w2c[:3, :3], R) < 0.5
        assert np.linalg.norm(w2c[:3, 3] - t) < 0.01 * np.linalg.norm(t)
        # c2w is the exact inverse of w2c
        np.testing.assert_allclose(np.asarray(single.c2w) @ np.asarray(single.w2c), np.eye(4), atol=1e-5)
        # about 70% inliers (plus outliers that happen to fall within 5 px)
        assert 0.65 * P < int(single.num_inliers) < 0.8 * P
        # vmapped == per-pair (same key -> same samples; float32 round-off only)
        np.testing.assert_allclose(np.asarray(batch.w2c[b]), np.asarray(single.w2c), atol=2e-4)
        assert abs(int(batch.num_inliers[b]) - int(single.num_inliers)) <= 1
        assert bool(batch.success[b])


def _check_failure(res):
    assert not bool(res.success)
    assert int(res.num_inliers) == 0
    np.testing.assert_array_equal(np.asarray(res.w2c), np.eye(4))
    np.testing.assert_array_equal(np.asarray(res.c2w), np.eye(4))
    assert not np.asarray(res.inliers).any()


def test_degenerate_inputs():
    pts, pix, _, _ = make_problem(0)
    key = jax.random.key(0)
    three = np.zeros(P, bool)
    three[:3] = True
    _check_failure(solve(pts, pix, three, key))  # fewer than 4 valid points
    _check_failure(solve(pts, pix, np.zeros(P, bool), key))  # all masked
    _check_failure(solve(np.full_like(pts, np.nan), pix, np.ones(P, bool), key))  # all NaN
    # NaN / inf points among good ones are dropped, not propagated
    bad = pts.copy()
    bad[::7] = np.nan
    bad[3::11, 1] = np.inf
    res = solve(bad, pix, np.ones(P, bool), key)
    assert bool(res.success) and np.isfinite(np.asarray(res.w2c)).all()
    assert not np.asarray(res.inliers)[::7].any()
    # degenerate geometry: all points identical -> no valid P3P hypothesis -> failure, finite identity
    same = np.broadcast_to(pts[:1], pts.shape).copy()
    _check_failure(solve(same, pix, np.ones(P, bool), key))


def test_bad_shapes_raise():
    pts, pix, _, _ = make_problem(0)
    import pytest

    with pytest.raises(ValueError, match="points must be"):
        pnp_ransac(pts[:, :2], pix, np.ones(P, bool), F, PP, jax.random.key(0))
    with pytest.raises(ValueError, match="mask must be"):
        pnp_ransac(pts, pix, np.ones(P + 1, bool), F, PP, jax.random.key(0))
    with pytest.raises(ValueError, match="refine_solver"):
        PnPOptions(refine_solver="x")
    with pytest.raises(TypeError, match="options must be a PnPOptions"):
        pnp_ransac(pts, pix, np.ones(P, bool), F, PP, jax.random.key(0), {"refine_solver": "gn"})
    assert hash(PnPOptions()) == hash(PnPOptions()) and PnPOptions(refine_rounds=2) != PnPOptions()
