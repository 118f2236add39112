"""Implicit adjoint of the LM optimum (`align.implicit`) against central finite differences of the re-solve.

Problem: 3 frames at 1/24 resolution (6 x 10 pixels, 6 edges, K = 61 camera unknowns), noisy simulated
predictions and noisy flows, so the optimum is not exact (objective ~0.1). Everything in float64: the
finite differences re-run the `LMSolver` (warm-started at the optimum, rtol 1e-15) for every perturbed data.
~150 s for the file on the 2-core CPU (mostly compiling the LM step and the HVPs), hence ``slow``.

The IFT derivative only exists where the objective is smooth at the optimum, and the official objective
is a sum of un-squared norms, whose minima often sit exactly on a kink (an alignment residual or a
consecutive-camera translation at 0: e.g. seed 0 of this problem, or temporal weight 0.05 here, where
the cameras merge). The chosen problem (seed 3, the demo temporal weight 0.01) has none; the test checks
that precondition (stationarity in the chart, every norm well away from 0) before comparing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64
from lm_synth import perturb, problem

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.implicit import (
    aligned_params,
    implicit_attach,
    newton_polish,
    nonsmooth_margins,
    stationarity,
)
from monst3r_jax.align.lm import LMConfig, LMSolver
from monst3r_jax.align.objective import make_align_data
from monst3r_jax.align.params import cam_to_world, depths, focal_values
from monst3r_jax.align.solution import Problem

CFG = AlignConfig(chunk_size=4, temporal_smoothing_weight=0.01, flow_loss_weight=0.02, flow_loss_thre=0.0)
LM = LMConfig(max_iters=300, rtol=1e-15)
# Central differences along unit-rms directions, Richardson-extrapolated from steps h and 2h (the smallest
# alignment residual at the optimum is ~1e-3, so the solution map is strongly curved on that scale: plain
# central differences are 2 % off at h = 1e-3). Each re-solve is the LM + 2 Newton steps (`_resolve`):
# the LM alone stops at its IRLS round-off floor (~1e-7 on the scalar), which limited the agreement to
# ~1e-3 at h = 1e-4; polished, the measured agreement is <= 7e-7 relative on every direction.
H_FD = 2e-5
RTOL = 5e-6  # |implicit - FD| <= RTOL * |implicit| + ATOL
ATOL = 1e-7


def _f64(tree):
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating)
                        else a, tree)


@pytest.fixture(scope="module")
def setup():
    pairs, exact, _ = problem(frames=(0, 3, 6), stride=24, noise=1.0, flow_noise=1.5, seed=3)
    with enable_x64():
        data = _f64(make_align_data(pairs, CFG))
        sol = LMSolver(LM).solve(_f64(perturb(exact, seed=3)), Problem(data, CFG))
        yield data, sol.params, sol.hold.gauge_frame


def _scalar(q, wd):
    """A scalar of the result touching depths, two non-gauge poses and the focal."""
    c2w = cam_to_world(q)
    return jnp.sum(depths(q) * wd) + 3.0 * c2w[0, 0, 3] + 2.0 * c2w[1, 1, 2] - c2w[0, 2, 1] + 0.01 * focal_values(q)[0]


def _resolve(p, data, gauge):
    """The LM warm-started at ``p``, then 2 exact Newton steps: the IRLS-LM stops at its round-off floor
    (~1e-7 on the scalar here, it compares objective values), Newton drives the chart gradient to ~1e-13."""
    q = LMSolver(LM).solve(p, Problem(data, CFG)).params
    q = newton_polish(q, data, CFG, fixed_frame=gauge, steps=2)
    gd, gc = stationarity(q, data, CFG, fixed_frame=gauge)
    assert max(float(jnp.abs(gd).max()), float(jnp.abs(gc).max())) < 1e-11
    return q


def _richardson(f, x, u, h=H_FD):
    def central(s):
        return (float(f(x + s * u)) - float(f(x - s * u))) / (2 * s)
    return (4.0 * central(h) - central(2 * h)) / 3.0


@pytest.mark.slow
def test_implicit_vjp_matches_finite_differences_of_the_resolve(setup):
    data, p, gauge = setup
    with enable_x64():
        assert gauge != 0 and gauge != 1  # the scalar's poses are not the gauge
        # preconditions of the IFT: a stationary point of the chart objective, away from every norm's kink
        gd, gc = stationarity(p, data, CFG, fixed_frame=gauge)
        assert max(float(jnp.abs(gd).max()), float(jnp.abs(gc).max())) < 1e-7
        m = nonsmooth_margins(p, data, CFG)
        assert m["align"] > 1e-4 and m["temporal_rot"] > 1e-3 and m["temporal_trans"] > 1e-3, m

        rng = np.random.default_rng(0)
        wd = jnp.asarray(rng.standard_normal(p.log_depth.shape))
        fields = ("pred_i", "pred_j", "conf_i", "flow_ij")

        def loss(*vals):
            q = aligned_params(p, data._replace(**dict(zip(fields, vals))), CFG, LM)
            return _scalar(q, wd)

        out = []
        grads = jax.grad(loss, argnums=tuple(range(len(fields))))(*(getattr(data, k) for k in fields))
        for k, g in zip(fields, grads):
            assert g.shape == getattr(data, k).shape and bool(jnp.all(jnp.isfinite(g))), k
        for k, g in zip(fields, grads):
            for _ in range(2 if k == "pred_i" else 1):
                u = jnp.asarray(rng.standard_normal(g.shape))
                fd = _richardson(lambda x, k=k: _scalar(_resolve(p, data._replace(**{k: x}), gauge), wd),
                                 getattr(data, k), u)
                out.append((k, fd, float(jnp.vdot(g, u))))
        print("implicit vs FD (field, FD, implicit, rel err):",
              [(k, f"{fd:.8g}", f"{an:.8g}", f"{abs(fd - an) / abs(an):.1e}") for k, fd, an in out])
        for k, fd, an in out:
            assert abs(fd - an) <= RTOL * abs(an) + ATOL, (k, fd, an)


@pytest.mark.slow
def test_implicit_attach_equals_aligned_params(setup):
    """implicit_attach on a given optimum (the path for optima obtained elsewhere) gives aligned_params' value
    and cotangent; a missing gauge frame is a clear error."""
    data, p, gauge = setup
    with enable_x64():
        wd = jnp.asarray(np.random.default_rng(1).standard_normal(p.log_depth.shape))

        def via_attach(pred_j):
            return _scalar(implicit_attach(p, data._replace(pred_j=pred_j), CFG, fixed_frame=gauge), wd)

        def via_solve(pred_j):
            return _scalar(aligned_params(p, data._replace(pred_j=pred_j), CFG, LM), wd)

        v1, g1 = jax.value_and_grad(via_attach)(data.pred_j)
        v2, g2 = jax.value_and_grad(via_solve)(data.pred_j)
        np.testing.assert_allclose(float(v1), float(_scalar(p, wd)), rtol=1e-12)
        # the warm-started re-solve moves p* by its round-off floor only
        np.testing.assert_allclose(float(v2), float(v1), rtol=1e-8)
        np.testing.assert_allclose(np.asarray(g2), np.asarray(g1), rtol=1e-4, atol=1e-6 * float(jnp.abs(g1).max()))
        assert float(jnp.abs(g1).max()) > 0
    with pytest.raises(ValueError, match="fixed_frame must be in 0..2"):
        implicit_attach(p, data, CFG, fixed_frame=None)


@pytest.mark.slow
def test_implicit_attach_under_jit_equals_eager(setup):
    """The traced backward (jax.scipy CG inside one XLA graph) gives the eager (host CG) cotangent."""
    data, p, gauge = setup
    with enable_x64():
        wd = jnp.asarray(np.random.default_rng(2).standard_normal(p.log_depth.shape))

        def loss(conf_j):
            return _scalar(implicit_attach(p, data._replace(conf_j=conf_j), CFG, fixed_frame=gauge),
                           wd)

        g_eager = jax.grad(loss)(data.conf_j)
        v, g_jit = jax.jit(jax.value_and_grad(loss))(data.conf_j)
        np.testing.assert_allclose(float(v), float(_scalar(p, wd)), rtol=1e-12)
        scale = float(jnp.abs(g_eager).max())
        assert scale > 0
        np.testing.assert_allclose(np.asarray(g_jit), np.asarray(g_eager), rtol=0, atol=1e-8 * scale)


def test_guards_and_kink_detection():
    """Fast checks: tracing aligned_params / a missing gauge are clear errors; nonsmooth_margins flags the
    kink of the noise-free problem (its exact solution has every alignment residual at 0, where the adjoint
    does not apply) and not the noisy optimum's scale."""
    pairs, exact, gt = problem(frames=(0, 3, 6), stride=24, noise=0.0, flow=False)
    data = make_align_data(pairs, CFG)
    with pytest.raises(TypeError, match="cannot be traced"):
        jax.jit(lambda d: aligned_params(exact, d, CFG))(data)
    with pytest.raises(ValueError, match="fixed_frame must be in 0..2"):
        implicit_attach(exact, data, CFG, fixed_frame=3)
    m = nonsmooth_margins(exact, data, CFG)
    assert m["align"] < 1e-4 * float(np.median(gt["depth"])), m
    step = np.linalg.norm(np.diff(gt["c2w"][:, :3, 3], axis=0), axis=-1).min()
    assert m["temporal_trans"] > 0.5 * step, (m, step)
