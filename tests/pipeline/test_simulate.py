"""Simulated predictions: exact (up to the pair scale) when noise=0, perturbed otherwise."""

import numpy as np
from scipy.spatial.transform import Rotation

from monst3r_jax.simulate import simulate_pair_predictions


def _scene(n=3, h=12, w=16, seed=0):
    rng = np.random.default_rng(seed)
    depth = 2 + rng.random((n, h, w))
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.1, (n, 3))).as_matrix()
    c2w[:, :3, 3] = rng.normal(0, 0.3, (n, 3))
    k = np.array([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]])
    return depth, c2w, k


def test_noise_free_is_exact_up_to_pair_scale():
    depth, c2w, k = _scene()
    edges = np.array([[0, 1], [2, 0]])
    p = simulate_pair_predictions(depth, c2w, k, edges, noise=0.0)
    h, w = depth.shape[1:]
    v, u = np.mgrid[0:h, 0:w]
    for e, (i, j) in enumerate(edges):
        # view 1: frame i in camera i, so z / depth_i is the pair scale everywhere
        s = p["pts1"][e][..., 2] / depth[i]
        np.testing.assert_allclose(s, s.flat[0], rtol=1e-5)
        np.testing.assert_allclose(p["pts1"][e][..., 0] / s, (u - w / 2) / 20.0 * depth[i], rtol=1e-4, atol=1e-5)
        # view 2: frame j expressed in camera i, same scale
        xj = np.stack([(u - w / 2) / 20.0 * depth[j], (v - h / 2) / 20.0 * depth[j], depth[j]], -1)
        rel = np.linalg.inv(c2w[i]) @ c2w[j]
        np.testing.assert_allclose(p["pts2"][e] / s.flat[0], xj @ rel[:3, :3].T + rel[:3, 3], rtol=1e-4, atol=1e-5)
        assert (p["conf1"][e] > 1).all() and (p["conf2"][e] > 1).all()


def test_noise_changes_points_and_conf_tracks_it():
    depth, c2w, k = _scene(h=40, w=48)
    edges = np.array([[0, 1]])
    p = simulate_pair_predictions(depth, c2w, k, edges, noise=1.0, seed=3)
    s = np.median(p["pts1"][0][..., 2] / depth[0])
    rel_err = np.abs(p["pts1"][0][..., 2] / s - depth[0]) / depth[0]
    assert 0.002 < np.median(rel_err) < 0.1
    # confidences are lower where the error is large (outliers)
    big = rel_err > np.quantile(rel_err, 0.99)
    assert p["conf1"][0][big].mean() < p["conf1"][0][~big].mean()


def test_bench_error_model_reproduces_the_shared_bench(shared):
    """The bench model's parameters and decoded views match two stored room_orbit edges bit for bit
    (pred.npz md5s: the README says a decoder following its steps is exact in float64)."""
    import hashlib

    from monst3r_jax.simulate import bench_decode_view, bench_pair_params

    scene = shared("bench", "scenes", "room_orbit")
    gt, pr = np.load(scene / "gt.npz"), np.load(scene / "pred.npz")
    for r in (5, 100):
        i, j = (int(x) for x in pr["edges"][r])
        d_i = gt["depth"][i].astype(np.float64)
        p = bench_pair_params(int(pr["scene_seed"]), i, j, d_i, gt["c2w"][i], gt["c2w"][j])
        for key in ("G", "C", "sz", "sxy", "p_out", "A", "seed", "scale"):
            np.testing.assert_allclose(p[key], pr[key][r], rtol=1e-12, atol=0, err_msg=key)
        out = []
        for k, v in ((0, i), (1, j)):
            out += bench_decode_view(gt["depth"][v], gt["dynamic_mask"][v], float(pr["focal"]), p, k)
        md5 = [hashlib.md5(np.ascontiguousarray(a).tobytes()).hexdigest() for a in out]
        assert md5 == list(pr["checksum_md5"][r]), f"edge {(i, j)}"
