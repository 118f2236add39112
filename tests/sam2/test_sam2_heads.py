"""Frame-0 intermediates of the tiny SAM2.1 fixture (official code, CPU fp32) through our heads: prompt
encoder, mask decoder (+ conv_s0/conv_s1), memory attention and memory encoder, each fed the stored inputs.

Each head runs as one jitted program (as the predictor runs it). Tolerance 1e-5 x max|reference| per array:
float32 reorderings of these short chains (LayerNorms, softmaxes over <= 768 keys, a 2048-wide MLP) move values
by ~1e-7 relative; a wrong layout, pairing or constant moves them by > 1e-2.
"""

import numpy as np
import pytest
from conftest import shared_path
from sam2_video_common import jit_apply

TOL = 1e-5


def _close(got, ref, tol=TOL):
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    assert got.shape == ref.shape, (got.shape, ref.shape)
    err = np.max(np.abs(got - ref))
    scale = np.max(np.abs(ref))
    assert err <= tol * scale, f"max err {err:.3e} > {tol} x {scale:.3e}"


def _nhwc(x):
    return np.transpose(np.asarray(x), (0, 2, 3, 1))


@pytest.fixture(scope="module")
def tiny():
    from sam2_video_common import tiny_model

    return tiny_model(shared_path("fixtures", "sam2", "tiny"))


def test_prompt_encoder_no_prompt_embeddings(tiny):
    model, variables, io = tiny
    pe = lambda m: (m.sam_prompt_encoder.sparse_no_points(1), m.sam_prompt_encoder.dense_no_mask(1, 16, 16),  # noqa: E731
                    m.sam_prompt_encoder.dense_pe(16, 16))
    sparse, dense, image_pe = jit_apply(model, variables, pe)
    _close(sparse, io["f0_maskdec_sparse_prompt_embeddings"])
    _close(dense, _nhwc(io["f0_maskdec_dense_prompt_embeddings"]))
    _close(image_pe, _nhwc(io["f0_maskdec_image_pe"])[0])


def test_mask_decoder_and_high_res_path(tiny):
    model, variables, io = tiny
    s0, s1 = jit_apply(model, variables, lambda m, a, b: m.sam_mask_decoder.project_high_res(a, b),
                       _nhwc(io["f0_neck_fpn0"]), _nhwc(io["f0_neck_fpn1"]))
    _close(s0, _nhwc(io["f0_maskdec_high_res_feat_s0"]))
    _close(s1, _nhwc(io["f0_maskdec_high_res_feat_s1"]))
    assert bool(io["f0_maskdec_multimask_output"])
    args = (_nhwc(io["f0_maskdec_image_embeddings"]), _nhwc(io["f0_maskdec_image_pe"])[0],
            io["f0_maskdec_sparse_prompt_embeddings"], _nhwc(io["f0_maskdec_dense_prompt_embeddings"]),
            (_nhwc(io["f0_maskdec_high_res_feat_s0"]), _nhwc(io["f0_maskdec_high_res_feat_s1"])))
    masks, iou, tokens, score = jit_apply(model, variables,
                                          lambda m, *a: m.sam_mask_decoder(*a, multimask_output=True), *args)
    _close(masks, io["f0_maskdec_masks"])
    _close(iou, io["f0_maskdec_iou_pred"])
    _close(tokens, io["f0_maskdec_sam_tokens_out"])
    _close(score, io["f0_maskdec_object_score_logits"])


def test_memory_attention_frame0(tiny):
    model, variables, io = tiny
    seq = lambda k: np.transpose(io[k], (1, 0, 2))  # noqa: E731  (L, B, C) -> (B, L, C)
    assert int(io["f0_memattn_num_obj_ptr_tokens"]) == 0
    out = jit_apply(model, variables, lambda m, *a: m.memory_attention(*a, (16, 16), 0), seq("f0_memattn_curr"),
                    seq("f0_memattn_curr_pos"), seq("f0_memattn_memory"), seq("f0_memattn_memory_pos"))
    _close(out, seq("f0_memattn_out"))


def test_memory_encoder_first_call(tiny):
    model, variables, io = tiny
    feats, pos = jit_apply(model, variables, lambda m, a, b: m.memory_encoder(a, b),
                           _nhwc(io["memenc_first_pix_feat"]), _nhwc(io["memenc_first_masks_in"]))
    _close(feats, _nhwc(io["memenc_first_features"]))
    _close(pos, _nhwc(io["memenc_first_pos"])[0])


def test_chunked_attention_equals_one_block(monkeypatch):
    """Long memory banks are attended in query chunks: same numbers as one block, masked keys ignored."""
    import jax
    import jax.numpy as jnp

    from monst3r_jax.sam2 import layers

    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    q = jax.random.normal(k1, (1, 2, 12, 8))
    k = jax.random.normal(k2, (1, 2, 10, 8))
    v = jax.random.normal(k3, (1, 2, 10, 5))  # values narrower than the heads, as the raw-value path has
    mask = jnp.arange(10) < 7
    whole = layers.attend(q, k, v, mask)
    np.testing.assert_allclose(whole, layers.attend(q, k[:, :, :7], v[:, :, :7]), rtol=1e-6, atol=1e-6)
    monkeypatch.setattr(layers, "_MAX_SCORES", 2 * 10 * 4)  # 3 chunks of 4 queries (2 heads, 10 keys)
    np.testing.assert_allclose(layers.attend(q, k, v, mask), whole, rtol=1e-6, atol=1e-6)
