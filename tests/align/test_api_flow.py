"""The stages before the init: DIS flow on a worker thread beside the PairViewer half of the self masks."""

import dataclasses

import numpy as np
import pytest
from lm_synth import problem

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.stages import prepare_flow_and_masks
from monst3r_jax.flow import DISFlow

pytestmark = pytest.mark.slow  # compiles the PairViewer program (~15 s)


def _pairs():
    pairs, _, _ = problem(flow=False)
    # the symmetrised make_pairs layout the self masks need: forward edges, then the same reversed
    e = [tuple(x) for x in pairs.edges.tolist()]
    fwd = [k for k, (i, j) in enumerate(e) if i < j]
    order = fwd + [e.index((j, i)) for i, j in (e[k] for k in fwd)]
    pairs = dataclasses.replace(pairs, edges=pairs.edges[order], pts1=pairs.pts1[order], conf1=pairs.conf1[order],
                                pts2=pairs.pts2[order], conf2=pairs.conf2[order])
    rng = np.random.default_rng(0)
    # a smooth random texture, shifted per frame, so that DIS finds real, frame-dependent flows
    base = rng.integers(0, 256, (8, 10, 3)).astype(np.float32)
    n, (h, w) = pairs.n_frames, pairs.hw
    img = np.kron(base, np.ones((h // 8 + 1, w // 10 + 1, 1)))[:h, :w]
    images = np.stack([np.roll(img, 2 * i, axis=1) for i in range(n)]).astype(np.uint8)
    return dataclasses.replace(pairs, images=images)


def test_threaded_flow_equals_the_sequential_stages():
    pairs = _pairs()
    assert pairs.flow_ij is None
    timings = {}
    got, masks, self_masks = prepare_flow_and_masks(pairs, AlignConfig(), False, None, None, False, timings)
    assert self_masks and {"dynamic_masks", "flow"} <= set(timings)
    fij, fji = DISFlow(progress=False)(pairs.images, pairs.edges)
    np.testing.assert_array_equal(got.flow_ij, fij)
    np.testing.assert_array_equal(got.flow_ji, fji)
    assert np.abs(np.asarray(got.flow_ij, np.float32)).max() > 0.5  # real flows, not zeros
    # the same flows given up front: masks from the one-shot path (geometry computed inside the votes)
    given = dataclasses.replace(pairs, flow_ij=fij, flow_ji=fji)
    _, ref_masks, _ = prepare_flow_and_masks(given, AlignConfig(), False, None, None, False, {})
    np.testing.assert_array_equal(masks, ref_masks)


def test_a_failing_flow_thread_raises_in_the_caller(monkeypatch):
    def boom(self, images, edges):
        raise RuntimeError("flow boom")

    monkeypatch.setattr(DISFlow, "__call__", boom)
    with pytest.raises(RuntimeError, match="flow boom"):
        prepare_flow_and_masks(_pairs(), AlignConfig(), False, None, None, False, {})


def test_pair_geometries_do_not_depend_on_the_chunk():
    """`PAIR_VIEWER_CHUNK` is a memory setting only: every pair is solved on its own (own fixed RANSAC key)."""
    from monst3r_jax.align.masks import pair_geometries

    p = _pairs()
    a = pair_geometries(p.pts1, p.conf1, p.pts2, p.conf2, p.edges, chunk=2)
    b = pair_geometries(p.pts1, p.conf1, p.pts2, p.conf2, p.edges, chunk=4)  # 6 pairs: one padded chunk
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
