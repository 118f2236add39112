"""Parameter decoding vs the official derived tensors of the objective fixture, helpers, freezing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_path

from monst3r_jax.align.hold import Hold
from monst3r_jax.align.params import (
    AlignParams,
    cam_to_world,
    encode_params,
    encode_rigid,
    focal_values,
    from_official,
    intrinsics,
    pair_transforms,
    pw_scales,
    rigid_from_params,
    set_frames,
    signed_expm1_parity,
)

HW = (144, 256)


def _state(fx, name):
    return from_official({k: fx[f"{name}_{k}"] for k in ("im_depthmaps", "im_poses", "im_focals", "pw_poses")},
                         HW)


@pytest.fixture(scope="module")
def fx():
    return dict(np.load(shared_path("bench", "fixtures", "objective_fixture.npz")))


@pytest.mark.parametrize("name", ["state0", "state50"])
def test_decoding_matches_official(fx, name):
    p = _state(fx, name)
    np.testing.assert_allclose(cam_to_world(p), fx[f"{name}_c2w"], atol=2e-6)
    np.testing.assert_allclose(focal_values(p), fx[f"{name}_focals"], rtol=1e-6)
    np.testing.assert_allclose(intrinsics(p), fx[f"{name}_K"], rtol=1e-6)
    np.testing.assert_allclose(pw_scales(p), fx[f"{name}_pw_scale"], rtol=2e-6)
    np.testing.assert_allclose(pair_transforms(p), fx[f"{name}_pw_poses_scaled"], atol=3e-6)
    s = np.asarray(pw_scales(p), np.float64)
    assert abs(np.exp(np.mean(np.log(s))) - 0.5) < 1e-6  # geometric mean of the pair scales


def test_get_poses_helper_and_signed_expm1(fx):
    f = np.load(shared_path("bench", "functions.npz"))
    np.testing.assert_allclose(rigid_from_params(jnp.asarray(f["getposes_in"][:, :7])), f["getposes_out"],
                               atol=1e-6)
    np.testing.assert_allclose(signed_expm1_parity(f["helpers_x"]), f["signed_expm1"], rtol=1e-6)
    # torch parity: zero slope at exactly 0 (the MST world camera's translation never moves)
    g = jax.grad(lambda x: jnp.sum(signed_expm1_parity(x)))(jnp.array([0.0, 0.5, -0.5]))
    np.testing.assert_allclose(g, [0.0, np.exp(0.5), np.exp(0.5)], rtol=1e-6)


def test_encode_round_trip(fx):
    p = _state(fx, "state50")
    c2w = cam_to_world(p)
    np.testing.assert_allclose(rigid_from_params(encode_rigid(c2w)), c2w, atol=2e-6)
    T = rigid_from_params(p.pw_poses[:, :7])
    s = jnp.exp(p.pw_poses[:, 7])
    q = encode_params(c2w, focal_values(p), jnp.exp(p.log_depth), (T[:, :3, :3], T[:, :3, 3] * s[:, None], s))
    np.testing.assert_allclose(pair_transforms(q), pair_transforms(p), atol=3e-6)
    np.testing.assert_allclose(q.log_depth, p.log_depth, atol=1e-6)
    np.testing.assert_allclose(q.focals, p.focals, rtol=1e-6)
    d = np.ones((8, *HW), np.float32)
    d[0, 0, 0], d[1, 0, 0] = np.nan, 0.0  # official init: NaN / -inf log-depth stored as 0
    assert float(jnp.abs(encode_params(c2w, 200.0, d, p.pw_poses).log_depth).max()) == 0.0
    with pytest.raises(ValueError, match=r"focals must have 1 or N=8 values, got 3"):
        encode_params(c2w, [1.0, 2.0, 3.0], d, p.pw_poses)


def test_hold_freeze_tree():
    m = Hold.frames(4, poses=[0, 2], focal=True, depths=np.array([True, False, False, True])).freeze_tree()
    assert np.asarray(m.poses)[:, 0].tolist() == [True, False, True, False]
    assert np.asarray(m.log_depth)[:, 0, 0].tolist() == [True, False, False, True]
    assert bool(m.focals[0]) and not bool(m.pw_poses[0, 0])
    assert Hold.frames(4).freeze_tree() is None
    with pytest.raises(ValueError, match=r"must be in 0..3"):
        Hold.frames(4, poses=[5])


def test_hold_gauge_rules():
    """The gauge frame is held only while no pose is; sigma_0 unless the common pair scale is an unknown
    (no normalisation and held depths or two held poses)."""
    p = AlignParams(jnp.zeros((6, 8)), jnp.zeros((4, 2, 3)), jnp.zeros((4, 7)).at[:, 4].set([3, 1, 0.5, 2]),
                    jnp.zeros((1,)))
    g = Hold.frames(4).with_gauge(p, norm_pw_scale=True)
    assert g.gauge_frame == 2 and g.pair_scale and g.pose_fixed.tolist() == [False, False, True, False]
    assert Hold.frames(4).with_gauge(p, False).pair_scale  # free global scale: held
    w = Hold.frames(4, frozen=[0], focal=True).with_gauge(p, False)  # window-wise: frozen frames, no normalisation
    assert w.gauge_frame is None and not w.pair_scale
    cam = w.camera_fixed(6)
    assert cam[:6].all() and not cam[6:24].any() and cam[24] and not cam[25:].any()
    assert Hold.frames(4, frozen=[0]).with_gauge(p, True).pair_scale
    assert not Hold.frames(4, poses=[0, 1]).with_gauge(p, False).pair_scale  # known poses fix the scale
    assert Hold.frames(4, poses=[0]).with_gauge(p, False).pair_scale


def test_set_frames(fx):
    p = _state(fx, "state50")
    ref = _state(fx, "state0")
    c2w0, f0 = cam_to_world(ref), focal_values(ref)
    q = set_frames(p, [2, 5], c2w=c2w0[jnp.array([2, 5])], focals=f0[:2], depth=jnp.exp(ref.log_depth[2:4]))
    np.testing.assert_allclose(cam_to_world(q)[jnp.array([2, 5])], c2w0[jnp.array([2, 5])], atol=2e-6)
    np.testing.assert_allclose(cam_to_world(q)[0], cam_to_world(p)[0])  # other frames untouched
    np.testing.assert_allclose(focal_values(q), f0, rtol=1e-6)  # shared focal -> their mean
    np.testing.assert_allclose(q.log_depth[jnp.array([2, 5])], ref.log_depth[2:4], atol=1e-6)
