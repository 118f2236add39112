"""Implicit adjoint in the window-wise setting: frozen frames, held focal, ``norm_pw_scale=False``.

There the frozen depths fix the world scale, so the common pair log-scale is a physical unknown (the LM
moves it) and the adjoint must leave it free too; holding it would give the derivative of another problem.
The test compares the implicit directional derivative of a scalar of the solved parameters with respect to
``pred_j`` against Richardson-extrapolated central differences of the polished re-solve, in float64.

Problem: 3 frames at 1/24 resolution (6 x 10 pixels, 6 edges), noisy predictions and flows (the seed-3
problem of test_implicit.py, whose optimum is away from every norm's kink), frame 0 frozen (pose and
depths) at its perturbed start values, the focal held. One direction only, to keep the file short.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64
from lm_synth import perturb, problem

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.hold import Hold
from monst3r_jax.align.implicit import aligned_params, newton_polish, nonsmooth_margins, stationarity
from monst3r_jax.align.lm import LMConfig, LMSolver
from monst3r_jax.align.objective import make_align_data
from monst3r_jax.align.params import cam_to_world, depths, pw_scales
from monst3r_jax.align.solution import Problem

CFG = AlignConfig(chunk_size=4, temporal_smoothing_weight=0.01, flow_loss_weight=0.02, flow_loss_thre=0.0,
                  norm_pw_scale=False)
LM = LMConfig(max_iters=300, rtol=1e-15)
FROZEN = np.array([True, False, False])
# Same finite-difference scheme and budget as test_implicit.py (measured agreement there <= 7e-7 relative
# with polished re-solves in float64); the tolerance is 10x that. Holding the common pair scale instead of
# solving for it changes the derivative at the 1e-1 relative level, far outside it.
H_FD = 2e-5
RTOL = 5e-6
ATOL = 1e-7


def _f64(tree):
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating)
                        else a, tree)


def _scalar(q, wd):
    """Touches the free depths, a free pose and the pair scales (the coordinate at stake)."""
    return (jnp.sum(depths(q)[1:] * wd[1:]) + 3.0 * cam_to_world(q)[1, 0, 3]
            + 2.0 * jnp.sum(jnp.log(pw_scales(q, False))))


@pytest.mark.slow
def test_window_implicit_gradient_matches_finite_differences():
    pairs, exact, _ = problem(frames=(0, 3, 6), stride=24, noise=1.0, flow_noise=1.5, seed=3)
    kw = dict(frozen_frames=FROZEN, freeze_focal=True)
    with enable_x64():
        data = _f64(make_align_data(pairs, CFG))
        p0 = _f64(perturb(exact, seed=3))
        hold = Hold.frames(3, frozen=FROZEN, focal=True)
        p = LMSolver(LM).solve(p0, Problem(data, CFG), hold).params
        p = newton_polish(p, data, CFG, steps=2, **kw)
        gd, gc = stationarity(p, data, CFG, **kw)
        assert max(float(jnp.abs(gd).max()), float(jnp.abs(gc).max())) < 1e-7
        m = nonsmooth_margins(p, data, CFG)
        assert m["align"] > 1e-4 and m["temporal_rot"] > 1e-3 and m["temporal_trans"] > 1e-3, m
        # frozen frame and focal exactly held by the solve
        np.testing.assert_array_equal(np.asarray(p.poses[0]), np.asarray(p0.poses[0]))
        np.testing.assert_array_equal(np.asarray(p.log_depth[0]), np.asarray(p0.log_depth[0]))
        np.testing.assert_array_equal(np.asarray(p.focals), np.asarray(p0.focals))

        rng = np.random.default_rng(0)
        wd = jnp.asarray(rng.standard_normal(p.log_depth.shape))
        g = jax.grad(lambda x: _scalar(aligned_params(p, data._replace(pred_j=x), CFG, LM, **kw), wd))(data.pred_j)
        u = jnp.asarray(rng.standard_normal(g.shape))
        an = float(jnp.vdot(g, u))

        def resolved(x):
            d = data._replace(pred_j=x)
            q = LMSolver(LM).solve(p, Problem(d, CFG), hold).params
            return _scalar(newton_polish(q, d, CFG, steps=2, **kw), wd)

        def central(s):
            return (float(resolved(data.pred_j + s * u)) - float(resolved(data.pred_j - s * u))) / (2 * s)

        fd = (4.0 * central(H_FD) - central(2 * H_FD)) / 3.0
        print(f"window implicit vs FD: implicit {an:.10g} FD {fd:.10g} rel {abs(fd - an) / abs(an):.1e}")
        assert abs(fd - an) <= RTOL * abs(an) + ATOL, (fd, an)
