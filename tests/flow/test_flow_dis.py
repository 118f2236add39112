"""DIS flow backend and OccMask validity against the bench pair (2, 5) of room_orbit."""

import cv2
import numpy as np
import pytest
from conftest import shared_path

from monst3r_jax.flow import CallableFlow, DISFlow, FlowBackend, occlusion_valid_mask


@pytest.fixture(scope="module")
def fx():
    return np.load(shared_path("bench", "functions.npz"))


def _frames():
    d = shared_path("bench", "scenes", "room_orbit", "rgb")
    return np.stack([cv2.cvtColor(cv2.imread(str(d / f"{k:03d}.png")), cv2.COLOR_BGR2RGB) for k in (2, 5)])


def test_dis_matches_bench_flows_exactly(fx):
    backend = DISFlow(progress=False)
    assert isinstance(backend, FlowBackend)
    fij, fji = backend(_frames(), np.array([[0, 1]]))
    # float16 storage (the rounded values exactly, half the memory)
    assert fij.shape == (1, 2, 144, 256) and fij.dtype == np.float16
    # same cv2, deterministic DIS, float16 rounding -> bit-exact
    np.testing.assert_array_equal(fij.astype(np.float32), fx["pv_flow_ij"])
    np.testing.assert_array_equal(fji.astype(np.float32), fx["pv_flow_ji"])
    f32 = DISFlow(progress=False, float16=False)(_frames(), np.array([[0, 1]]))[0]
    assert f32.dtype == np.float32
    np.testing.assert_array_equal(f32.astype(np.float16), fij)


def test_dis_symmetric_edges_each_flow_once():
    # symmetrised edges (e + E/2 = reverse of e) and a repeated edge: each directed flow is computed once and
    # copied; every output row must equal its own pair's DIS flow
    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.integers(0, 255, size=(40, 56), dtype=np.uint8), (7, 7), 2)
    imgs = np.stack([np.stack([np.roll(base, (k, 2 * k), axis=(0, 1))] * 3, -1) for k in range(3)])
    edges = np.array([[0, 1], [1, 2], [0, 2], [1, 0], [2, 1], [2, 0], [0, 1]])
    calls = []

    class Counting(DISFlow):
        def _dis(self):
            d = super()._dis()
            calls.append(1)
            return d

    fij, fji = Counting(progress=False, num_workers=1)(imgs, edges)
    assert len(calls) == 6  # 6 distinct directed pairs among 14 outputs
    grey = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in imgs]
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    for e, (i, j) in enumerate(edges):
        want_ij = np.moveaxis(dis.calc(grey[i], grey[j], None), -1, 0).astype(np.float16)
        want_ji = np.moveaxis(dis.calc(grey[j], grey[i], None), -1, 0).astype(np.float16)
        np.testing.assert_array_equal(fij[e], want_ij)
        np.testing.assert_array_equal(fji[e], want_ji)
    assert fij.ctypes.data % 64 == 0  # XLA:CPU can alias it (utils.aligned_empty)


def test_occlusion_mask_matches_official(fx):
    v = np.asarray(occlusion_valid_mask(fx["pv_flow_ij"], fx["pv_flow_ji"], th=3.0))
    assert v.shape == fx["pv_flow_valid_i"].shape
    np.testing.assert_array_equal(v, fx["pv_flow_valid_i"])
    # zero flows are consistent everywhere, a flow pointing outside is invalid
    z = np.zeros((1, 2, 4, 5), np.float32)
    assert np.asarray(occlusion_valid_mask(z, z)).all()
    z2 = z.copy()
    z2[0, 0] = 10.0
    assert not np.asarray(occlusion_valid_mask(z2, -z2)).any()


def test_callable_backend_layout():
    imgs = np.random.default_rng(0).integers(0, 255, size=(3, 4, 6, 3), dtype=np.uint8)

    def fake(a, b):  # (H, W, 2): dx = mean(b) - mean(a), dy = 1
        f = np.zeros(a.shape[:2] + (2,), np.float32)
        f[..., 0] = b.mean() - a.mean()
        f[..., 1] = 1.0
        return f

    fij, fji = CallableFlow(fake)(imgs, np.array([[0, 2], [1, 2]]))
    np.testing.assert_allclose(fij[1, 0], imgs[2].mean() - imgs[1].mean(), rtol=1e-6)
    np.testing.assert_allclose(fji[1, 0], imgs[1].mean() - imgs[2].mean(), rtol=1e-6)
    np.testing.assert_array_equal(fij[:, 1], 1.0)


def test_input_errors():
    with pytest.raises(ValueError, match="uint8"):
        DISFlow(progress=False)(np.zeros((2, 4, 4, 3), np.float32), np.array([[0, 1]]))
    with pytest.raises(ValueError, match="edge indices"):
        DISFlow(progress=False)(np.zeros((2, 4, 4, 3), np.uint8), np.array([[0, 2]]))
    with pytest.raises(ValueError, match="preset"):
        DISFlow(preset="slow")
