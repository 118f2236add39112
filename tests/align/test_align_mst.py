"""MST init vs the official internals of the objective fixture (tree, focals incl. the stale-focal quirk,
poses, initial parameters), with the official cv2 PnP (default) and with the pure-JAX PnP."""

import numpy as np
import pytest
from align_problem import fixture_problem, fixture_state
from scipy.spatial.transform import Rotation

from monst3r_jax.align.mst import image_confidence, mst_init


@pytest.fixture(scope="module")
def init():
    pairs, fx = fixture_problem()
    return pairs, fx, mst_init(pairs)


@pytest.mark.slow
def test_tree_scores_focals(init):
    pairs, fx, r = init
    np.testing.assert_allclose(r.scores, fx["edge_scores"], rtol=1e-6)
    np.testing.assert_array_equal(r.tree_edges, fx["mst_edges"])  # same tree, same processing order
    # Weiszfeld focal = ratios of float32 means over 36864 pixels: against float64 the same focal is off by
    # 2e-7 (pairwise sum) .. 1.9e-6 (8 running sums: AVX2) .. 1.8e-5 (one running sum), depending on how the
    # CPU's code accumulates; ours and the fixture's (torch) each carry that error: rtol 2 x 1.8e-5 (an AMD
    # AVX2 machine measured 7.9e-6)
    np.testing.assert_allclose(r.focals, fx["mst_focals"], rtol=4e-5)  # stale-focal quirk included
    assert r.pnp_frames == [1, 5, 6]  # frames never first node of a tree edge
    assert str(fx["im_conf_md5"]) == __import__("hashlib").md5(image_confidence(pairs).tobytes()).hexdigest()


def _check_poses(r, ref, pnp_lim):
    for n in range(8):
        ang = np.degrees(np.linalg.norm(Rotation.from_matrix(r.poses[n, :3, :3].T @ ref[n, :3, :3]).as_rotvec()))
        dt = np.abs(r.poses[n, :3, 3] - ref[n, :3, 3]).max()
        lim = pnp_lim if n in r.pnp_frames else (1e-3, 1e-4)
        assert ang < lim[0] and dt < lim[1], (n, ang, dt)


@pytest.mark.slow
def test_poses_and_initial_params(init):
    """Procrustes-posed frames: 1e-3 deg / 1e-4 m. PnP frames with the same cv2 call: 0.05 deg / 2 mm
    (RANSAC sees float32 round-off differences of the tree point clouds)."""
    _, fx, r = init
    _check_poses(r, fx["mst_poses_unnormalised"], (0.05, 2e-3))
    p0 = fixture_state(fx, "state0")
    keep = list(range(8))
    np.testing.assert_allclose(r.params.pw_poses, p0.pw_poses, atol=2e-4)  # independent of PnP
    # 20 ln(mean focal): the focals' float32 summation-order error (<= 1.8e-5 relative, see above) becomes
    # 1.8e-5 / ln(190) = 3.4e-6 relative here, ours and the fixture's: rtol 2 x 3.4e-6 -> 1e-5
    np.testing.assert_allclose(r.params.focals, p0.focals, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(r.params.log_depth)[keep], np.asarray(p0.log_depth)[keep], atol=5e-4)
    np.testing.assert_allclose(np.asarray(r.params.poses)[keep], np.asarray(p0.poses)[keep], atol=1e-4)


@pytest.mark.slow
def test_fixed_mode_differs_from_parity(init):
    pairs, fx, _ = init
    r = mst_init(pairs, parity=False)
    d = np.abs(r.focals - fx["mst_focals"])
    assert d.max() > 1.0  # the quirk matters on this problem (measured up to 6.7 px)
    np.testing.assert_array_equal(r.tree_edges, fx["mst_edges"])


@pytest.mark.slow
def test_jax_pnp_variant(init):
    """Pure-JAX PnP: measured 0.36 deg / 3.1 cm on frame 1 (vs cv2's 10 iterations) -> 0.5 deg / 5 cm."""
    pairs, fx, _ = init
    r = mst_init(pairs, pnp="jax")
    _check_poses(r, fx["mst_poses_unnormalised"], (0.5, 0.05))
