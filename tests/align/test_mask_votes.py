"""The chunk vote as one program (align/mask_votes.py): padded frames change nothing, both mask configs share it."""

import dataclasses

import numpy as np
from test_masks import CFG, _cams, _scene

from monst3r_jax.align import mask_votes
from monst3r_jax.align.masks import SELF_MASK_CONFIG, _chunk_votes, update_masks_global


def test_padded_frames_change_nothing(monkeypatch):
    """2 frames in accumulators of 8 (the default bucket) vs of 2: the same masks, scores and counts, bit for bit
    (a padded frame is no edge's source: its rows only ever receive zeros)."""
    c2w, K = _cams()
    D, fij, fji, edges, obj = _scene(d_px=6.0)
    assert mask_votes.bucket_frames(2) == 8
    padded = update_masks_global(c2w, K, D, fij, fji, edges, cfg=CFG)
    monkeypatch.setattr(mask_votes, "FRAME_BUCKET", 1)
    exact = update_masks_global(c2w, K, D, fij, fji, edges, cfg=CFG)
    for a, b in zip(padded, exact, strict=True):
        assert a.shape == (2,) + D.shape[1:]
        np.testing.assert_array_equal(a, b)
    assert padded.global_masks[0][obj[0]].mean() > 0.9  # not vacuous: the mover is found


def test_self_and_global_configs_share_one_program():
    """The self-mask config (median scale, every map votes) and the global one differ only in traced numbers:
    the second config compiles nothing new, and each gives what its own rules say (the lower-mode and quantile
    rules run only where enabled: the self config keeps the median, so this mover over 62 % of the valid
    pixels of frame 0 goes unseen there and is found by the global config)."""
    c2w, K = _cams()
    D, fij, fji, edges, obj = _scene(d_px=8.0, rows=slice(4, 44), cols=slice(12, 52))
    jitted = _chunk_votes._make_jit()
    glob = update_masks_global(c2w, K, D, fij, fji, edges, cfg=CFG)
    n = jitted._cache_size()
    own = update_masks_global(c2w, K, D, fij, fji, edges, cfg=dataclasses.replace(SELF_MASK_CONFIG, chunk=CFG.chunk))
    assert jitted._cache_size() == n
    assert glob.global_masks[0][obj[0]].mean() > 0.9
    assert own.global_masks[0][obj[0]].mean() < 0.1
