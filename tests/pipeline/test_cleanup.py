"""clean_pointcloud: an analytic two-camera construction."""

import numpy as np

from monst3r_jax.cleanup import clean_pointcloud


def _setup():
    # two cameras looking down +z from the same centre; frame 1 sees a wall at depth 4, frame 0 at depth 2
    h, w, f = 8, 10, 10.0
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    K = np.stack([k, k])
    c2w = np.stack([np.eye(4), np.eye(4)])
    depths = np.stack([np.full((h, w), 2.0), np.full((h, w), 4.0)])
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([np.stack([(u - w / 2) / f * d, (v - h / 2) / f * d, np.full((h, w), d)], -1) for d in (2.0, 4.0)])
    return K, c2w, depths, pts


def test_less_confident_floaters_are_cleaned():
    K, c2w, depths, pts = _setup()
    conf = np.stack([np.full((8, 10), 2.0), np.full((8, 10), 5.0)])
    conf[0, 3, 4] = 9.0  # this pixel of frame 0 is more confident than frame 1's: kept
    out = clean_pointcloud(conf, K, c2w, depths, pts)
    # frame 0's points (depth 2) lie in front of frame 1's wall (depth 4) and are less confident -> 0
    expected0 = np.zeros((8, 10), np.float32)
    expected0[3, 4] = 9.0
    np.testing.assert_array_equal(out[0], expected0)
    # frame 1's points are behind frame 0's surface, never in front: untouched
    np.testing.assert_array_equal(out[1], conf[1])


def test_tolerance_and_out_of_view():
    K, c2w, depths, pts = _setup()
    conf = np.stack([np.full((8, 10), 2.0), np.full((8, 10), 5.0)])
    # with equal depths (within tol) nothing is cleaned
    out = clean_pointcloud(conf, K, c2w, np.stack([depths[0], depths[0] * (1 + 5e-4)]), np.stack([pts[0], pts[0]]))
    np.testing.assert_array_equal(out, conf)
    # camera 1 moved far sideways: frame 0's points fall outside its image, nothing changes
    c2w2 = c2w.copy()
    c2w2[1, 0, 3] = 100.0
    np.testing.assert_array_equal(clean_pointcloud(conf, K, c2w2, depths, pts), conf)


def _reference(conf, K, c2w, depths, pts3d, tol=0.001, bad_conf=0.0):
    """The official loop, pair by pair and pixel by pixel (float64)."""
    res = conf.astype(np.float32).copy()
    n, h, w = res.shape
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            w2c = np.linalg.inv(c2w[j])
            for y in range(h):
                for x in range(w):
                    p = w2c[:3, :3] @ pts3d[i, y, x] + w2c[:3, 3]
                    if p[2] <= 0:
                        continue
                    q = K[j] @ p
                    u, v = np.round(q[0] / q[2]), np.round(q[1] / q[2])
                    if not (0 <= u < w and 0 <= v < h):
                        continue
                    u, v = int(u), int(v)
                    if p[2] < (1 - tol) * depths[j, v, u] and res[i, y, x] < res[j, v, u]:
                        res[i, y, x] = min(res[i, y, x], bad_conf)
    return res


def test_matches_the_pixel_loop_on_a_random_scene():
    # four cameras around a bumpy surface with random depths and confidences: many pixels are cleaned, and
    # frames cleaned earlier feed the later comparisons (the official order)
    rng = np.random.default_rng(0)
    n, h, w, f = 4, 9, 12, 11.0
    K = np.stack([np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])] * n)
    c2w = np.stack([np.eye(4)] * n)
    for k in range(n):
        a = 0.15 * (k - 1.5)
        c2w[k, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        c2w[k, :3, 3] = [0.3 * (k - 1.5), 0.05 * k, 0.0]
    depths = rng.uniform(2.0, 4.0, (n, h, w))
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    cams = np.stack([(u - w / 2) / f * depths, (v - h / 2) / f * depths, depths], -1)  # (n, h, w, 3)
    pts = np.einsum("nij,nhwj->nhwi", c2w[:, :3, :3], cams) + c2w[:, None, None, :3, 3]
    conf = rng.uniform(1.0, 5.0, (n, h, w)).astype(np.float32)
    out = clean_pointcloud(conf, K, c2w, depths, pts)
    ref = _reference(conf, K, c2w, depths, pts)
    np.testing.assert_array_equal(out, ref)
    assert 10 < int((out == 0).sum()) < out.size - 10  # a non-trivial case
