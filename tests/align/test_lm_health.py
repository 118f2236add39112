"""LM health: a non-finite trial is rejected like an uphill one (more damping, the iterate kept), a solve that
finds only non-finite trials stops with ``Stop.NON_FINITE`` at its last finite parameters, and the driver
warns about it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lm_synth import perturb, problem

from monst3r_jax.align import lm
from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.lm import LMConfig, LMSolver
from monst3r_jax.align.objective import make_align_data
from monst3r_jax.align.solution import Problem, Stop
from monst3r_jax.align.stages import run_solver

CFG = AlignConfig(chunk_size=4, flow_loss_weight=0.0)


@pytest.fixture(scope="module")
def small():
    pairs, exact, _ = problem(frames=(0, 3, 6), stride=24, noise=0.5, flow=False)
    return make_align_data(pairs, CFG), perturb(exact, seed=2)


def _finite(p) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(p))


def test_non_finite_trials_are_rejected_and_reported(small, monkeypatch):
    data, p0 = small
    real = lm._step
    calls = []

    def poisoned(params, *args, **kw):  # the real step, its trial overwritten by NaN depths
        trial, pred, value, sc, sd, _ = real(params, *args, **kw)
        calls.append(float(args[2]))  # the damping it was tried with
        return trial._replace(log_depth=trial.log_depth * jnp.nan), pred, value, sc, sd, jnp.asarray(False)

    monkeypatch.setattr(lm, "_step", poisoned)
    solver = LMSolver(LMConfig(max_iters=20, max_rejects=4))
    with pytest.warns(RuntimeWarning, match="non-finite"):
        sol = run_solver(solver, p0, Problem(data, CFG), progress=False)
    assert sol.stop == Stop.NON_FINITE and _finite(sol.params) and np.isfinite(sol.objective)
    np.testing.assert_array_equal(np.asarray(sol.params.log_depth), np.asarray(p0.log_depth))  # iterate kept
    assert sol.history.non_finite.all() and not sol.history.accepted.any()
    assert len(calls) == 4 and all(b > a for a, b in zip(calls, calls[1:]))  # damping raised every time


def test_healthy_solve_converges_and_a_non_finite_start_stops(small):
    data, p0 = small
    sol = LMSolver(LMConfig(max_iters=8)).solve(p0, Problem(data, CFG))
    assert sol.stop in (Stop.CONVERGED, Stop.MAX_ITERS) and _finite(sol.params)
    assert sol.objective < sol.history.init_objective and not sol.history.non_finite.any()
    bad = p0._replace(log_depth=p0.log_depth.at[0].set(jnp.nan))  # a non-finite start: nothing to recover
    sol = LMSolver(LMConfig(max_iters=8)).solve(bad, Problem(data, CFG))
    assert sol.stop == Stop.NON_FINITE and len(sol.history.objective) == 0
