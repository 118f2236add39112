"""pairwise_inference == model.apply on each pair (both paths: encode once per frame, per-pair joint
forward); padding, pair order and frame orientation groups do not matter."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from model_testlib import config_from_meta, io, meta, params

from monst3r_jax.inference import _symmetric_order, pairwise_inference
from monst3r_jax.model.croco import AsymmetricCroCo3DStereo

VARIANT = "tiny_dpt"


@pytest.fixture(scope="module")
def setup():
    cfg = config_from_meta(VARIANT)
    model = AsymmetricCroCo3DStereo(cfg)
    z = io(VARIANT)
    imgs = np.concatenate([z["sym2/view1/img"][[0, 1]], z["sym2/view1/img"][[2]]]).transpose(0, 2, 3, 1)
    one = jax.jit(lambda p, a, b, s: model.apply({"params": p}, a, b, s, s))
    ts = np.array([[64, 96]], np.int32)
    ref = {}
    for i in range(3):
        for j in range(3):
            if i != j:
                p1, p2 = one(params(VARIANT), imgs[i:i + 1], imgs[j:j + 1], ts)
                ref[i, j] = (p1["pts3d"][0], p1["conf"][0], p2["pts3d_in_other_view"][0], p2["conf"][0])
    return model, imgs, ref


def _check(out, pairs, ref):
    assert out["pts1"].shape == (len(pairs), 64, 96, 3) and out["conf2"].shape == (len(pairs), 64, 96)
    for e, (i, j) in enumerate(pairs):
        for k, name in enumerate(("pts1", "conf1", "pts2", "conf2")):
            r = np.asarray(ref[i, j][k])
            # batch size changes XLA's matmul blocking: float32 reassociation only (~1e-6 of max)
            assert np.abs(out[name][e] - r).max() <= 5e-6 * np.abs(r).max(), (e, name)


@pytest.mark.parametrize("encode_once", [True, False])
@pytest.mark.parametrize("symmetrize", [None, False])
def test_pairwise_all_pairs_symmetrized(setup, encode_once, symmetrize):
    model, imgs, ref = setup
    # make_pairs order: edges then their reverses; 6 pairs in batches of 4 -> one padded batch
    # (encode once: 3 frames in one encoder batch of 3, then 6 pairs in decoder batches of 4)
    pairs = np.array([(0, 1), (0, 2), (1, 2), (1, 0), (2, 0), (2, 1)])
    assert _symmetric_order(pairs) is not None
    out = pairwise_inference(model, params(VARIANT), imgs, pairs, batch_size=4, progress=False,
                             symmetrize=symmetrize, encode_once=encode_once)
    _check(out, pairs, ref)


@pytest.mark.parametrize("encode_once", [True, False])
def test_pairwise_asymmetric_list_with_padding(setup, encode_once):
    model, imgs, ref = setup
    pairs = np.array([(2, 0), (0, 1), (1, 2)])  # no reverses: plain path, batch 2 -> last padded
    assert _symmetric_order(pairs) is None
    out = pairwise_inference(model, params(VARIANT), imgs, pairs, batch_size=2, progress=False,
                             encode_once=encode_once)
    _check(out, pairs, ref)


@pytest.mark.parametrize("encode_once", [True, False])
def test_pairwise_mixed_orientation_frames(encode_once):
    """ManyAR + landscape_only: landscape and (transposed) portrait frames in one graph.

    Frames [L0, P0, L1]: pairs fall in 4 (true_shape1, true_shape2) groups, each batch uniform.
    (L0, P0) / (P0, L0) are the fixture's `mixed` case: official outputs within 1e-5 x max|out|;
    every pair against the jitted joint forward on that pair (float32 reassociation, 5e-6 x max).
    """
    v = "tiny_dpt_manyar"
    model = AsymmetricCroCo3DStereo(config_from_meta(v))
    z, m = io(v), meta(v)
    imgs = np.stack([z["mixed/view1/img"][0], z["mixed/view1/img"][1], z["sym2/view1/img"][1]]).transpose(0, 2, 3, 1)
    ts = np.array([[64, 96], [96, 64], [64, 96]], np.int32)
    assert (z["mixed/view1/true_shape"] == ts[:2]).all()
    pairs = np.array([(0, 1), (1, 0), (0, 2), (2, 0), (1, 2), (2, 1)])
    out = pairwise_inference(model, params(v), imgs, pairs, batch_size=2, progress=False,
                             encode_once=encode_once, true_shape=ts)
    fx = {"pts1": "pred1/pts3d", "conf1": "pred1/conf", "pts2": "pred2/pts3d_in_other_view", "conf2": "pred2/conf"}
    for name, key in fx.items():
        err = np.abs(out[name][:2] - z[f"mixed/{key}"]).max() / m["output_max_abs"][f"mixed/{key}"]
        assert err <= 1e-5, (name, err)
    one = jax.jit(lambda p, a, b, s1, s2: model.apply({"params": p}, a, b, s1, s2))
    for e, (i, j) in enumerate(pairs):
        p1, p2 = one(params(v), imgs[i:i + 1], imgs[j:j + 1], ts[i:i + 1], ts[j:j + 1])
        for name, r in zip(("pts1", "conf1", "pts2", "conf2"),
                           (p1["pts3d"], p1["conf"], p2["pts3d_in_other_view"], p2["conf"]), strict=True):
            r = np.asarray(r)[0]
            assert np.abs(out[name][e] - r).max() <= 5e-6 * np.abs(r).max(), (e, name)


def test_pairwise_bad_input(setup):
    model, imgs, _ = setup
    with pytest.raises(ValueError, match=r"indices must be integers in \[0, 3\)"):
        pairwise_inference(model, params(VARIANT), imgs, np.array([(0, 3)]), progress=False)
    with pytest.raises(ValueError, match="images: expected"):
        pairwise_inference(model, params(VARIANT), imgs[0], np.array([(0, 1)]), progress=False)
    for eo in (True, False):
        with pytest.raises(ValueError, match="reverse"):
            pairwise_inference(model, params(VARIANT), imgs, np.array([(0, 1)]), symmetrize=True, progress=False,
                               encode_once=eo)
    with pytest.raises(ValueError, match=r"true_shape\[1\] = \[32, 96\]"):
        pairwise_inference(model, params(VARIANT), imgs, np.array([(0, 1)]), progress=False,
                           true_shape=np.array([[64, 96], [32, 96], [64, 96]]))
    with pytest.raises(ValueError, match="landscape_only=True"):  # tiny_dpt: landscape_only=False
        pairwise_inference(model, params(VARIANT), imgs, np.array([(0, 1)]), progress=False,
                           true_shape=np.array([[64, 96], [96, 64], [64, 96]]))
