"""The LM's temporal weight on long clips (`lm.lm_config`): the official alignment and flow terms are means over
all edges, the temporal term a sum over the N - 1 steps; beyond ``LMConfig.temporal_ref_frames`` frames the LM
scales the temporal weight by (ref - 1) / (N - 1), and leaves every clip up to ref frames exactly as it was."""

from __future__ import annotations

import numpy as np
import pytest
from lm_synth import perturb, problem

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.lm import LMConfig, LMSolver, lm_config
from monst3r_jax.align.objective import make_align_data, objective
from monst3r_jax.align.solution import Problem

CFG = AlignConfig(chunk_size=4, flow_loss_weight=0.0)


def test_lm_config_scales_the_temporal_weight_beyond_the_reference_length():
    lm = LMConfig()
    assert lm.temporal_ref_frames == 24
    for n in (2, 8, 24):  # the clips every default was validated at: the official objective, the same object
        assert lm_config(CFG, n, lm) is CFG
    assert lm_config(CFG, 64, LMConfig(temporal_ref_frames=None)) is CFG
    off = CFG.replace(temporal_smoothing_weight=0.0)
    assert lm_config(off, 64, lm) is off
    long = lm_config(CFG, 64, lm)
    assert long.temporal_smoothing_weight == pytest.approx(0.01 * 23 / 63, rel=1e-12)
    assert long.replace(temporal_smoothing_weight=CFG.temporal_smoothing_weight) == CFG  # nothing else changes


def test_lm_minimises_the_rebalanced_objective():
    pairs, exact, _ = problem(frames=(0, 3, 6), stride=24, noise=0.5, flow=False)
    data, p0 = make_align_data(pairs, CFG), perturb(exact, seed=2)
    lm = LMConfig(temporal_ref_frames=2)  # 3 frames > 2: weight x (2 - 1) / (3 - 1)
    sol = LMSolver(lm, max_iters=2).solve(p0, Problem(data, CFG))
    half = CFG.replace(temporal_smoothing_weight=CFG.temporal_smoothing_weight / 2)
    want, terms = objective(sol.params, data, half, epoch=0)
    official, _ = objective(sol.params, data, CFG, epoch=0)
    # float32 objective of ~1e3 pixels: the same program's value to round-off; the two weights differ by
    # 0.005 x temporal, far above it
    assert sol.objective == pytest.approx(float(want), rel=1e-5)
    assert abs(float(official) - float(want)) > 100 * 1e-5 * abs(float(want))
    assert np.isfinite(float(terms["temporal"]))
