"""The bfloat16 image encoder (cfg.dtype="bfloat16": params float32, the Hiera trunk and FPN neck computing
in bf16, the heads in float32 on the features cast back) against the float32 official outputs of the tiny
fixture.

Tolerance: bf16 keeps 8 significant bits (unit roundoff u = 2^-8 = 3.9e-3). Measured on the fixture, the
tracked frames' logits of both passes move by <= 1.7e-2 x max|logit| (~4 u), pointers by 1.1e-3 x max|ptr|;
we allow 5e-2 (~13 u, 3x the measured). The float32 path is 4e-6, so the bf16 error must also exceed 1e-4:
the option is really on. The masks agree wherever |official logit| > 1e-2 x its max (measured: the signs
differ only below 2.5e-3 x max).
"""

import numpy as np
import pytest
from conftest import shared_path

TOL_BF16 = 5e-2
PASSES = ("pass0_oddprompt", "pass1_evenprompt")


@pytest.fixture(scope="module")
def bf16_passes():
    from monst3r_jax.sam2.load import load_sam2
    from monst3r_jax.sam2.predictor import two_pass_outputs

    tiny = shared_path("fixtures", "sam2", "tiny")
    io = dict(np.load(tiny / "io.npz"))
    model, variables = load_sam2(tiny / "checkpoint.pt", "tiny", dtype="bfloat16")
    assert model.cfg.dtype == "bfloat16"
    return io, two_pass_outputs(model, variables, io["imgs_hwc"], io["prompt_masks"])


@pytest.mark.parametrize("p", [0, 1])
def test_bf16_encoder_logits_close_to_float32(bf16_passes, p):
    io, out = bf16_passes
    tracked = ~out[p]["prompted"]
    for ours, theirs in (("video", "video_logits"), ("low", "lowres_logits"), ("ptr", "obj_ptr")):
        got = np.asarray(out[p][ours][tracked], np.float64)
        ref = np.asarray(io[f"{PASSES[p]}_{theirs}"][tracked], np.float64)
        assert out[p][ours].dtype == np.float32
        err, scale = np.abs(got - ref).max(), np.abs(ref).max()
        assert 1e-4 * scale < err <= TOL_BF16 * scale, (ours, err, scale)
    ref = io[f"{PASSES[p]}_video_logits"][tracked]
    sure = np.abs(ref) > 1e-2 * np.abs(ref).max()
    assert sure.mean() > 0.8
    np.testing.assert_array_equal(out[p]["video"][tracked][sure] > 0, ref[sure] > 0)
