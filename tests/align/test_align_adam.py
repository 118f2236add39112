"""Adam: torch formula on random tensors (float64 numpy reference), freezing, and the 50-step official curve."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from align_problem import fixture_problem, fixture_state

from monst3r_jax.align.adam import adam_init, adam_solve, adam_update
from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.hold import Hold
from monst3r_jax.align.objective import make_align_data
from monst3r_jax.align.params import AlignParams

CFG = AlignConfig()


def _rand_params(rng):
    return AlignParams(*(jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((6, 8), (3, 4, 5), (3, 7), (1,))))


def test_adam_update_is_torch_adam():
    rng = np.random.default_rng(0)
    p = _rand_params(rng)
    st = adam_init(p)
    ref_p = [np.asarray(x, np.float64) for x in p]
    ref_m = [np.zeros_like(x) for x in ref_p]
    ref_v = [np.zeros_like(x) for x in ref_p]
    for t in range(1, 6):
        g = _rand_params(rng)
        lr = 0.01 - 0.001 * t
        p, st = adam_update(p, g, st, lr, CFG)
        for k, gk in enumerate(g):
            gk = np.asarray(gk, np.float64)
            ref_m[k] = 0.9 * ref_m[k] + 0.1 * gk
            ref_v[k] = 0.9 * ref_v[k] + 0.1 * gk * gk
            denom = np.sqrt(ref_v[k]) / np.sqrt(1 - 0.9**t) + 1e-8
            ref_p[k] = ref_p[k] - lr / (1 - 0.9**t) * ref_m[k] / denom
    for a, b in zip(p, ref_p):
        np.testing.assert_allclose(a, b, atol=2e-6)
    assert int(st.step) == 5


def test_frozen_entries_do_not_move():
    rng = np.random.default_rng(1)
    p = _rand_params(rng)
    fr = Hold.frames(p.poses.shape[0], poses=[1], focal=True, depths=[0, 2]).freeze_tree()
    new, _ = adam_update(p, _rand_params(rng), adam_init(p), 0.01, CFG, fr)
    np.testing.assert_array_equal(new.poses[1], p.poses[1])
    assert not np.any(np.asarray(new.poses[0]) == np.asarray(p.poses[0]))
    np.testing.assert_array_equal(new.focals, p.focals)
    np.testing.assert_array_equal(np.asarray(new.log_depth)[[0, 2]], np.asarray(p.log_depth)[[0, 2]])
    assert not np.any(np.asarray(new.log_depth[1]) == np.asarray(p.log_depth[1]))


@pytest.mark.slow
def test_50_steps_track_official_curve():
    """Official run: curve_* (loss before each step) and state50. Measured: every curve term within 5e-6
    relative (flow starts at iteration 30 in both), parameters within 1e-5 except a few log-depth pixels
    (max 1.6e-3; the official run itself is not bit-reproducible, bench README §6)."""
    pairs, fx = fixture_problem()
    data = make_align_data(pairs, CFG)
    p, st, hist = adam_solve(fixture_state(fx, "state0"), data, CFG, n_steps=50)
    for mine, off in (("total", "total"), ("align_i", "align_i"), ("align_j", "align_j"),
                      ("temporal", "temporal"), ("flow_i", "flow_i"), ("flow_j", "flow_j"),
                      ("flow_used", "flow_returned"), ("lr", "lr")):
        ref = fx[f"curve_{off}"]
        got = np.asarray(hist[mine], np.float64)
        np.testing.assert_array_equal(np.isnan(got), np.isnan(ref), err_msg=mine)
        ok = ~np.isnan(ref)
        np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-4, atol=1e-12, err_msg=mine)
    p50 = fixture_state(fx, "state50")
    for name, tol in (("pw_poses", 1e-4), ("poses", 1e-4), ("focals", 1e-3)):
        np.testing.assert_allclose(getattr(p, name), getattr(p50, name), atol=tol, err_msg=name)
    d = np.abs(np.asarray(p.log_depth) - np.asarray(p50.log_depth))
    assert np.percentile(d, 99) < 1e-4 and d.max() < 1e-2
    np.testing.assert_allclose(st.m.poses, fx["state50_adam_exp_avg_im_poses"], atol=5e-4)
    np.testing.assert_allclose(st.v.poses, fx["state50_adam_exp_avg_sq_im_poses"], rtol=1e-2, atol=1e-6)
    assert int(st.step) == 50
    # the MST world camera (translation exactly 0) stays there, as in the official run
    w = int(np.argmin(np.abs(fx["state0_im_poses"][:, 4:]).sum(1)))
    assert np.all(np.asarray(p.poses[w, 4:]) == 0) and np.all(fx["state50_im_poses"][w, 4:] == 0)
    assert jax.tree.all(jax.tree.map(lambda x: bool(jnp.all(jnp.isfinite(x))), p))


def test_chunked_loop_equals_one_scan():
    """11 parity-schedule iterations (flow term on from iteration 5, inside the first chunk) as the default
    chunks (`chunk_size(11)` = 6: the second one padded with a masked step) give exactly the one-scan iterates,
    state and history; the hook sees each chunk."""
    from lm_synth import problem

    from monst3r_jax.align.adam import chunk_size
    from monst3r_jax.align.mst import mst_init
    from monst3r_jax.align.progress import reporting

    pairs, _, _ = problem(frames=(0, 3, 6), stride=24)
    cfg = AlignConfig(niter=11, flow_loss_start_epoch=0.4)
    assert cfg.flow_start_iter == 5 and chunk_size(11) == 6
    data = make_align_data(pairs, cfg)
    p0 = mst_init(pairs, cfg, parity=True).params
    p1, s1, h1 = adam_solve(p0, data, cfg, max_chunk=11)
    events = []
    with reporting(lambda event, **f: events.append((event, f["iteration"]))):
        p2, s2, h2 = adam_solve(p0, data, cfg)
    assert events == [("iteration", 6), ("iteration", 11)]
    for a, b in zip(jax.tree.leaves((p1, s1, h1)), jax.tree.leaves((p2, s2, h2))):
        np.testing.assert_array_equal(a, b)
    assert h2["total"].shape == (11,) and int(s2.step) == 11
    used = np.asarray(h2["flow_used"])
    assert np.all(used[:5] == 0) and np.all(used[5:] > 0)  # the switch-on inside a chunk
