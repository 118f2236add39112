"""IRLS-LM on small synthetic problems with an exact solution (noise-free simulated predictions, exact
ego-motion flow as the optical flow, no temporal term, so the minimum of the official objective is ~0).

Checks: convergence to the exact solution from a perturbed start (gauge-invariant quantities: depths,
which the pair-scale normalisation fixes absolutely, relative poses, focal), monotone decrease of the
accepted objective, the reported objective is H5's objective, and the optimistix reference path.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from lm_synth import perturb, problem

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.hold import Hold
from monst3r_jax.align.lm import LMConfig, LMSolver
from monst3r_jax.align.lm_optx import solve_lm_optx
from monst3r_jax.align.objective import make_align_data, objective
from monst3r_jax.align.params import cam_to_world, depths, focal_values
from monst3r_jax.align.solution import Problem

CFG = AlignConfig(chunk_size=4, temporal_smoothing_weight=0.0)


def _rel(c2w):
    inv = np.linalg.inv(c2w)
    return np.einsum("aij,bjk->abik", inv, c2w)  # (N, N, 4, 4) T_a^-1 T_b


@pytest.mark.parametrize("stride", [1, 2])
def test_lm_converges_to_exact_solution_monotonically(stride):
    """The exact GN step (stride 1) and the default subsampled camera Hessian (stride 2: an inexact step with
    the exact gradient) reach the same exact solution."""
    pairs, exact, gt = problem(frames=(0, 2, 4, 6), stride=12)
    data = make_align_data(pairs, CFG)
    p0 = perturb(exact, seed=1)
    start = float(objective(p0, data, CFG, epoch=CFG.flow_start_iter)[0])
    sol = LMSolver(LMConfig(max_iters=12, rtol=1e-9, hessian_stride=stride)).solve(p0, Problem(data, CFG))
    p, hist = sol.params, sol.history
    assert sol.with_flow
    obj = np.concatenate([[hist.init_objective], hist.objective])
    assert np.all(np.diff(obj) <= 0.0), obj  # accepted steps only lower the objective
    acc = np.concatenate([[True], hist.accepted])
    assert np.all(np.diff(obj)[hist.accepted] < 0)
    assert acc.sum() >= 3
    final, terms = objective(p, data, CFG, epoch=CFG.flow_start_iter)
    final = float(final)
    # the reported value is H5's objective (jit vs eager round-off at the float32 floor: atol)
    np.testing.assert_allclose(final, obj[-1], rtol=1e-5, atol=1e-7)
    # the solver's terms at the returned parameters (global_align reports them instead of re-evaluating)
    np.testing.assert_allclose(sol.objective, final, rtol=1e-5, atol=1e-7)
    assert set(sol.terms) == set(terms)
    for k, v in terms.items():
        np.testing.assert_allclose(sol.terms[k], float(v), rtol=1e-5, atol=1e-7, err_msg=k)
    # float32 floor: the exact solution itself evaluates to ~2e-7 (round-off in the residuals)
    exact_obj = float(objective(exact, data, CFG, epoch=CFG.flow_start_iter)[0])
    assert final < max(4 * exact_obj, 1e-6) and final < 1e-5 * start, (final, exact_obj, start)
    # gauge-invariant comparison with the exact solution
    d, de = np.asarray(depths(p)), gt["depth"]
    assert np.max(np.abs(d / de - 1)) < 1e-3
    np.testing.assert_allclose(float(focal_values(p)[0]), gt["f"], rtol=1e-4)
    rel, rel_gt = _rel(np.asarray(cam_to_world(p), np.float64)), _rel(gt["c2w"])
    # rotation error ~ ||dR||_F / sqrt(2) rad (arccos of the trace is too imprecise at tiny angles)
    rot_err = np.linalg.norm(rel[..., :3, :3] - rel_gt[..., :3, :3], axis=(-2, -1)) / np.sqrt(2)
    assert np.degrees(rot_err).max() < 0.01
    assert np.abs(rel[..., :3, 3] - rel_gt[..., :3, 3]).max() < 1e-4 * np.abs(gt["c2w"][:, :3, 3]).max() + 1e-5


def test_lm_frozen_frames_stay_put_and_fix_the_gauge():
    """Frames 0 and 1 frozen at the exact solution: they do not move (bit for bit), and because they fix the
    world frame and scale, the other frames converge to the exact ABSOLUTE poses (no gauge alignment)."""
    pairs, exact, gt = problem(frames=(0, 2, 4, 6), stride=12)
    data = make_align_data(pairs, CFG)
    p0 = perturb(exact, seed=4)
    keep = np.arange(4) < 2
    p0 = p0._replace(poses=jnp.where(keep[:, None], exact.poses, p0.poses),
                     log_depth=jnp.where(keep[:, None, None], exact.log_depth, p0.log_depth))
    sol = LMSolver(LMConfig(max_iters=12, rtol=1e-9)).solve(p0, Problem(data, CFG), Hold.frames(4, frozen=[0, 1]))
    p = sol.params
    assert sol.hold.gauge_frame is None and np.flatnonzero(sol.hold.depth_fixed).tolist() == [0, 1]
    np.testing.assert_array_equal(np.asarray(p.poses[:2]), np.asarray(p0.poses[:2]))
    np.testing.assert_array_equal(np.asarray(p.log_depth[:2]), np.asarray(p0.log_depth[:2]))
    c2w = np.asarray(cam_to_world(p), np.float64)
    assert np.abs(c2w[2:, :3, 3] - gt["c2w"][2:, :3, 3]).max() < 1e-4 * np.abs(gt["c2w"][:, :3, 3]).max() + 1e-5
    rot_err = np.linalg.norm(c2w[2:, :3, :3] - gt["c2w"][2:, :3, :3], axis=(-2, -1)) / np.sqrt(2)
    assert np.degrees(rot_err).max() < 0.01
    assert np.max(np.abs(np.asarray(depths(p))[2:] / gt["depth"][2:] - 1)) < 1e-3
    # a frozen focal stays put too
    pf = LMSolver(LMConfig(max_iters=2)).solve(p0, Problem(data, CFG), Hold.frames(4, frozen=[0, 1], focal=True)).params
    np.testing.assert_array_equal(np.asarray(pf.focals), np.asarray(p0.focals))
    with pytest.raises(ValueError, match="frozen_frames must be in 0..3"):
        Hold.frames(4, frozen=[7])


@pytest.mark.parametrize("solver", ["gauss_newton", "lm"])
def test_optimistix_irls_path_reaches_the_same_minimum(solver):
    """IRLS with optimistix GaussNewton / LevenbergMarquardt as the inner solver: the official objective
    decreases at every outer iteration, the exact problem's minimum (~0) is reached, and the depths agree
    with the structured solver's (both at the float32 floor, so 2e-3 relative)."""
    pairs, exact, _ = problem(frames=(0, 3, 6), stride=24)
    data = make_align_data(pairs, CFG)
    p0 = perturb(exact, seed=2, rot_deg=1.0, trans=0.02, depth=0.02, focal=0.02, pair=0.01)
    start = float(objective(p0, data, CFG, epoch=CFG.flow_start_iter)[0])
    p, info = solve_lm_optx(p0, data, CFG, solver=solver, outer_iters=15)
    final = float(objective(p, data, CFG, epoch=CFG.flow_start_iter)[0])
    pl = LMSolver(LMConfig(max_iters=10)).solve(p0, Problem(data, CFG)).params
    final_lm = float(objective(pl, data, CFG, epoch=CFG.flow_start_iter)[0])
    obj = info["objective"]
    assert info["with_flow"] and obj[0] == pytest.approx(start, rel=1e-6)
    assert np.all(np.diff(obj) < 0), obj  # IRLS majoriser: every kept outer iteration lowers the objective
    # jit vs eager round-off at the float32 floor (the exact solution evaluates to ~2e-7): atol
    assert np.isclose(final, obj[-1], rtol=1e-5, atol=1e-7), (final, obj[-1])
    assert final < 1e-3 * start, (final, start)
    assert final_lm < 1e-3 * start, (final_lm, start)
    np.testing.assert_allclose(np.asarray(depths(p)), np.asarray(depths(pl)), rtol=2e-3)
    with pytest.raises(ValueError, match="solver must be one of"):
        solve_lm_optx(p0, data, CFG, solver="bfgs")
