"""Streamed window-wise alignment (align/window_stream.py) from a saved-pairs file read one window at a time
(align/pairs_source.py): the same result as from the pairs in memory, window-sized reads only, the per-frame
maps written as the windows finish."""

from __future__ import annotations

import numpy as np
import pytest

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.pairs_io import load_pairs
from monst3r_jax.align.pairs_source import FilePairs, InMemoryPairs, window_edges
from monst3r_jax.align.window import window_plan
from monst3r_jax.align.window_stream import FrameArrays, FrameFolder, global_align_streamed
from monst3r_jax.data.long_clip import write_long_clip

# 30 frames, window 16, overlap 0.5 -> windows [0,16), [8,24), [14,30): three windows of the same pair count
# (one set of compiled programs); no flow term (no DIS, no flow programs) and a few LM iterations keep it lean
N, WS, HW = 30, 16, (12, 16)
CFG = AlignConfig(window_size=WS, flow_loss_weight=0.0)


class CountingFilePairs(FilePairs):
    """Records the row count of every edge-array read."""

    def __init__(self, path):
        super().__init__(path)
        self.calls = []

    def _rows(self, key, ids):
        self.calls.append((key, len(ids)))
        return super()._rows(key, ids)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("long_clip")
    write_long_clip(d / "pairs.npz", d / "gt", N, *HW, seed=3)
    return d


@pytest.fixture(scope="module")
def streamed(clip):
    src = CountingFilePairs(clip / "pairs.npz")
    sink = FrameArrays(src.n_frames, src.hw)
    res = global_align_streamed(src, sink, CFG, lm_iters=4, progress=False)
    return src, sink, res


def test_streamed_equals_in_memory_bit_for_bit(clip, streamed):
    # same arithmetic on the same float32 values (the file's rows vs fancy-indexed in-memory rows): bit-equal
    _, sink, res = streamed
    mem = FrameArrays(N, HW)
    res2 = global_align_streamed(InMemoryPairs(load_pairs(clip / "pairs.npz")), mem, CFG, lm_iters=4, progress=False)
    np.testing.assert_array_equal(res.c2w, res2.c2w)
    np.testing.assert_array_equal(res.focals, res2.focals)
    for k in ("depths", "pts3d", "conf", "dynamic_masks"):
        np.testing.assert_array_equal(getattr(sink, k), getattr(mem, k), err_msg=k)
    assert [w["objective"] for w in res.windows] == [w["objective"] for w in res2.windows]


def test_only_window_sized_pair_subsets_are_read(streamed):
    src, _, res = streamed
    plan = window_plan(N, WS, 0.5)
    assert len(plan) == 3
    per_window = [len(window_edges(src.edges, w.start, w.end)) for w in plan]
    assert max(per_window) < src.n_edges  # a window is a strict subset of the pairs
    # every edge array read once per window, exactly that window's rows, never the whole file
    for key in ("pts1", "conf1", "pts2", "conf2"):
        assert [n for k, n in src.calls if k == key] == per_window
    assert src.reads["images"] == sum(w.end - w.start for w in plan)
    assert [w["pairs"] for w in res.windows] == per_window


def test_streamed_result_tracks_the_ground_truth(clip, streamed):
    from monst3r_jax.eval.pose import pose_metrics

    _, sink, res = streamed
    gt = np.load(clip / "gt" / "gt.npz")
    extent = np.ptp(gt["c2w"][:, :3, 3], axis=0).max()
    # a broken hand-over between windows (frozen frames, carried focal) gives ATE of the order of the extent;
    # the bench error model on 30 frames at 12x16 gives a few percent of it
    assert pose_metrics(res.c2w, gt["c2w"])["ate"] < 0.1 * extent
    assert np.all(sink.depths > 0) and np.isfinite(sink.pts3d).all()
    assert all(w["stop"] != "non_finite" for w in res.windows)


def test_frame_folder_writes_the_maps_and_cameras(tmp_path):
    n, hw = 5, (3, 4)
    rng = np.random.default_rng(0)
    maps = dict(depths=rng.random((n, *hw), np.float32), pts3d=rng.random((n, *hw, 3), np.float32),
                conf=rng.random((n, *hw), np.float32), dynamic_masks=rng.random((n, *hw)) > 0.5)
    out = tmp_path / "out"
    sink = FrameFolder(out, n, hw)
    sink.write(2, **{k: v[2:] for k, v in maps.items()})
    sink.write(0, **{k: v[:2] for k, v in maps.items()})
    assert not out.exists()  # appears only when complete
    sink.close(c2w=np.eye(4)[None].repeat(n, 0), focals=np.ones(n), intrinsics=np.eye(3)[None].repeat(n, 0))
    for k, v in maps.items():
        np.testing.assert_array_equal(np.load(out / f"{k}.npy"), v)
    assert np.load(out / "cameras.npz")["c2w"].shape == (n, 4, 4)
    with pytest.raises(ValueError, match="exists"):
        FrameFolder(out, n, hw)
