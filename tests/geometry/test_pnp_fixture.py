"""fast_pnp against the official fixture (bench functions.npz, block 'pnp').

Input: pred2 of room_orbit pair (3, 6) with extra outliers, mask conf2 > 3. The official results come from
cv2.solvePnPRansac (10 iterations for fast_pnp, 100 for the raw PairViewer call). A different RANSAC
samples differently, so we compare errors against the ground truth, not bits: our rotation / translation
errors must not exceed the official ones by more than the margins below.
"""

import jax
import numpy as np
import pytest
from conftest import shared_path

from monst3r_jax.geometry.pnp import fast_pnp, focal_candidates

ROT_MARGIN_DEG = 0.1  # official errors are ~0.8-1.0 deg (dominated by the simulated prediction errors)
TRANS_MARGIN = 0.01  # pointmap units; |t_gt| * pair_scale = 0.204
PAIR_SCALE = 0.5760061252643115  # functions.json pnp.pair_scale: the points are scaled by it


@pytest.fixture(scope="module")
def fx():
    d = np.load(shared_path("bench", "functions.npz"))
    return {k: d[k] for k in d.files if k.startswith("pnp_")}


def pose_err(c2w, gt):
    c2w = np.asarray(c2w, np.float64)
    dR = c2w[:3, :3].T @ gt[:3, :3]
    rot = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return rot, np.linalg.norm(c2w[:3, 3] - PAIR_SCALE * gt[:3, 3])


known = jax.jit(lambda p, m, k: fast_pnp(p, 190.0, m, key=k))
search = jax.jit(lambda p, m, k: fast_pnp(p, None, m, key=k))


def test_known_focal(fx):
    gt = fx["pnp_gt_c2w_unscaled"]
    rot_off, tr_off = pose_err(fx["pnp_a_known_focal_c2w"], gt)
    for seed in range(2):
        f, c2w, ok = known(fx["pnp_input_pts3d"], fx["pnp_input_mask"], jax.random.key(seed))
        assert bool(ok) and float(f) == 190.0
        rot, tr = pose_err(c2w, gt)
        assert rot <= rot_off + ROT_MARGIN_DEG, (rot, rot_off)
        assert tr <= tr_off + TRANS_MARGIN, (tr, tr_off)
        # close to the official pose itself. Measured over 6 keys: 0.12-0.16 deg and 0.032-0.036 apart
        # (more than the README's "~0.1 deg / a few mm" between RANSACs: our refit minimises the pixel
        # reprojection error, cv2's SQPnP an object-space error; ours is the closer one to the GT).
        assert pose_err(c2w, _unscale(fx["pnp_a_known_focal_c2w"]))[0] < 0.25
        assert np.linalg.norm(np.asarray(c2w)[:3, 3] - fx["pnp_a_known_focal_c2w"][:3, 3]) < 0.05


def _unscale(c2w):
    out = np.array(c2w, np.float64)
    out[:3, 3] /= PAIR_SCALE
    return out


def test_inlier_count_vs_cv2(fx):
    """Same 5 px criterion: we should find at least about as many inliers as cv2 (100 iterations)."""
    from monst3r_jax.geometry.pnp import PnPOptions, pnp_ransac

    H, W = fx["pnp_input_mask"].shape
    yy, xx = np.mgrid[:H, :W]
    pix = np.stack([xx, yy], -1).reshape(-1, 2).astype(np.float32)
    res = jax.jit(lambda p, m, k: pnp_ransac(p, pix, m, 190.0, np.array([W / 2, H / 2]), k,
                                                  PnPOptions(num_hypotheses=100)))(
        fx["pnp_input_pts3d"].reshape(-1, 3), fx["pnp_input_mask"].reshape(-1), jax.random.key(0)
    )
    assert bool(res.success)
    assert int(res.num_inliers) >= 0.98 * int(fx["pnp_c_ninliers"])
    assert int(res.num_inliers) <= int(fx["pnp_input_mask"].sum())


@pytest.mark.slow
def test_focal_search(fx):
    gt = fx["pnp_gt_c2w_unscaled"]
    rot_off, tr_off = pose_err(fx["pnp_b_focal_search_c2w"], gt)
    f, c2w, ok = search(fx["pnp_input_pts3d"], fx["pnp_input_mask"], jax.random.key(0))
    assert bool(ok)
    grid = focal_candidates(*fx["pnp_input_mask"].shape)
    step = np.log(grid[1] / grid[0])
    assert abs(np.log(float(f) / float(fx["pnp_b_focal_search_focal"]))) <= step * 1.001
    assert np.min(np.abs(grid - float(f))) < 1e-3 * float(f)  # it is one of the grid values
    rot, tr = pose_err(c2w, gt)
    assert rot <= rot_off + ROT_MARGIN_DEG, (rot, rot_off)
    assert tr <= tr_off + TRANS_MARGIN, (tr, tr_off)


def test_fast_pnp_bad_input():
    with pytest.raises(ValueError, match="pts3d must be"):
        fast_pnp(np.zeros((4, 5)), 100.0, np.ones((4, 5), bool))
    with pytest.raises(ValueError, match="mask must be"):
        fast_pnp(np.zeros((4, 5, 3)), 100.0, np.ones((4, 6), bool))


def test_fast_pnp_too_few_points(fx):
    m = np.zeros_like(fx["pnp_input_mask"])
    m[0, :3] = True
    f, c2w, ok = known(fx["pnp_input_pts3d"], m, jax.random.key(0))
    assert not bool(ok)
    np.testing.assert_array_equal(np.asarray(c2w), np.eye(4))
