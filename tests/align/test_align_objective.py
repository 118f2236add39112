"""The objective vs the official fixture: every term at two states x two epochs, gradients, helpers."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from align_problem import fixture_problem, fixture_state
from conftest import shared_path

from monst3r_jax.align.config import AlignConfig, lr_at
from monst3r_jax.align.objective import make_align_data, objective, temporal_loss
from monst3r_jax.geometry.robust import masked_smooth_l1_parts

CFG = AlignConfig()  # demo settings, niter 300 -> flow from iteration 30
PARAM_KEYS = {"pw_poses": "pw_poses", "log_depth": "im_depthmaps", "poses": "im_poses", "focals": "im_focals"}


@pytest.fixture(scope="module")
def problem():
    pairs, fx = fixture_problem()
    ref = json.loads(shared_path("bench", "fixtures", "objective_fixture.json").read_text())["losses"]
    return make_align_data(pairs, CFG), fx, ref


_obj = jax.jit(objective, static_argnums=(2, 3))
_grad = jax.jit(jax.grad(lambda p, d, c, e: objective(p, d, c, e)[0]), static_argnums=(2, 3))


@pytest.mark.parametrize("state", ["state0", "state50"])
@pytest.mark.parametrize("epoch", [0, 9999])
def test_terms_match_fixture(problem, state, epoch):
    data, fx, ref = problem
    total, terms = _obj(fixture_state(fx, state), data, CFG, epoch)
    r = ref[state][f"epoch{epoch}"]
    np.testing.assert_allclose(float(total), r["total"], rtol=1e-5)
    np.testing.assert_allclose(float(terms["flow_used"]), r["flow_returned"], rtol=1e-5)
    for k in ("align_i", "align_j", "temporal", "flow_i", "flow_j"):
        if np.isnan(r[k]):
            assert np.isnan(float(terms[k])), k  # flow term not started at epoch 0
        else:
            np.testing.assert_allclose(float(terms[k]), r[k], rtol=1e-5, err_msg=k)


@pytest.mark.parametrize("state, epoch", [("state0", 0), ("state0", 9999), ("state50", 0), ("state50", 9999)])
def test_gradients_match_fixture(problem, state, epoch):
    """Tolerance: max |g - g_ref| <= 1e-3 * max |g_ref| per tensor (measured <= 3e-4: float32 sums over
    1.2M pixels and unit directions of small residuals), focal (a scalar) within 1e-3 relative."""
    data, fx, _ = problem
    g = _grad(fixture_state(fx, state), data, CFG, epoch)
    n_checked = 0
    for name, off in PARAM_KEYS.items():
        key = f"{state}_grad_epoch{epoch}_{off}"
        if key not in fx:
            continue  # state50 depth gradient is stored for epoch 9999 only
        ref = fx[key].reshape(-1)
        got = np.asarray(getattr(g, name)).reshape(-1)
        err = np.abs(got - ref).max()
        assert err <= 1e-3 * np.abs(ref).max(), (name, err, np.abs(ref).max())
        n_checked += 1
    assert n_checked >= 3


def test_chunking_and_traced_epoch_do_not_change_values(problem):
    data, fx, ref = problem
    p = fixture_state(fx, "state50")
    pairs, _ = fixture_problem()
    cfg5 = CFG.replace(chunk_size=5)  # 32 edges -> 7 chunks, 3 padded edges with weight 0
    t5, terms5 = _obj(p, make_align_data(pairs, cfg5), cfg5, 9999)
    t8, terms8 = _obj(p, data, CFG, 9999)
    for k in terms8:
        np.testing.assert_allclose(float(terms5[k]), float(terms8[k]), rtol=2e-6, err_msg=k)
    # traced epoch goes through lax.cond: same values on both sides of the flow start (iteration 30)
    f = jax.jit(lambda p, e: objective(p, data, CFG, e)[0])
    np.testing.assert_allclose(float(f(p, jnp.int32(29))), ref["state50"]["epoch0"]["total"], rtol=1e-5)
    np.testing.assert_allclose(float(f(p, jnp.int32(30))), ref["state50"]["epoch9999"]["total"], rtol=1e-5)


def test_flow_threshold_gates_value_and_gradient(problem):
    data, fx, ref = problem
    p = fixture_state(fx, "state0")
    cfg = CFG.replace(flow_loss_thre=10.0)  # state0 flow_i + flow_j = 10.66 > 10 -> term dropped
    total, terms = _obj(p, data, cfg, 9999)
    assert float(terms["flow_used"]) == 0.0 and float(terms["flow_i"]) > 5.0
    np.testing.assert_allclose(float(total), ref["state0"]["epoch0"]["total"], rtol=1e-5)
    g_gated = _grad(p, data, cfg, 9999)
    g_off = _grad(p, data, CFG, 0)
    for a, b in zip(jax.tree.leaves(g_gated), jax.tree.leaves(g_off)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-9)


def test_temporal_and_smooth_l1_vs_function_fixtures():
    f = np.load(shared_path("bench", "functions.npz"))
    c2w = jnp.asarray(f["tsm_c2w"])
    per_pair = [float(temporal_loss(c2w[k:k + 2], 1.0)) for k in range(len(c2w) - 1)]
    np.testing.assert_allclose(per_pair, f["tsm_out"], rtol=1e-5)
    np.testing.assert_allclose(float(temporal_loss(c2w, 1.0)), f["tsm_out"].astype(np.float64).sum(), rtol=1e-5)
    # identical consecutive poses: value 0 and finite (zero) gradient thanks to the safe norm
    g = jax.grad(lambda x: temporal_loss(jnp.stack([x, x]), 1.0))(c2w[0])
    assert np.all(np.isfinite(g))
    est, gt, mask = (jnp.asarray(f[k]) for k in ("sl1_est", "sl1_gt", "sl1_mask"))
    for thr, key in ((50.0, "sl1_out_thr50"), (0.0, "sl1_out_thr0")):
        num, den = masked_smooth_l1_parts(est, gt, mask, 1.0, thr)  # what the objective calls
        np.testing.assert_allclose(float(num / den), f[key], rtol=1e-6)


def test_lr_schedules_vs_helpers():
    h = json.loads(shared_path("bench", "functions.json").read_text())["helpers"]
    its = [0, 30, 150, 299]  # t = 0, 0.1, 0.5, 299/300 of niter = 300
    np.testing.assert_allclose([lr_at(CFG, i) for i in its], h["linear_lr_at"], rtol=1e-12)
    cos = CFG.replace(schedule="cosine")
    np.testing.assert_allclose([float(lr_at(cos, i)) for i in its], h["cosine_lr_at"], rtol=1e-6)
    assert CFG.flow_start_iter == 30 and CFG.replace(niter=20).flow_start_iter == 2


def test_all_dynamic_masks_give_a_finite_objective(problem):
    """Every pixel dynamic: no flow element is kept; the flow term adds 0 (the official divides 0 by 0) and the
    total equals the pointmap terms alone (the flow-off objective), with finite gradients."""
    _, fx, _ = problem
    pairs, _ = fixture_problem()
    data = make_align_data(pairs, CFG, dynamic_masks=np.ones(pairs.dynamic_masks.shape, bool))
    p = fixture_state(fx, "state50")
    total, terms = _obj(p, data, CFG, 9999)
    off, _ = _obj(p, data, CFG, 0)
    assert float(terms["flow_kept_i"]) == 0.0 and float(terms["flow_kept_j"]) == 0.0
    assert float(terms["flow_i"]) == 0.0 and float(terms["flow_j"]) == 0.0
    np.testing.assert_allclose(float(total), float(off), rtol=1e-6)
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(_grad(p, data, CFG, 9999)))
