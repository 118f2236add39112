"""Long procedural clip (data/long_clip.py): the streamed file holds exactly the bench error model's pairs on
the graph, the true masks, and ground truth that matches the rendered frames."""

from __future__ import annotations

import numpy as np

from monst3r_jax.align.graph import make_pairs
from monst3r_jax.align.pairs_io import load_pairs
from monst3r_jax.data.long_clip import long_clip, write_long_clip
from monst3r_jax.simulate import simulate_bench_predictions


def test_written_clip_is_the_bench_model_on_the_graph(tmp_path):
    n, (h, w) = 14, (10, 12)
    info = write_long_clip(tmp_path / "p.npz", tmp_path / "gt", n, h, w, seed=5, batch=7)  # batches split the edges
    p = load_pairs(tmp_path / "p.npz")
    assert info["n_edges"] == p.n_edges
    np.testing.assert_array_equal(p.edges, make_pairs(n, "swinstride-5-noncyclic"))
    depth = np.load(tmp_path / "gt" / "gt_depth.npy")
    gt = np.load(tmp_path / "gt" / "gt.npz")
    clip = long_clip(n, h, w, seed=5)
    frames = [clip.frame(k, h, w) for k in range(n)]
    np.testing.assert_array_equal(p.images, np.stack([f[0] for f in frames]))
    np.testing.assert_array_equal(depth, np.stack([f[1] for f in frames]))
    np.testing.assert_array_equal(p.dynamic_masks, np.stack([f[2] for f in frames]))
    assert p.dynamic_masks.any()  # the movers are in view
    np.testing.assert_array_equal(gt["c2w"], clip.c2w)
    # the pairs written batch by batch in frame order equal the model evaluated in one go on the edge list
    ref = simulate_bench_predictions(depth, p.dynamic_masks, clip.c2w, float(clip.K[0, 0]), p.edges, seed=5)
    for k, v in ref.items():
        np.testing.assert_array_equal(getattr(p, k), v, err_msg=k)


def test_long_clip_keeps_moving_and_stays_in_the_room():
    clip = long_clip(600, 8, 8, seed=0)
    step = np.linalg.norm(np.diff(clip.c2w[:, :3, 3], axis=0), axis=1)
    assert step.min() > 0.05 and step.max() < 0.2  # a steady orbit: ~1.1 rad per 24 frames at r ~2.8 m
    centres = np.stack([m.at(t).centre for m in clip.spec.movers for t in clip.times[::50]])
    assert np.abs(centres[:, [0, 2]]).max() < 3.5  # inside the 8 m room however long the clip
