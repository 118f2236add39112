"""IRLS-LM on the bench objective-fixture problem (room_orbit frames 0-7, E=32, 144x256, demo settings,
official DIS flows and self masks), from the official MST init state0.

References (shared/bench): the official state after 50 of 300 Adam iterations (state50, objective with the
flow term 0.24146) and the official 300-iteration result on this exact problem (sensitivity.json 'thr2_a':
ATE 0.02560 m, AbsRel 0.00908, focal 189.65). LM must beat state50's objective and match or beat the
official 300-iteration metrics (ATE within 10 %, AbsRel within 3 %: the README §7 acceptance tolerances).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from align_problem import fixture_problem, fixture_state
from conftest import shared_path

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.lm import LMConfig, LMSolver
from monst3r_jax.align.objective import make_align_data, objective
from monst3r_jax.align.params import cam_to_world, depths
from monst3r_jax.align.solution import Problem
from monst3r_jax.eval.depth import depth_metrics
from monst3r_jax.eval.pose import pose_metrics


@pytest.mark.slow
def test_lm_on_fixture_beats_official_adam():
    pairs, fx = fixture_problem()
    cfg = AlignConfig()
    data = make_align_data(pairs, cfg)
    p0, p50 = fixture_state(fx, "state0"), fixture_state(fx, "state50")
    obj50 = float(objective(p50, data, cfg, epoch=cfg.flow_start_iter)[0])
    ref = json.loads(shared_path("bench", "fixtures", "objective_fixture.json").read_text())
    np.testing.assert_allclose(obj50, ref["losses"]["state50"]["epoch9999"]["total"], rtol=1e-5)
    sol = LMSolver(LMConfig(max_iters=12)).solve(p0, Problem(data, cfg))
    p = sol.params
    obj = np.concatenate([[sol.history.init_objective], sol.history.objective])
    assert np.all(np.diff(obj) <= 0)
    final = float(objective(p, data, cfg, epoch=cfg.flow_start_iter)[0])
    assert final < obj50 - 0.005, (final, obj50)
    sens = json.loads(shared_path("bench", "sensitivity.json").read_text())["thr2_a"]
    gt = np.load(shared_path("bench", "scenes", "room_orbit", "gt.npz"))
    ate = pose_metrics(np.asarray(cam_to_world(p), np.float64), gt["c2w"][:8])["ate"]
    absrel = depth_metrics(np.asarray(depths(p)), gt["depth"][:8].astype(np.float32), align="median",
                           max_depth=70, post_clip_max=70)["abs_rel"]
    assert ate <= 1.10 * sens["pose"]["ATE"], ate
    assert absrel <= 1.03 * sens["AbsRel"], absrel
