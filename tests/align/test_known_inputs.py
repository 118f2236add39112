"""The inputs users have, through `global_align`: given dynamic masks reach the flow term."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from monst3r_jax.align.api import global_align
from monst3r_jax.align.config import AlignConfig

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
