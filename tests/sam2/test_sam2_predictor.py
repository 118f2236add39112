"""The video predictor and MonST3R's two-pass refinement on the tiny SAM2.1 fixture (official code run by
MonST3R's `refine_motion_mask_w_sam2` on CPU, fp32): frame preprocessing, per-frame logits (video and low
resolution), object pointers and object scores of both passes, the final masks; plus the frame plan and the
input checks.

Tolerance 1e-4 x max|reference| per array (the fixture's contract): six frames of float32 recurrence through
memory attention and the memory encoder measured <= 4e-6 relative here (the +-10 prompted frames carry
torch's float32 bilinear weights); a wrong memory slot, temporal row or pointer position moves the tracked
logits by > 1e-2 of their size. The tracked frames alone (|logit| ~ 0.1) are held to the same bound
relative to their own maximum.
"""

import json

import numpy as np
import pytest
from conftest import shared_path
from sam2_video_common import jit_apply

TOL = 1e-4
PASSES = ("pass0_oddprompt", "pass1_evenprompt")
FIELDS = (("video", "video_logits"), ("low", "lowres_logits"), ("ptr", "obj_ptr"), ("score", "obj_score_logits"))


def _close(got, ref, tol=TOL):
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    assert got.shape == ref.shape, (got.shape, ref.shape)
    err, scale = np.max(np.abs(got - ref)), np.max(np.abs(ref))
    assert err <= tol * scale, f"max err {err:.3e} > {tol} x {scale:.3e}"


@pytest.fixture(scope="module")
def tiny():
    from sam2_video_common import tiny_model

    return tiny_model(shared_path("fixtures", "sam2", "tiny"))


@pytest.fixture(scope="module")
def passes(tiny):
    from monst3r_jax.sam2.predictor import two_pass_outputs

    model, variables, io = tiny
    return two_pass_outputs(model, variables, io["imgs_hwc"], io["prompt_masks"])


def test_frame_preprocessing(tiny):
    from monst3r_jax.sam2.predictor import preprocess_frame

    model, _, io = tiny
    x = np.concatenate([np.asarray(preprocess_frame(im, model.cfg.image_size)) for im in io["imgs_hwc"]])
    _close(x, np.transpose(io["sam2_images_normalized"], (0, 2, 3, 1)), 1e-5)


@pytest.mark.parametrize("p", [0, 1])
def test_both_passes_match(tiny, passes, p):
    _, _, io = tiny
    out, name = passes[p], PASSES[p]
    for ours, theirs in FIELDS:
        _close(out[ours], io[f"{name}_{theirs}"])
    tracked = ~out["prompted"]
    _close(out["video"][tracked], io[f"{name}_video_logits"][tracked])
    prompted = io[f"{name}_add_mask_frames"]
    assert np.array_equal(np.flatnonzero(out["prompted"]), prompted)
    _close(out["video"][prompted], io[f"{name}_add_mask_video_logits"])


def test_refine_dynamic_masks(tiny, passes):
    from monst3r_jax.sam2.refine import refine_dynamic_masks

    model, variables, io = tiny
    r = refine_dynamic_masks(model, variables, io["imgs_hwc"], io["prompt_masks"])
    assert r["logits"].dtype == np.float32 and r["sam2_masks"].dtype == bool
    kept = np.where((np.arange(6) % 2 == 0)[:, None, None], passes[0]["video"], passes[1]["video"])
    np.testing.assert_array_equal(r["logits"], kept)
    ref = np.where((np.arange(6) % 2 == 0)[:, None, None], io["pass0_oddprompt_video_logits"],
                   io["pass1_evenprompt_video_logits"])
    sure = np.abs(ref) > TOL * np.abs(ref).max()
    assert sure.mean() > 0.9
    np.testing.assert_array_equal(r["sam2_masks"][sure], io["sam2_dynamic_masks"][sure])
    np.testing.assert_array_equal(r["refined_masks"][sure], io["refined_dynamic_masks"][sure])
    np.testing.assert_array_equal(r["refined_masks"], io["prompt_masks"] | r["sam2_masks"])
    from monst3r_jax.sam2.predictor import prompt_frame, track_step

    assert track_step._cache_size() == 1 and prompt_frame._cache_size() == 1  # one compile serves both passes


def test_disk_feature_store_is_bit_identical(tiny, passes, tmp_path):
    """Features spilled to disk and read back give exactly the in-memory results (same bits, same compiled
    steps), while the pass runs the file exists, and afterwards its directory is gone."""
    from monst3r_jax.sam2.predictor import two_pass_outputs
    from monst3r_jax.sam2.refine import refine_dynamic_masks

    model, variables, io = tiny
    disk = two_pass_outputs(model, variables, io["imgs_hwc"], io["prompt_masks"], feature_store="disk",
                            feature_dir=tmp_path)
    for p in (0, 1):
        for k in ("video", "low", "ptr", "score"):
            np.testing.assert_array_equal(disk[p][k], passes[p][k])
    assert list(tmp_path.iterdir()) == []
    r = refine_dynamic_masks(model, variables, io["imgs_hwc"], io["prompt_masks"], feature_store="disk",
                             feature_dir=tmp_path)
    kept = np.where((np.arange(6) % 2 == 0)[:, None, None], passes[0]["video"], passes[1]["video"])
    np.testing.assert_array_equal(r["logits"], kept)
    assert list(tmp_path.iterdir()) == []


def test_disk_feature_store_cleans_up_on_error(tiny, tmp_path):
    from monst3r_jax.sam2.predictor import run_passes

    model, variables, io = tiny
    seen = []

    def emit(p, t, o, tracked):
        if tracked:
            seen.extend(f.stat().st_size for f in tmp_path.glob("sam2-features-*/features.bin"))
            raise RuntimeError("stop at the first tracked frame")

    with pytest.raises(RuntimeError, match="stop at"):
        run_passes(model, variables, io["imgs_hwc"], io["prompt_masks"], emit, "disk", tmp_path)
    c = model.cfg.hidden_dim
    h = model.cfg.image_size // 16
    assert seen == [6 * 4 * (h * h * c + 16 * h * h * c // 8 + 4 * h * h * c // 4)]  # 6 frames: pix, s0, s1
    assert list(tmp_path.iterdir()) == []


def test_frame_plan_odd_even():
    from monst3r_jax.sam2.predictor import bank_sizes, frame_plan
    from monst3r_jax.sam2.yaml_config import sam2_config

    n = 20
    prompted = [np.arange(n) % 2 == 1, np.arange(n) % 2 == 0]
    sizes = bank_sizes(sam2_config("tiny"), n, prompted)
    assert sizes == (10, 3, 6, 15)  # 10 cond frames, only t-2, t-4, t-6 are tracked memories, rings 6 / 15
    cond = list(range(1, n, 2))
    plan = frame_plan(8, prompted[0], cond, sizes)
    assert list(plan.mem_slot) == [6 % 6, 4 % 6, 2 % 6] and list(plan.mem_row) == [1, 3, 5]
    assert plan.mem_valid.all()
    assert list(plan.cond_ptr_valid) == [f <= 8 for f in cond]
    np.testing.assert_allclose(plan.cond_ptr_pos[:4], [(8 - f) / 15 for f in (1, 3, 5, 7)])
    frames = [8 - ((8 - s - 1) % 15 + 1) for s in range(15)]  # frame held by each pointer slot
    assert list(plan.ring_ptr_valid) == [f >= 0 and f % 2 == 0 for f in frames]
    first = frame_plan(0, prompted[0], cond, sizes)
    assert not first.mem_valid.any() and not first.ring_ptr_valid.any() and not first.cond_ptr_valid.any()


def test_bad_inputs_are_refused(tiny):
    from monst3r_jax.sam2.refine import refine_dynamic_masks

    model, variables, io = tiny
    im, m = io["imgs_hwc"], io["prompt_masks"]
    with pytest.raises(ValueError, match="masks .* must be"):
        refine_dynamic_masks(model, variables, im, m[:, :-1])
    with pytest.raises(ValueError, match="must be bool"):
        refine_dynamic_masks(model, variables, im, m.astype(np.uint8))
    with pytest.raises(ValueError, match="at least 2 frames"):
        refine_dynamic_masks(model, variables, im[:1], m[:1])
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\)"):
        refine_dynamic_masks(model, variables, im[..., 0], m)


def test_video_spec_matches_hiera_large_keys():
    from monst3r_jax.sam2.keys_video import video_spec
    from monst3r_jax.sam2.yaml_config import sam2_config

    js = json.loads(shared_path("fixtures", "sam2", "sam2.1_hiera_large_params.json").read_text())
    ref = {e["key"]: tuple(e["shape"]) for e in js["keys"] if not e["key"].startswith("image_encoder.")}
    spec = video_spec(sam2_config("sam2.1_hiera_l"))
    assert {k: v[0] for k, v in spec.items()} == ref


def test_empty_prompt_is_an_absent_object(tiny):
    """An all-False prompt: logits -10 everywhere, score -10, pointer = no_obj_ptr, and the memory carries
    no_obj_embed_spatial (SAM2Base._use_mask_as_output / _encode_new_memory)."""
    import jax.numpy as jnp

    from monst3r_jax.sam2.predictor import frame_features, prompt_frame

    model, variables, io = tiny
    feats = frame_features(model, variables, io["imgs_hwc"][0])
    empty = prompt_frame(model, variables, feats, np.zeros(io["prompt_masks"].shape[1:], bool))
    full = prompt_frame(model, variables, feats, np.ones(io["prompt_masks"].shape[1:], bool))
    np.testing.assert_allclose(empty["low"], -10.0, atol=1e-5)
    np.testing.assert_allclose(empty["video"], -10.0, atol=1e-5)
    assert float(empty["score"][0]) == -10.0 and float(full["score"][0]) == 10.0
    np.testing.assert_array_equal(empty["ptr"], np.asarray(variables["params"]["no_obj_ptr"])[0])
    # the same mask with the score forced positive differs from it by exactly no_obj_embed_spatial
    mem_obj, _ = jit_apply(model, variables, lambda m, *a: m.encode_memory(*a, True), feats["pix_feat"],
                           jnp.asarray(empty["low"])[None], jnp.ones((1, 1)))
    diff = np.asarray(empty["mem"]) - np.asarray(mem_obj).reshape(empty["mem"].shape)
    np.testing.assert_allclose(diff, np.broadcast_to(variables["params"]["no_obj_embed_spatial"], diff.shape),
                               atol=1e-6)


def test_unsupported_options_are_refused():
    from monst3r_jax.sam2.model import check_supported
    from monst3r_jax.sam2.yaml_config import sam2_config

    cfg = sam2_config("tiny")
    check_supported(cfg)
    check_supported(sam2_config("sam2.1_hiera_l"))
    with pytest.raises(ValueError, match="max_cond_frames_in_attn=2 is not supported"):
        check_supported(cfg.replace(max_cond_frames_in_attn=2))
