"""SAM2 image encoder (Hiera trunk + FPN neck) against the official frame-0 intermediates of fixtures/sam2/tiny.

Tolerance 1e-5 x max|ref| per array (the issue's): the float32 port differs from torch by reduction order
only; measured 4e-7 x max on this machine (AVX2), so the bound leaves a 25x margin for other CPUs' FMA/blocking.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from monst3r_jax.io.torch_pickle import load_torch_file
from monst3r_jax.sam2.image_encoder import ImageEncoder
from monst3r_jax.sam2.keys_encoder import encoder_spec
from monst3r_jax.sam2.load import state_dict_to_variables
from monst3r_jax.sam2.resize import interp_matrix, resize_bicubic, resize_bilinear
from monst3r_jax.sam2.yaml_config import sam2_config

TOL = 1e-5


@pytest.fixture(scope="module")
def tiny(request):
    from conftest import shared_path

    d = shared_path("fixtures", "sam2", "tiny")
    return d, dict(np.load(d / "io.npz"))


@pytest.fixture(scope="module")
def encoder(tiny):
    d, _ = tiny
    cfg = sam2_config("tiny")
    sd = load_torch_file(d / "checkpoint.pt")["model"]
    variables = state_dict_to_variables(sd, encoder_spec(cfg), str(d), prefix="image_encoder.")
    return ImageEncoder(cfg), {"params": variables["params"]["image_encoder"]}


def _close(got, ref_nchw, name):
    ref = np.asarray(ref_nchw).transpose(0, 2, 3, 1)
    assert got.shape == ref.shape, name
    err = float(np.abs(np.asarray(got) - ref).max())
    assert err <= TOL * np.abs(ref).max(), f"{name}: max err {err:.3g} vs max|ref| {np.abs(ref).max():.3g}"


def test_trunk_and_neck_match_official(tiny, encoder):
    _, io = tiny
    model, v = encoder
    x = jnp.asarray(io["f0_trunk_input"]).transpose(0, 2, 3, 1)

    @jax.jit
    def run(v, x):  # one compile: trunk levels, all neck levels, and forward_image's dict
        return (model.apply(v, x, method=model.trunk_features), model.apply(v, x, method=model.neck_features),
                model.apply(v, x))

    trunk, (feats, pos), out = run(v, x)
    for i, t in enumerate(trunk):
        _close(t, io[f"f0_trunk_stage{i}"], f"trunk stage {i}")
    for i in range(4):
        _close(feats[i], io[f"f0_neck_fpn{i}"], f"fpn {i}")
        _close(pos[i], io[f"f0_neck_pos{i}"], f"pos {i}")
    # forward_image's levels: scalp=1 drops the stride-32 one
    assert len(out["backbone_fpn"]) == len(out["vision_pos_enc"]) == 3
    for i in range(3):
        _close(out["backbone_fpn"][i], io[f"f0_neck_fpn{i}"], f"backbone_fpn {i}")
    np.testing.assert_array_equal(out["vision_features"], out["backbone_fpn"][-1])


def test_frame_preprocessing_is_torch_bicubic(tiny):
    """inference_state['images'] = bicubic (no antialias, no clamp) to 256², then ImageNet mean/std."""
    _, io = tiny
    x = jnp.asarray(io["clip_input_nchw"]).transpose(0, 2, 3, 1)
    y = (resize_bicubic(x, (256, 256)) - jnp.asarray([0.485, 0.456, 0.406])) / jnp.asarray([0.229, 0.224, 0.225])
    _close(y, io["sam2_images_normalized"], "normalised frames")


def test_video_logits_are_torch_bilinear(tiny):
    """propagate_in_video yields bilinear(align_corners=False) upsamples of the stored low-res logits."""
    _, io = tiny
    low = jnp.asarray(io["pass0_oddprompt_lowres_logits"])
    got = resize_bilinear(low, (64, 96), axes=(1, 2))
    ref = io["pass0_oddprompt_video_logits"]
    assert float(np.abs(np.asarray(got) - ref).max()) <= TOL * np.abs(ref).max()


def test_interp_matrices_analytic():
    # every mode keeps constants and is the identity at scale 1
    for mode in ("bicubic", "bilinear", "bilinear_aa"):
        for n_in, n_out in ((7, 64), (64, 7), (5, 5), (96, 256)):
            np.testing.assert_allclose(interp_matrix(n_in, n_out, mode).sum(1), 1.0, atol=1e-12)
        np.testing.assert_allclose(interp_matrix(6, 6, mode), np.eye(6), atol=1e-15)
    # antialiased 2x reduction is PIL's triangle: taps (1, 3, 3, 1) / 8, renormalised at the border
    m = interp_matrix(8, 4, "bilinear_aa")
    np.testing.assert_allclose(m[1, 1:5], [0.125, 0.375, 0.375, 0.125])
    np.testing.assert_allclose(m[0, :3], np.array([3, 3, 1]) / 7)
    # bicubic 2x upsample, output 5: source 2.25, taps 1..4 = Keys A=-0.75 at distances 1.25, .25, .75, 1.75
    b = interp_matrix(8, 16, "bicubic")
    np.testing.assert_allclose(b[5, 1:5], [-0.10546875, 0.87890625, 0.26171875, -0.03515625])


def test_hiera_large_encoder_keys_and_shapes(shared):
    """The hiera-large ImageEncoder (abstract init) has exactly the released image_encoder.* keys and shapes."""
    ref = json.loads(shared("fixtures", "sam2", "sam2.1_hiera_large_params.json").read_text())
    want = {k["key"]: tuple(k["shape"]) for k in ref["keys"] if k["key"].startswith("image_encoder.")}
    cfg = sam2_config("sam2.1_hiera_l")
    spec = encoder_spec(cfg)
    assert {k: v[0] for k, v in spec.items()} == want
    model = ImageEncoder(cfg)
    abstract = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), jnp.zeros((1, 1024, 1024, 3))))
    flat = {("params", "image_encoder") + tuple(k.key for k in p[1:]): a.shape
            for p, a in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    from monst3r_jax.sam2.keys_encoder import to_flax

    assert flat == {path: to_flax(kind, np.zeros(shape, np.float32)).shape for shape, kind, path in spec.values()}
    assert sum(int(np.prod(s)) for s in want.values()) == ref["parameters_by_top_module"]["image_encoder"]
    out = jax.eval_shape(model.apply, abstract, jax.ShapeDtypeStruct((1, 1024, 1024, 3), jnp.float32))
    assert [a.shape for a in out["backbone_fpn"]] == [(1, 256, 256, 256), (1, 128, 128, 256), (1, 64, 64, 256)]
