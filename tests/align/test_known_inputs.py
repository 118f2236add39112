"""The inputs users have, through `global_align`: given dynamic masks reach the flow term; a known focal and
known poses are held exactly (LM and Adam); bad known values fail in one line."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from monst3r_jax.align.api import global_align
from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.params import FOCAL_BREAK, encode_rigid
from monst3r_jax.align.result import Preset

pytest.importorskip("lm_synth")
from lm_synth import problem  # noqa: E402

CFG = AlignConfig(niter=0, flow_loss_weight=0.01)  # niter 0: the flow term is on from the start


@pytest.fixture(scope="module")
def synth():
    """Exact predictions and flow, except a 20 px flow error on the right half of every frame (the half the
    user's masks call dynamic)."""
    pairs = problem()[0]
    w = pairs.hw[1]
    fij, fji = pairs.flow_ij.copy(), pairs.flow_ji.copy()
    fij[..., w // 2:] += 20.0  # (E, 2, H, W)
    fji[..., w // 2:] += 20.0
    return dataclasses.replace(pairs, flow_ij=fij, flow_ji=fji)


def test_user_masks_replace_the_computed_ones_and_reach_the_flow_term(synth):
    n, (h, w) = synth.n_frames, synth.hw
    right = np.zeros((n, h, w), bool)
    right[..., w // 2:] = True
    kw = dict(solver="lm", lm_iters=3, progress=False, clean=False)
    r0 = global_align(synth, CFG, dynamic_masks=np.zeros((n, h, w), bool), **kw)
    r1 = global_align(synth, CFG, dynamic_masks=right, **kw)
    # given masks are kept as they are (no mask update) and are what the objective used
    np.testing.assert_array_equal(r1.dynamic_masks, right)
    np.testing.assert_array_equal(r1.init_dynamic_masks, right)
    # the corrupted flow costs ~20 px per static pixel; masked out, only the exact half is left (>10x margin)
    assert r1.losses["flow_used"] < 0.1 * r0.losses["flow_used"], (r0.losses, r1.losses)


@pytest.mark.parametrize("solver", ["lm", "adam"])
def test_all_dynamic_user_masks_align_on_the_pointmaps(synth, solver):
    """Masks that call every pixel dynamic leave the flow term nothing: the solve runs on the pointmap terms and
    every output is finite (the official objective turns NaN here)."""
    n, (h, w) = synth.n_frames, synth.hw
    res = global_align(synth, CFG.replace(niter=3), dynamic_masks=np.ones((n, h, w), bool), solver=solver,
                       lm_iters=3, progress=False, clean=False)
    assert np.isfinite(res.losses["total"]) and res.losses["flow_used"] == 0.0, res.losses
    assert np.isfinite(res.c2w).all() and np.isfinite(res.depths).all() and np.isfinite(res.focals).all()


@pytest.fixture(scope="module")
def exact():
    return problem()


@pytest.mark.parametrize("solver", ["lm", "adam"])
def test_known_focal_and_poses_are_held_exactly(exact, solver):
    pairs, _, gt = exact
    n = pairs.n_frames
    f = 1.1 * gt["f"]  # a focal the predictions do not agree with: a free focal would move
    c2w = gt["c2w"].copy()
    c2w[:, :3, 3] *= 3.0  # metric poses at another scale than the network's
    cfg = AlignConfig(niter=4, flow_loss_weight=0.0)
    kw = dict(solver=solver, lm_iters=3, progress=False, clean=False, update_masks=False)
    res = global_align(pairs, cfg, known_focal=f, known_c2w=c2w, **kw)
    assert res.history.windows == [(0, 0, n)]  # the whole video is the plan of one window
    want_f = FOCAL_BREAK * jnp.log(jnp.mean(jnp.full((n,), f, jnp.float32), keepdims=True))
    want_p = encode_rigid(c2w)
    for sol in res.history.solutions:  # bitwise: the held coordinates never move
        np.testing.assert_array_equal(np.asarray(sol.params.focals), np.asarray(want_f))
        np.testing.assert_array_equal(np.asarray(sol.params.poses), np.asarray(want_p))
    # decoded: float32 encoding round trip only (quaternion + signed_log1p of t ~ 3 m: ~1e-6 relative)
    np.testing.assert_allclose(res.focals, f, rtol=2e-6)
    np.testing.assert_allclose(res.c2w, c2w, atol=1e-5)
    assert np.isfinite(res.losses["total"])


@pytest.mark.parametrize("solver", ["lm", "adam"])
def test_known_focal_and_poses_are_held_exactly_in_every_window(exact, solver):
    """Window-wise (4 frames, windows [0, 3) and [1, 4) with frames 1, 2 frozen in the second): the known values
    are the start and stay put in every window, beside the frozen frames' hold."""
    pairs, _, gt = exact
    f = 1.1 * gt["f"]
    c2w = gt["c2w"].copy()
    c2w[:, :3, 3] *= 3.0
    cfg = AlignConfig(niter=4, flow_loss_weight=0.0, window_wise=True, window_size=3, window_overlap_ratio=0.5)
    res = global_align(pairs, cfg, known_focal=f, known_c2w=c2w, solver=solver, lm_iters=3, progress=False,
                       clean=False, update_masks=False, keep_windows=True)
    assert res.history.windows == [(0, 0, 3), (1, 3, 4)]
    want_f = FOCAL_BREAK * jnp.log(jnp.mean(jnp.full((pairs.n_frames,), f, jnp.float32), keepdims=True))
    want_p = np.asarray(encode_rigid(c2w))
    for sol, (s0, _, e) in zip(res.history.solutions, res.history.windows):  # bitwise, in every window
        np.testing.assert_array_equal(np.asarray(sol.params.focals), np.asarray(want_f))
        np.testing.assert_array_equal(np.asarray(sol.params.poses), want_p[s0:e])
    w0, w1 = res.history.window_params  # the second window's frozen frames keep the first's depths
    np.testing.assert_array_equal(np.asarray(w1.log_depth[:2]), np.asarray(w0.log_depth[1:3]))
    # decoded: float32 encoding round trip only, as in the global mode
    np.testing.assert_allclose(res.focals, f, rtol=2e-6)
    np.testing.assert_allclose(res.c2w, c2w, atol=1e-5)
    assert np.isfinite(res.losses["total"])


def test_known_inputs_and_a_preset_are_refused(exact):
    pairs = exact[0]
    preset = Preset(c2w=np.eye(4)[None], depths=np.ones((1, *pairs.hw), np.float32), intrinsics=np.eye(3)[None],
                    images=pairs.images[:1])
    with pytest.raises(ValueError, match="cannot be combined with a preset"):
        global_align(pairs, AlignConfig(), known_focal=5.0, preset=preset, progress=False)


def test_known_focal_alone_leaves_the_poses_free(exact):
    pairs, _, gt = exact
    res = global_align(pairs, AlignConfig(flow_loss_weight=0.0), solver="lm", lm_iters=3, known_focal=0.9 * gt["f"],
                       progress=False, clean=False, update_masks=False)
    np.testing.assert_allclose(res.focals, 0.9 * gt["f"], rtol=2e-6)
    assert not np.allclose(res.c2w, res.init_c2w)  # the poses moved


@pytest.mark.parametrize("kw, msg", [
    (dict(known_focal=-3.0), "known focal must be finite and > 0"),
    (dict(known_focal=[1.0, 2.0]), "known focal: 1 or 4 values expected, got 2"),
    (dict(known_c2w=np.eye(4)[None].repeat(3, 0)), "known poses: (4, 4, 4) expected"),
    (dict(known_c2w=np.full((4, 4, 4), np.nan)), "known poses contain non-finite values"),
])
def test_bad_known_values_fail_before_any_work(exact, kw, msg):
    with pytest.raises(ValueError) as e:
        global_align(exact[0], AlignConfig(), progress=False, **kw)
    assert msg in str(e.value)
